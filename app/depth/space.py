"""A request's 3D side, for every transport (``docs/depth.md``): its camera checked against the
frame (:func:`camera_of`), its depth read (:func:`read_depth`), objects given by a position alone
put on the image (:func:`object_pixel`), and, once MM-ITF has ranked the objects, the answer's
3D part added (:func:`locate`): each hand in metres, its ray, where it meets the table, each
object's position and its angle off the ray.

Every 3D input and answer is in one frame, the answer's: the robot's base where the camera
carries ``to_robot``, else the camera's (x right, y down, z forward, metres). The work itself is
in the camera's frame; :class:`Camera` turns what comes in and what goes out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from app.depth.camera import Intrinsics, Transform
from app.depth.depthmap import DepthMap
from app.depth.hand import Hand3D, place
from app.depth.ray import Line, Ray, ray
from app.depth.table import Plane, fit_table, hit, plane_from
from app.depth.targets import positions
from app.errors import InvalidInput
from app.schemas.requests import CameraIn

Array = npt.NDArray[np.float64]
RAY_ERROR_DEG = 5.0  # the ray's angular error the place's spread is given for (docs/depth.md)
MIN_TABLE_M = 0.05  # a client's table must lie this far from the camera at least
MAX_TABLE_M = 100.0  # and no further than this
Box = tuple[float, float, float, float]


@dataclass(frozen=True)
class Camera:
    """A request's camera, checked: its intrinsics for the frame's size, its transform to the
    robot (``None``: answers in the camera's frame), the client's table (camera frame), the
    line its rays run along and its depth PNG's unit."""

    intrinsics: Intrinsics
    to_robot: Transform | None
    table: Plane | None
    line: Line
    depth_scale: float

    @property
    def frame(self) -> str:
        return "camera" if self.to_robot is None else "robot"

    def point_out(self, p: Array) -> list[float]:
        """A camera-frame point in the answer's frame."""
        q = p if self.to_robot is None else self.to_robot.points(p[None])[0]
        return [round(float(v), 5) for v in q]

    def direction_out(self, d: Array) -> list[float]:
        """A unit direction in the answer's frame (unit again: a transform given to 6 digits is
        orthonormal to about 1e-6)."""
        q = d if self.to_robot is None else self.to_robot.directions(d[None])[0]
        return [round(float(v), 6) for v in q / np.linalg.norm(q)]

    def point_in(self, p: Sequence[float]) -> Array:
        """A point of the answer's frame in the camera's."""
        q = np.asarray(p, dtype=np.float64)
        if self.to_robot is None:
            return q
        return np.asarray(self.to_robot.rotation.T @ (q - self.to_robot.translation))


def camera_of(doc: CameraIn, width: int, height: int) -> Camera:
    """``doc`` for a frame of ``width`` × ``height``, or a 422 (``invalid_camera``)."""
    intr = Intrinsics.checked(doc.fx, doc.fy, doc.cx, doc.cy, width, height, doc.distortion or ())
    to_robot = None if doc.to_robot is None else Transform.checked(doc.to_robot)
    partial = Camera(intr, to_robot, None, doc.line, doc.depth_scale)
    table = None
    if doc.table is not None:
        normal = np.asarray(doc.table.normal, dtype=np.float64)
        if to_robot is not None:
            normal = to_robot.rotation.T @ normal
        table = plane_from(normal, partial.point_in(doc.table.point), "client")
        if table is None:
            raise InvalidInput("camera.table.normal must not be zero", code="invalid_camera")
        if table.offset > MAX_TABLE_M:
            raise InvalidInput(
                f"camera.table lies over {MAX_TABLE_M:g} m from the camera: it is in metres",
                code="invalid_camera",
            )
        if table.offset < MIN_TABLE_M:
            raise InvalidInput(
                f"camera.table passes within {MIN_TABLE_M * 100:g} cm of the camera: it cannot be "
                "the table the camera sees (is it in the answer's frame, "
                f"the {partial.frame}'s?)",
                code="invalid_camera",
            )
    return Camera(intr, to_robot, table, doc.line, doc.depth_scale)


def read_depth(data: bytes | npt.NDArray[Any], camera: Camera) -> DepthMap:
    """A depth frame aligned with the colour one: a 16-bit PNG (``camera.depth_scale`` metres a
    unit) or an array in metres; a 422 (``invalid_depth``) saying what is wrong with it."""
    w, h = camera.intrinsics.width, camera.intrinsics.height
    if isinstance(data, bytes | bytearray | memoryview):
        return DepthMap.from_png(bytes(data), w, h, camera.depth_scale)
    return DepthMap.from_array(data, w, h)


def object_pixel(position: Sequence[float], camera: Camera, index: int) -> tuple[float, float]:
    """Where an object given by its position alone lies on the image (a 422 when it is behind
    the camera)."""
    p = camera.point_in(position)
    if p[2] <= 0.01:
        raise InvalidInput(
            f"object {index}'s position lies behind the camera (z = {p[2]:.3g} m in the camera's "
            f"frame): is it in the answer's frame, the {camera.frame}'s?",
            code="invalid_coordinates",
        )
    u, v = camera.intrinsics.project(p[None])[0]
    return float(u), float(v)


def locate(
    answer: dict[str, Any],
    camera: Camera,
    depth: DepthMap | None,
    shapes: Sequence[Array | None],
    client_positions: Sequence[Sequence[float] | None],
) -> None:
    """Add the 3D part to ``POST /predict``'s ``answer`` (its objects and hands in their order;
    ``shapes``: each hand's metric shape or None; ``client_positions``: each object's, answer's
    frame, or None)."""
    intr = camera.intrinsics
    objects, hands = answer["objects"], answer["hands"]
    boxes: list[Box | None] = [None if o["box"] is None else tuple(o["box"]) for o in objects]
    table, table_reason = _table(camera, depth, hands, boxes)
    centres: list[Array | None] = [None] * len(objects)
    if depth is not None and objects:
        centres = positions(boxes, [o["centroid"] for o in objects], intr, depth, table)
    sources: list[str | None] = ["depth" if c is not None else None for c in centres]
    for i, given in enumerate(client_positions):
        if given is not None:
            centres[i], sources[i] = camera.point_in(given), "client"
    for o, c, src in zip(objects, centres, sources, strict=True):
        o["position"] = None if c is None else camera.point_out(c)
        o["position_source"] = src
    for hand, shape in zip(hands, shapes, strict=True):
        hand["space"] = _hand(hand, shape, camera, depth, table, table_reason, centres)
    answer["space"] = {
        "frame": camera.frame,
        "depth": depth is not None,
        "table": None if table is None else _table_out(table, camera),
        "table_reason": table_reason,
    }


def _table(
    camera: Camera, depth: DepthMap | None, hands: list[dict[str, Any]], boxes: list[Box | None]
) -> tuple[Plane | None, str | None]:
    if camera.table is not None:
        return camera.table, None
    if depth is None:
        return None, "no depth frame to fit the table to, and no camera.table"
    masks: list[Box] = [b for b in boxes if b is not None]
    for hand in hands:
        lm = np.asarray(hand["landmarks"], dtype=np.float64)
        x0, y0 = lm.min(axis=0)
        x1, y1 = lm.max(axis=0)
        masks.append((float(x0), float(y0), float(x1), float(y1)))
    around = [b for b in boxes if b is not None]
    plane = fit_table(depth, camera.intrinsics, masks, camera.to_robot, around=around)
    if plane is None:
        return None, "no plane in the depth holds enough readings to be the table"
    return plane, None


def _table_out(plane: Plane, camera: Camera) -> dict[str, Any]:
    return {"normal": camera.direction_out(plane.normal), "point": camera.point_out(plane.point),
            "source": plane.source, "inliers": plane.inliers,
            "rms_m": round(plane.rms_m, 5)}  # fmt: skip


def _hand(
    hand: dict[str, Any],
    shape: Array | None,
    camera: Camera,
    depth: DepthMap | None,
    table: Plane | None,
    table_reason: str | None,
    centres: list[Array | None],
) -> dict[str, Any] | None:
    placed = place(hand["landmarks"], camera.intrinsics, depth, shape)
    if placed is None:
        why = (
            "no depth reading on the hand and no world_landmarks to place it by"
            if depth is not None
            else "no depth frame and no world_landmarks: the hand cannot be placed in metres"
        )
        return {"landmarks": [None] * 21, "sources": ["none"] * 21, "placed_by": "depth only",
                "ray": None, "pointed_place": None, "reason": why}  # fmt: skip
    found = ray(placed, camera.line)
    out: dict[str, Any] = {
        "landmarks": _landmarks(placed, camera),
        "sources": list(placed.sources),
        "placed_by": placed.placed_by,
        "ray": None,
        "pointed_place": None,
        "reason": None,
    }
    if found is None:
        out["reason"] = f"the index finger's landmarks that {camera.line} needs have no depth"
        return out
    out["ray"] = {
        "origin": camera.point_out(found.origin),
        "direction": camera.direction_out(found.direction),
        "line": found.line,
    }
    for ranked in hand["ranking"]:
        c = centres[ranked["index"]]
        ranked["angle_deg"] = None if c is None else round(found.angle_to(c), 3)
    target = hand.get("target")
    if target is not None:
        c = centres[target["index"]]
        target["angle_deg"] = None if c is None else round(found.angle_to(c), 3)
    out["pointed_place"], out["reason"] = _place(found, table, table_reason, camera)
    return out


def _landmarks(placed: Hand3D, camera: Camera) -> list[list[float] | None]:
    return [camera.point_out(p) if np.isfinite(p).all() else None for p in placed.points]


def _place(
    found: Ray, table: Plane | None, table_reason: str | None, camera: Camera
) -> tuple[dict[str, Any] | None, str | None]:
    if table is None:
        return None, table_reason
    spot = hit(found, table, RAY_ERROR_DEG)
    if isinstance(spot, str):
        return None, spot
    out = {
        "point": camera.point_out(spot.point),
        "distance_m": round(spot.distance_m, 4),
        "across_m": round(spot.across_m, 4),
        "along_m": round(spot.along_m, 4),
    }
    return out, None

"""Answers in metres (the service's ``docs/depth.md``): the camera a request describes, a depth
frame as the 16-bit PNG the service takes, and the 3D part of an answer, typed."""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

Vector = tuple[float, float, float]


@dataclass(frozen=True)
class Camera:
    """The colour camera: pinhole intrinsics in pixels of the colour frame (a depth frame must be
    aligned to it pixel for pixel), Brown–Conrady ``distortion`` (k1, k2, p1, p2[, k3]), the
    rigid 4 × 4 ``to_robot`` transform (rows) from the camera to the robot's base (with it every
    3D input and answer is in the robot's frame), the depth PNG's unit, a known table plane
    (``{"normal": [...], "point": [...]}`` in the answer's frame) and the ray's finger line."""

    fx: float
    fy: float
    cx: float
    cy: float
    distortion: Sequence[float] | None = None
    to_robot: Sequence[Sequence[float]] | None = None
    depth_scale: float = 0.001
    table: dict[str, Sequence[float]] | None = None
    line: str | None = None

    def as_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}
        if self.distortion is not None:
            out["distortion"] = list(self.distortion)
        if self.to_robot is not None:
            out["to_robot"] = [list(row) for row in self.to_robot]
        if self.depth_scale != 0.001:
            out["depth_scale"] = self.depth_scale
        if self.table is not None:
            out["table"] = {k: list(v) for k, v in self.table.items()}
        if self.line is not None:
            out["line"] = self.line
        return out


def camera_json(camera: Camera | dict[str, Any] | None) -> dict[str, Any] | None:
    return camera.as_json() if isinstance(camera, Camera) else camera


def depth_png(rows: Any) -> bytes:
    """A depth frame in millimetres (rows of whole numbers 0–65535, 0: no reading; a list of
    lists, or a numpy array of any integer type) as the 16-bit single-channel PNG the service
    takes, with nothing but the standard library."""
    data = rows.tolist() if hasattr(rows, "tolist") else rows
    lines: list[bytes] = []
    width = None
    for row in data:
        values = [int(v) for v in row]
        if width is None:
            width = len(values)
        if len(values) != width or not width:
            raise ValueError("the depth's rows must all be as long, and not empty")
        if min(values) < 0 or max(values) > 65535:
            raise ValueError("depth in millimetres must be 0 to 65535")
        lines.append(b"\0" + struct.pack(f">{width}H", *values))
    if width is None:
        raise ValueError("the depth has no rows")

    def chunk(kind: bytes, body: bytes) -> bytes:
        crc = zlib.crc32(kind + body) & 0xFFFFFFFF
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", crc)

    header = struct.pack(">IIBBBBB", width, len(lines), 16, 0, 0, 0, 0)  # 16-bit grey
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(b"".join(lines), 6))
        + chunk(b"IEND", b"")
    )


def _vector(v: Iterable[float] | None) -> Vector | None:
    if v is None:
        return None
    x, y, z = (float(a) for a in v)
    return (x, y, z)


@dataclass(frozen=True)
class Ray:
    origin: Vector  # the fingertip, metres, in the answer's frame
    direction: Vector  # unit
    line: str

    @classmethod
    def of(cls, d: dict[str, Any]) -> Ray:
        origin, direction = _vector(d["origin"]), _vector(d["direction"])
        assert origin is not None and direction is not None
        return cls(origin, direction, str(d["line"]))


@dataclass(frozen=True)
class Place:
    point: Vector  # where the ray meets the table, metres, in the answer's frame
    distance_m: float  # from the ray's origin
    across_m: float  # 1 sigma across the ray's track
    along_m: float  # 1 sigma along it

    @classmethod
    def of(cls, d: dict[str, Any]) -> Place:
        point = _vector(d["point"])
        assert point is not None
        return cls(point, float(d["distance_m"]), float(d["across_m"]), float(d["along_m"]))


@dataclass(frozen=True)
class HandSpace:
    """A hand in metres: its 21 landmarks (None where unknown), how it was placed, its ray and
    where that meets the table, or why either is missing."""

    landmarks: list[Vector | None]
    placed_by: str  # "depth", "depth only" or "pixels"
    ray: Ray | None
    pointed_place: Place | None
    reason: str | None

    @classmethod
    def of(cls, d: dict[str, Any]) -> HandSpace:
        return cls(
            [_vector(p) for p in d["landmarks"]],
            str(d["placed_by"]),
            Ray.of(d["ray"]) if d.get("ray") else None,
            Place.of(d["pointed_place"]) if d.get("pointed_place") else None,
            d.get("reason"),
        )

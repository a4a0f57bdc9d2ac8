"""A hand in metres, in the camera frame: its 21 landmarks placed by the depth and by the hand's
metric shape.

MediaPipe's landmark model gives, beside the pixels, the hand's metric shape (its "world
landmarks": metres, origin at the hand's centre, x right, y down, z away from the camera as the
model sees its crop: along the ray through the hand, which :func:`place` turns to the camera's
axes, ``view_rotation``). Its shape is good to about a centimetre but its position is unknown;
the depth image gives positions but not everywhere on a hand (holes, the finger's edge, a
fingertip that covers a few pixels). The hand is placed by both:

1. each landmark's depth is read in a window scaled to a finger's width at the palm's depth
   (:meth:`app.depth.depthmap.DepthMap.at`: the nearest supported cluster, so that a finger in
   front of the table reads as the finger);
2. the shape is translated to where it best explains the landmarks' pixels and those depths, a
   least-squares fit reweighted against outliers (Huber): so a flying pixel, or a fingertip read
   on the table behind it, does not move the hand;
3. each landmark is then its depth reading, where it agrees with the placed shape within
   ``AGREE_M``; else the placed shape's point.

Without the shape (a keypoints client that sends pixels alone) the landmarks are their depth
readings, and those without one are left out. Without any depth the shape is placed by its pixels
alone, its distance set by its metric size: to about a tenth of the distance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.depth.camera import Intrinsics
from app.depth.depthmap import DepthMap, noise_m

Array = npt.NDArray[np.float64]
PALM = (0, 1, 5, 9, 13, 17)  # the wrist and the fingers' bases: large, flat, read well
FINGER_WIDTH_M = 0.016
AGREE_M = 0.025  # a landmark's depth reading is used when within this of the placed shape
READ_SD_M = 0.003  # a reading's error beyond the camera's noise (the window, the skin model)
SHAPE_SD_M = 0.008  # the placed shape's error along z, a landmark
HUBER_M = 0.01  # residuals beyond this are down-weighted (the shape's error is about this)
REJECT_M = 0.025  # and beyond this, once the fit has settled, left out
# a landmark is a joint's centre; the depth reads the skin in front of it: half the wrist's, the
# palm's or the finger's thickness there nearer the camera (an adult hand's, in metres)
SKIN_M = np.array([0.025, 0.015, 0.010, 0.009, 0.008,  # wrist, thumb CMC .. tip
                   0.011, 0.0085, 0.0085, 0.0085,  # index MCP .. tip
                   0.012, 0.009, 0.009, 0.009,  # middle
                   0.012, 0.0085, 0.0085, 0.0085,  # ring
                   0.011, 0.0075, 0.0075, 0.0075])  # little  # fmt: skip
SURFACE_M = float(SKIN_M[8])  # at a fingertip


@dataclass(frozen=True)
class Hand3D:
    """A hand's landmarks in the camera frame (21, 3), NaN where unknown, and where each came
    from: ``"depth"`` (its own reading), ``"shape"`` (the placed metric shape), ``"none"``."""

    points: Array
    sources: tuple[str, ...]
    placed_by: str  # "depth" (the shape placed by depth), "depth only", "pixels" (no depth)

    def has(self, *indices: int) -> bool:
        return bool(np.isfinite(self.points[list(indices)]).all())


def view_rotation(centre: npt.ArrayLike) -> Array:
    """The rotation (3, 3) that takes the camera's axis (0, 0, 1) to the ray through ``centre``
    (a point or a ray, camera frame): the frame the landmark model sees a crop around it in, so
    its metric shape is in (``X_camera = R @ X_shape``)."""
    z = np.asarray(centre, dtype=np.float64)
    z = z / np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def place(
    px: npt.ArrayLike,
    intrinsics: Intrinsics,
    depth: DepthMap | None,
    shape: npt.ArrayLike | None,
) -> Hand3D | None:
    """The hand in metres (module docstring); None when neither depth nor shape places it."""
    p = np.asarray(px, dtype=np.float64).reshape(21, 2)
    q = intrinsics.normalized(p)
    world = None
    if shape is not None:  # from the crop's view (the ray through the hand) to the camera's
        centre = np.r_[q.mean(axis=0), 1.0]
        world = np.asarray(shape, dtype=np.float64).reshape(21, 3) @ view_rotation(centre).T
    z, ok = np.full(21, np.nan), np.zeros(21, bool)
    if depth is not None:
        z, ok = _read(p, q, intrinsics, depth, world)
    z = z + _skin(q, world)
    if world is None:
        if not ok.any():
            return None
        points = np.where(ok[:, None], np.c_[q * z[:, None], z], np.nan)
        sources = tuple("depth" if k else "none" for k in ok)
        return Hand3D(points, sources, "depth only")
    t = _translation(q, world, z, ok)
    if t is None:
        return None
    # each landmark on its pixel's ray, at the depth of its reading and of the placed shape
    # weighted by their errors; the shape's alone where the reading disagrees or is missing
    shape_z = world[:, 2] + t[2]
    read_sd = np.sqrt(noise_m(np.where(ok, z, 1.0)) ** 2 + READ_SD_M**2)
    agree = ok & (np.abs(z - shape_z) < np.maximum(AGREE_M, 4 * read_sd))
    wr, ws = 1 / read_sd**2, 1 / SHAPE_SD_M**2
    zz = np.where(agree, (np.where(agree, z, 0) * wr + shape_z * ws) / (wr + ws), shape_z)
    points = np.c_[q * zz[:, None], zz]
    sources = tuple("depth" if a else "shape" for a in agree)
    return Hand3D(points, sources, "depth" if ok.any() else "pixels")


BONE_AT = {0: (0, 9), 1: (1, 2), 2: (1, 3), 3: (2, 4), 4: (3, 4), 5: (5, 6), 6: (5, 7),
           7: (6, 8), 8: (7, 8), 9: (9, 10), 10: (9, 11), 11: (10, 12), 12: (11, 12),
           13: (13, 14), 14: (13, 15), 15: (14, 16), 16: (15, 16), 17: (17, 18), 18: (17, 19),
           19: (18, 20), 20: (19, 20)}  # fmt: skip


def _skin(q: Array, world: Array | None) -> Array:
    """How far behind the skin the depth reads each landmark's joint centre lies, along z: half
    the thickness there (``SKIN_M``) where the bone crosses the view, more where it points along
    it (the view meets the bone's side before the skin over the joint: r / sin of the angle
    between them, at most 2.5 r). Without the shape the bones' directions are unknown: r."""
    if world is None:
        return SKIN_M.copy()
    view = np.c_[q, np.ones(21)]
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    bones = np.array([world[b] - world[a] for a, b in (BONE_AT[i] for i in range(21))])
    bones /= np.maximum(np.linalg.norm(bones, axis=1, keepdims=True), 1e-9)
    sin = np.linalg.norm(np.cross(view, bones), axis=1)
    return np.asarray(SKIN_M / np.maximum(sin, 0.4))


def _read(
    px: Array, q: Array, intrinsics: Intrinsics, depth: DepthMap, world: Array | None
) -> tuple[Array, npt.NDArray[np.bool_]]:
    """Each landmark's depth reading: the palm's first, in a window of a finger's width at a
    guessed distance, then every landmark's in a window of a finger's width there; readings
    more than a hand's length from the palm's are dropped."""
    guess = 0.6 if world is None else _distance_from_size(q, world)
    palm_r = max(1, round(0.5 * intrinsics.fx * FINGER_WIDTH_M / guess))
    zp, okp = depth.at(px[list(PALM)], palm_r)
    palm_z = float(np.median(zp[okp])) if okp.any() else guess
    r = max(1, round(0.5 * intrinsics.fx * FINGER_WIDTH_M / palm_z))
    z, ok = depth.at(px, r)
    if okp.any():
        ok &= np.abs(z - palm_z) < 0.25
    return z, ok


def _distance_from_size(q: Array, world: Array) -> float:
    """How far a hand of this metric size must be to look this size in the image."""
    spread_q = float(np.linalg.norm(q - q.mean(axis=0), axis=1).mean())
    spread_w = float(np.linalg.norm(world[:, :2] - world[:, :2].mean(axis=0), axis=1).mean())
    if spread_q <= 1e-9:
        return 1.0
    return float(np.clip(spread_w / spread_q, 0.1, 10.0))


def _translation(q: Array, world: Array, z: Array, ok: npt.NDArray[np.bool_]) -> Array | None:
    """The translation t that puts ``world + t`` on the landmarks' rays (x = q·z) and at their
    depth readings, by iteratively reweighted least squares (Huber). Pixel rows are in lateral
    metres (the residual times the depth), depth rows in metres: both of the order of the
    shape's own error, so weighted alike."""
    rows, rhs = [], []
    for i in range(21):
        qx, qy = q[i]
        wx, wy, wz = world[i]
        rows.append([1.0, 0.0, -qx])
        rhs.append(qx * wz - wx)
        rows.append([0.0, 1.0, -qy])
        rhs.append(qy * wz - wy)
        if ok[i]:
            rows.append([0.0, 0.0, 1.0])
            rhs.append(z[i] - wz)
    a, b = np.asarray(rows), np.asarray(rhs)
    weights = np.ones(len(b))
    t = None
    for k in range(10):
        sw = np.sqrt(weights)
        sol, *_ = np.linalg.lstsq(a * sw[:, None], b * sw, rcond=None)
        if not np.isfinite(sol).all():
            return None
        t = sol
        resid = np.abs(a @ t - b)
        weights = np.where(resid <= HUBER_M, 1.0, HUBER_M / np.maximum(resid, 1e-12))
        if k >= 4:  # then readings far off are left out: a curled finger's pixel shows the
            # knuckles in front of it, and those would pull the whole hand forward
            weights[resid > REJECT_M] = 0.0
    if t is None or t[2] + float(world[:, 2].mean()) <= 0:
        return None
    return np.asarray(t, dtype=np.float64)

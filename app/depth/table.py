"""The table: a plane fitted to the depth (or given by the client), and where a ray meets it.

The fit (:func:`fit_table`) takes the depth on a grid of about ``SAMPLES`` pixels around the
objects (the table is what they stand on: the floor beyond it is often larger in the frame),
leaves out the hands and the objects (their boxes, grown by a quarter), and runs RANSAC with a
seeded generator (the same frame gives the same plane): three points make a candidate, the
readings within 3 σ of the depth's noise at their distance (at least 1 cm) are its inliers, the
candidate with the most wins and is refined by least squares on its inliers. Where the camera's
transform to the robot is known, a candidate must be level in the robot's frame (within
``UP_DEG``: a wall or the person's chest is not the table), and of the level planes that hold at
least ``LEVEL_SHARE`` of the most readings the highest wins: the floor beyond the table is level
too, and often larger in the frame.

The pointed place (:func:`hit`) is where the ray meets the plane, in front of the hand; its
uncertainty is the spread that the ray's angular error gives at that distance: across the ray's
track ``distance · tan(error)``, along it that over the cosine of the angle between the ray and
the table's normal.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.depth.camera import Intrinsics, Transform
from app.depth.depthmap import DepthMap, noise_m
from app.depth.ray import Ray

Array = npt.NDArray[np.float64]
SAMPLES = 6000
ITERATIONS = 150
UP_DEG = 10.0
LEVEL_SHARE = 0.3  # a level with this share of the most readings of any level may be the table
BAND_M = 0.03  # the half height of a level
MIN_INLIERS = 200
GROW = 0.1  # the rectangle around the objects the fit looks in, grown by this share of its size


@dataclass(frozen=True)
class Plane:
    """``normal · X + offset = 0``, the normal unit and facing the camera (``offset > 0``)."""

    normal: Array
    offset: float
    source: str  # "fitted" or "client"
    point: Array  # the middle of the readings it was fitted to, or the client's point
    inliers: int = 0
    rms_m: float = 0.0


@dataclass(frozen=True)
class Place:
    point: Array
    distance_m: float  # from the ray's origin
    across_m: float  # 1 σ, across the ray's track on the table
    along_m: float  # 1 σ, along it


def plane_from(normal: npt.ArrayLike, point: npt.ArrayLike, source: str) -> Plane | None:
    n = np.asarray(normal, dtype=np.float64)
    length = float(np.linalg.norm(n))
    if not np.isfinite(length) or length < 1e-9:
        return None
    n = n / length
    p = np.asarray(point, dtype=np.float64)
    d = -float(n @ p)
    if d < 0:
        n, d = -n, -d
    return Plane(n, d, source, p)


Box = tuple[float, float, float, float]


def fit_table(
    depth: DepthMap,
    intrinsics: Intrinsics,
    masks: Sequence[Box],
    to_robot: Transform | None = None,
    around: Sequence[Box] = (),
    seed: int = 0,
) -> Plane | None:
    """The table's plane (module docstring); None when no plane has ``MIN_INLIERS`` readings.
    ``masks``: the boxes (x0, y0, x1, y1, pixels) of what stands on or over the table, left
    out; ``around``: the objects' boxes, the table being what they stand on: the fit looks in
    the rectangle that holds them, grown by ``GROW`` of its size (where there are none,
    everywhere)."""
    h, w = depth.metres.shape
    x_lo, y_lo, x_hi, y_hi = 0.0, 0.0, float(w), float(h)
    if around:
        b = np.asarray(around, dtype=np.float64)
        lo, hi = b[:, :2].min(axis=0), b[:, 2:].max(axis=0)
        grow = GROW * np.maximum(hi - lo, 0.1 * np.array([w, h]))
        x_lo, y_lo = np.maximum(lo - grow, 0)
        x_hi, y_hi = np.minimum(hi + grow, [w, h])
    area = max(1.0, (x_hi - x_lo) * (y_hi - y_lo))
    step = max(1, int(math.sqrt(area / SAMPLES)))
    ys, xs = np.mgrid[
        int(y_lo) + step // 2 : int(y_hi) : step, int(x_lo) + step // 2 : int(x_hi) : step
    ]
    keep = depth.metres[ys, xs] > 0
    for x0, y0, x1, y1 in masks:
        gx, gy = 0.25 * (x1 - x0), 0.25 * (y1 - y0)
        keep &= ~((xs >= x0 - gx) & (xs <= x1 + gx) & (ys >= y0 - gy) & (ys <= y1 + gy))
    px = np.stack([xs[keep], ys[keep]], axis=1).astype(np.float64)
    if len(px) < MIN_INLIERS:
        return None
    pts = intrinsics.unproject(px, depth.metres[ys[keep], xs[keep]])
    tol = np.maximum(0.01, 3 * noise_m(pts[:, 2]))
    up = None
    if to_robot is not None:  # the robot's up, in the camera frame
        up = to_robot.rotation.T @ np.array([0.0, 0.0, 1.0])
    if up is not None:  # the table's height first: the highest level of many readings
        band = _level(pts @ up, tol)
        if band is None:
            return None
        pts, tol = pts[band], tol[band]
    best = _ransac(pts, tol, up, seed)
    if best is None:
        return None
    n, a = best
    inliers = pts[np.abs((pts - a) @ n) < tol]
    centre = inliers.mean(axis=0)
    spread = inliers - centre
    _, vectors = np.linalg.eigh(spread.T @ spread)
    n = vectors[:, 0]  # the direction the readings spread least along
    d = -float(n @ centre)
    if d < 0:
        n, d = -n, -d
    rms = float(np.sqrt(np.mean((inliers @ n + d) ** 2)))
    return Plane(n, d, "fitted", centre, len(inliers), rms)


def _level(height: Array, tol: Array) -> npt.NDArray[np.bool_] | None:
    """The readings near the highest level that holds ``LEVEL_SHARE`` of the most readings of
    any level (and ``MIN_INLIERS``): levels are 1 cm bins of the height along the robot's up,
    each counting the readings within ``BAND_M`` of it."""
    reach = round(BAND_M / 0.01)
    lo = float(height.min()) - reach * 0.01
    counts = np.bincount(np.floor((height - lo) / 0.01).astype(np.int64))
    counts = np.pad(counts, (0, reach + 1)).astype(np.float64)
    near = np.convolve(counts, np.ones(2 * reach + 1), mode="same")
    enough = max(float(MIN_INLIERS), LEVEL_SHARE * float(near.max()))
    levels = np.flatnonzero(near >= enough)
    if not levels.size:
        return None
    top = int(levels.max())  # the highest bin near enough readings
    # the level itself: the fullest bin near it, and the median height of that bin's readings
    window = slice(max(0, top - 2 * reach), top + 1)
    fullest = window.start + int(np.argmax(counts[window]))
    at = np.abs(height - (lo + (fullest + 0.5) * 0.01)) <= 0.01
    level = float(np.median(height[at]))
    within: npt.NDArray[np.bool_] = np.abs(height - level) < np.maximum(tol, BAND_M)
    return within


def _ransac(pts: Array, tol: Array, up: Array | None, seed: int) -> tuple[Array, Array] | None:
    """The plane (normal, a point on it) with the most inliers of ``ITERATIONS`` seeded
    candidates, each within ``UP_DEG`` of ``up`` where it is known."""
    if len(pts) < MIN_INLIERS:
        return None
    rng = np.random.default_rng(seed)
    a, b, c = pts[rng.integers(0, len(pts), (3, ITERATIONS))]  # all candidates at once
    n = np.cross(b - a, c - a)
    length = np.linalg.norm(n, axis=1)
    ok = length > 1e-9  # three points on a line (or one point twice) make no plane
    n[ok] /= length[ok, None]
    if up is not None:
        ok &= np.abs(n @ up) >= math.cos(math.radians(UP_DEG))
    n, a = n[ok], a[ok]
    if not len(n):
        return None
    counts = (np.abs(pts @ n.T - (a * n).sum(axis=1)) < tol[:, None]).sum(axis=0)
    best = int(np.argmax(counts))
    return (n[best], a[best]) if counts[best] >= MIN_INLIERS else None


def hit(ray: Ray, plane: Plane, error_deg: float) -> Place | str:
    """Where the ray meets the plane, or why it does not."""
    cos = float(plane.normal @ ray.direction)
    if abs(cos) < 1e-3:
        return "the ray runs parallel to the table"
    t = -(float(plane.normal @ ray.origin) + plane.offset) / cos
    if t <= 0:
        return "the ray points away from the table"
    across = t * math.tan(math.radians(error_deg))
    return Place(ray.origin + t * ray.direction, t, across, across / abs(cos))

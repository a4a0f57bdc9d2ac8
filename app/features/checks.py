"""What input the features can be made from: finite numbers of the right shapes, an image of
positive size, coordinates within ``margin`` of it; anything else is :class:`FeatureError`
(a 422 in the service)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

# How far outside the image (as a fraction of its width / height) a coordinate may lie before it is
# refused. MediaPipe reports landmarks of a hand at the image border slightly outside the frame.
DEFAULT_MARGIN = 0.25


class FeatureError(ValueError):
    """The landmarks, objects or image size cannot be turned into model input."""


def check_coordinates(
    landmarks: Sequence[npt.ArrayLike],
    centroids: npt.ArrayLike,
    image_size: tuple[float, float],
    margin: float = DEFAULT_MARGIN,
) -> None:
    """The range rule of :func:`encode_batch` on its own, for hands that are encoded later in a
    batch: no landmark or centroid more than ``margin`` of the image outside it."""
    if _all_well_inside(landmarks, centroids, image_size, margin):
        return  # the common case, in a few array operations; else each part's check names it
    size = _finite_array([image_size], "image size")
    if (size <= 0).any():
        raise FeatureError("image width and height must be positive")
    for i, lm in enumerate(landmarks):
        pts = _finite_array(lm, "landmarks")
        _check_inside(pts[None] / size[:, None, :], None, size, margin, f"hand {i}: landmark")
    cen = _finite_array(centroids, "object centroids").reshape(1, -1, 2)
    if cen.shape[1]:
        _check_inside(cen / size[:, None, :], None, size, margin, "object centroid")


def _all_well_inside(
    landmarks: Sequence[npt.ArrayLike],
    centroids: npt.ArrayLike,
    image_size: tuple[float, float],
    margin: float,
) -> bool:
    """Whether the image size is positive and every point finite and inside the image's margin
    by more than a rounding error (a point that close to the margin's edge is left to the exact
    check, which also names what is wrong)."""
    try:
        w, h = float(image_size[0]), float(image_size[1])
        parts = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in (*landmarks, centroids)]
    except (TypeError, ValueError, IndexError):
        return False
    if not (0 < w < math.inf and 0 < h < math.inf):
        return False
    points = np.concatenate(parts) if len(parts) > 1 else parts[0]
    if not len(points):
        return True
    low, high = points.min(axis=0), points.max(axis=0)  # NaN in, NaN out: it fails below
    a, b = -margin + 1e-9, 1.0 + margin - 1e-9
    return bool(low[0] >= a * w and low[1] >= a * h and high[0] <= b * w and high[1] <= b * h)


def _finite_array(value: npt.ArrayLike, what: str) -> npt.NDArray[np.float64]:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FeatureError(f"{what} must be numbers") from exc
    if not np.isfinite(arr).all():
        raise FeatureError(f"{what} must be finite (no NaN or infinity)")
    return arr


def _check_inside(
    normalised: npt.NDArray[np.float64],
    which: npt.NDArray[np.bool_] | None,
    size: npt.NDArray[np.float64],
    margin: float,
    what: str,
) -> None:
    """Refuse points (normalised by the image size) more than ``margin`` outside [0, 1]."""
    outside = ((normalised < -margin) | (normalised > 1.0 + margin)).any(axis=-1)
    if which is not None:
        outside &= which
    if outside.any():
        b, i = np.argwhere(outside)[0]
        w, h = size[b]
        x, y = normalised[b, i] * size[b]
        raise FeatureError(
            f"{what} {i} at ({x:.6g}, {y:.6g}) lies far outside the {w:g}x{h:g} image "
            f"(more than {margin:.0%} of its size)"
        )

"""The geometry of a hand and its objects, in pixels: the index finger's lines, the angle of each
object from them, the hand's shape, box centroids (``app/features/__init__.py`` says what each
feature is and why)."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from app.features.checks import FeatureError, _finite_array

NUM_LANDMARKS = 21
WRIST = 0
INDEX_MCP, INDEX_PIP, INDEX_DIP, INDEX_TIP = 5, 6, 7, 8
# Below this length (pixels) a vector has no direction.
_EPS_PX = 1e-6


def box_centroids(boxes: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Centres of boxes ``[x0, y0, x1, y1]`` (N, 4) -> (N, 2); a box must have x1 ≥ x0, y1 ≥ y0."""
    b = _finite_array(boxes, "boxes")
    if b.ndim != 2 or b.shape[1] != 4:
        raise FeatureError(f"boxes must have shape (N, 4) as [x0, y0, x1, y1], got {b.shape}")
    if np.any(b[:, 2] < b[:, 0]) or np.any(b[:, 3] < b[:, 1]):
        raise FeatureError("a box must satisfy x1 >= x0 and y1 >= y0")
    return np.stack([(b[:, 0] + b[:, 2]) / 2.0, (b[:, 1] + b[:, 3]) / 2.0], axis=1)


def _finger_lines(lm: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """The index finger's lines through its tip, (..., 21, 2) -> (..., 3, 2) pixels: TIP − DIP,
    TIP − PIP, TIP − MCP; a line of (numerically) zero length takes the next longer one's."""
    lines = lm[..., INDEX_TIP : INDEX_TIP + 1, :] - lm[..., [INDEX_DIP, INDEX_PIP, INDEX_MCP], :]
    short = (lines[..., :2, 0] ** 2 + lines[..., :2, 1] ** 2) < _EPS_PX**2  # (..., 2)
    if short.any():  # rare: keep the common path to a few array operations
        for k in (1, 0):  # PIP first, so that a DIP on the tip falls through to the MCP
            lines[..., k, :] = np.where(short[..., k, None], lines[..., k + 1, :], lines[..., k, :])
    return lines


def finger_vectors(landmarks: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The pointing direction per hand, (..., 21, 2) -> (..., 2), in pixels.

    TIP − DIP as in the paper; where that is (numerically) zero, TIP − PIP, then TIP − MCP. The
    result is zero only when the whole index finger is one point.
    """
    out: npt.NDArray[np.float64] = _finger_lines(np.asarray(landmarks, dtype=np.float64))[..., 0, :]
    return out


def hand_shape(landmarks: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The ``hand`` feature, (..., 21, 2) pixels -> (..., 21, 2): landmarks relative to the wrist,
    divided by the largest wrist-to-landmark distance (all zeros for a hand collapsed to a point).
    """
    lm = np.asarray(landmarks, dtype=np.float64)
    rel = lm - lm[..., WRIST : WRIST + 1, :]
    size = np.sqrt((rel**2).sum(-1)).max(-1)  # (...,)
    size = np.where(size > _EPS_PX, size, 1.0)
    out: npt.NDArray[np.float64] = rel / size[..., None, None]
    return out


def _angles_to(finger: npt.NDArray[np.float64], to_obj: npt.NDArray[np.float64]) -> Any:
    """θ between finger vectors and tip -> centroid vectors (shapes that broadcast, last axis
    (x, y)): atan2(|f × v|, f · v), exact near 0 and π where arccos of a normalised dot product
    is not, and 0 (not NaN) when v is zero; π/2 where the finger has no direction."""
    cross = finger[..., 0] * to_obj[..., 1] - finger[..., 1] * to_obj[..., 0]
    dot = finger[..., 0] * to_obj[..., 0] + finger[..., 1] * to_obj[..., 1]
    theta = np.arctan2(np.abs(cross), dot)
    no_direction = (finger[..., 0] ** 2 + finger[..., 1] ** 2) < _EPS_PX**2
    if no_direction.any():
        theta = np.where(no_direction, np.pi / 2.0, theta)
    return theta


def relation_angles(landmarks: npt.ArrayLike, centroids: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """θ between the finger vector and tip → centroid, (..., 21, 2) and (..., N, 2) -> (..., N)."""
    lm = np.asarray(landmarks, dtype=np.float64)
    c = np.asarray(centroids, dtype=np.float64)
    to_obj = c - lm[..., None, INDEX_TIP, :]  # (..., N, 2)
    theta: npt.NDArray[np.float64] = _angles_to(finger_vectors(lm)[..., None, :], to_obj)
    return theta


def finger_angles(landmarks: npt.ArrayLike, centroids: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The ``angles`` feature, (..., 21, 2) and (..., N, 2) -> (..., N, 3): θ of each object from
    the index finger's lines through its tip: DIP -> TIP (the paper's ``relation``), PIP -> TIP and
    MCP -> TIP, each falling back to the next when it has no length. The longer lines are
    steadier: MediaPipe's DIP and TIP lie a few pixels apart."""
    lm = np.asarray(landmarks, dtype=np.float64)
    c = np.asarray(centroids, dtype=np.float64)
    to_obj = c - lm[..., None, INDEX_TIP, :]  # (..., N, 2)
    theta: npt.NDArray[np.float64] = _angles_to(
        _finger_lines(lm)[..., None, :, :], to_obj[..., :, None, :]
    )  # (..., N, 3)
    return theta

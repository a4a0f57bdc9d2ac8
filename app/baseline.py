"""The line baseline of Ali et al., which MM-ITF is compared against.

An MLP on the 21 landmarks decides whether the hand points (its ONNX file is
``weights/baseline_mlp.onnx``, input ``hand`` (B, 42) from :func:`hand_vector`, output ``pointing``
(B,) in [0, 1]). If it points, the target is the object whose centroid lies nearest to the line
through the wrist (landmark 0) and the index tip (8), among the objects beyond the tip.

Scores, so the baseline answers in the same shape as MM-ITF (one per object, then the non-object
token; the highest is the answer): the non-object token gets 1 − p, the nearest object beyond the
tip gets p, and every other object beyond the tip p · exp(−(d − d_min) / s), where d is its distance
from the line and s the wrist-to-tip length; objects behind the tip get 0. So the top token is the
nearest object when p ≥ 0.5 and "not pointing" otherwise, and objects rank by distance.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from app.features import INDEX_TIP, WRIST, FeatureError, hand_shape

FloatArray = npt.NDArray[np.float64]


def hand_vector(landmarks: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """Landmarks (..., 21, 2) in pixels -> (..., 42): the ``hand`` feature of
    :func:`app.features.hand_shape` (wrist-relative, divided by the largest wrist-to-landmark
    distance, so position and size drop out and the in-image orientation stays), flattened."""
    lm = np.asarray(landmarks, dtype=np.float64)
    if lm.shape[-2:] != (21, 2):
        raise FeatureError(f"landmarks must be 21 points of (x, y), got shape {lm.shape[-2:]}")
    out: npt.NDArray[np.float32] = hand_shape(lm).reshape(*lm.shape[:-2], 42).astype(np.float32)
    return out


def line_distances(
    landmarks: npt.ArrayLike, centroids: npt.ArrayLike
) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """Distance of each centroid (N, 2) from the wrist -> tip line, and whether it lies beyond the
    tip (in pixels). A hand whose wrist and tip coincide has no line: nothing is beyond it."""
    lm = np.asarray(landmarks, dtype=np.float64)
    c = np.asarray(centroids, dtype=np.float64).reshape(-1, 2)
    tip, wrist = lm[INDEX_TIP], lm[WRIST]
    axis = tip - wrist
    length = float(np.linalg.norm(axis))
    if length < 1e-9:
        return np.full(len(c), np.inf), np.zeros(len(c), dtype=bool)
    u = axis / length
    rel = c - tip
    along = rel @ u
    dist = np.abs(rel[:, 0] * u[1] - rel[:, 1] * u[0])
    return dist, along > 0


def baseline_scores(
    landmarks: npt.ArrayLike, centroids: npt.ArrayLike, p_pointing: float
) -> FloatArray:
    """Scores (N + 1,) for the objects and, last, the non-object token."""
    lm = np.asarray(landmarks, dtype=np.float64)
    dist, beyond = line_distances(lm, centroids)
    scale = max(float(np.linalg.norm(lm[INDEX_TIP] - lm[WRIST])), 1e-9)
    scores = np.zeros(len(dist) + 1)
    scores[-1] = 1.0 - p_pointing
    if beyond.any():
        d_min = dist[beyond].min()
        scores[:-1] = np.where(beyond, p_pointing * np.exp(-(dist - d_min) / scale), 0.0)
    return scores

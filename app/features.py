"""MM-ITF's input features: pixel landmarks and object centroids -> the model's tensors.

This is the one implementation of the paper's input pipeline; training (``model_export``) and
serving (``app``) both call it, so what the model learned on is exactly what it is served.

Per hand (Müller et al., "Pointing-Guided Target Estimation via Transformer-Based Attention"):

- ``pose``     [21, 2]  the MediaPipe landmarks, x / width and y / height;
- ``objects``  [T, 2]   the object centroids normalised the same way, then the non-object token
                        (-1, -1) that stands for "this hand points at no object"; T = N + 1;
- ``relation`` [T, 1]   the angle θ ∈ [0, π] between the finger vector (index TIP − index DIP,
                        landmarks 8 and 7) and the vector from the index tip to the centroid,
                        computed in pixels (normalising x and y by different sizes would bend
                        angles);
                        −1 for the non-relation token.

Not in the paper, for the models that read it (``weights/manifest.json`` names each model's inputs):

- ``angles``   [T, 3]   θ of each object from three lines of the index finger through its tip:
                        DIP -> TIP (``relation``), PIP -> TIP and MCP -> TIP; −1 for the
                        non-relation token. The two longer lines are steadier than the
                        DIP -> TIP segment, whose two landmarks lie a few pixels apart;
- ``hand``     [21, 2]  the hand's shape: the landmarks relative to the wrist, divided by the
                        largest wrist-to-landmark distance, so position and size drop out and the
                        orientation in the image stays (a unit disc about the wrist). In ``pose``
                        a hand 60 px tall in a 1280-pixel-wide frame spans 0.05, and its finger
                        joints differ by thousandths: too little for a model to read a fist from a
                        pointing hand. The baseline's MLP reads the same values (``hand_vector``).

A batch pads every item to the longest T and carries ``mask`` [B, T], true where a token is padding.

Degenerate geometry is defined, never NaN:

- a centroid on the fingertip (|centroid − tip| ≈ 0) has θ = 0: the finger touches it;
- a zero-length finger vector falls back to the next joint down the finger (TIP − PIP, then
  TIP − MCP); if the whole index finger collapses to a point, θ = π/2 for every object, the
  expectation of θ when the direction is unknown.

Invalid input (wrong shapes, NaN or infinite values, a non-positive image size, coordinates far
outside the image) raises :class:`FeatureError`, which the service answers with a 422.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

NUM_LANDMARKS = 21
WRIST = 0
INDEX_MCP, INDEX_PIP, INDEX_DIP, INDEX_TIP = 5, 6, 7, 8

NON_OBJECT_CENTROID = -1.0  # both coordinates of the non-object token
NON_RELATION = -1.0  # the non-relation token's angle
# How far outside the image (as a fraction of its width / height) a coordinate may lie before it is
# refused. MediaPipe reports landmarks of a hand at the image border slightly outside the frame.
DEFAULT_MARGIN = 0.25
# Below this length (pixels) a vector has no direction.
_EPS_PX = 1e-6

FloatArray = npt.NDArray[np.float32]
BoolArray = npt.NDArray[np.bool_]


class FeatureError(ValueError):
    """The landmarks, objects or image size cannot be turned into model input."""


@dataclass(frozen=True)
class HandFeatures:
    """The model input for one hand. T = number of objects + 1 (the non-object token, last)."""

    pose: FloatArray  # (21, 2)
    objects: FloatArray  # (T, 2)
    relation: FloatArray  # (T, 1)
    hand: FloatArray  # (21, 2)
    angles: FloatArray  # (T, 3)

    @property
    def num_tokens(self) -> int:
        return int(self.objects.shape[0])


@dataclass(frozen=True)
class FeatureBatch:
    """A padded batch, in the ONNX contract's layout (``weights/manifest.json``)."""

    pose: FloatArray  # (B, 21, 2)
    objects: FloatArray  # (B, T, 2)
    relation: FloatArray  # (B, T, 1)
    mask: BoolArray  # (B, T), True where the token is padding
    hand: FloatArray  # (B, 21, 2)
    angles: FloatArray  # (B, T, 3)

    def __len__(self) -> int:
        return int(self.pose.shape[0])

    def as_inputs(self) -> dict[str, npt.NDArray[np.generic]]:
        """The batch as ONNX Runtime / torch input names -> arrays (a model takes those it
        names)."""
        return {
            "pose": self.pose,
            "objects": self.objects,
            "relation": self.relation,
            "mask": self.mask,
            "hand": self.hand,
            "angles": self.angles,
        }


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


def encode_batch(
    landmarks: npt.ArrayLike,
    centroids: npt.ArrayLike,
    num_objects: npt.ArrayLike,
    image_size: npt.ArrayLike,
    *,
    margin: float | None = DEFAULT_MARGIN,
) -> FeatureBatch:
    """The vectorised core: B hands, each with its own objects and image size.

    landmarks   (B, 21, 2) pixels
    centroids   (B, N, 2) pixels; row b uses its first ``num_objects[b]`` rows, the rest is ignored
    num_objects (B,) integers in [0, N]
    image_size  (B, 2) as (width, height) pixels
    margin      refuse coordinates more than this fraction of the image outside it; None: no check

    Output tokens: T = N + 1. Item b's tokens are its objects, then the non-object token at
    index ``num_objects[b]``, then padding (masked).
    """
    lm = _finite_array(landmarks, "landmarks")
    if lm.ndim != 3 or lm.shape[1:] != (NUM_LANDMARKS, 2):
        raise FeatureError(
            f"landmarks must be {NUM_LANDMARKS} points of (x, y) per hand, got shape {lm.shape[1:]}"
        )
    batch = lm.shape[0]
    cen = _finite_array(centroids, "object centroids")
    if cen.ndim != 3 or cen.shape[0] != batch or cen.shape[2] != 2:
        raise FeatureError(f"centroids must have shape ({batch}, N, 2), got {cen.shape}")
    counts = np.asarray(num_objects)
    if counts.shape != (batch,) or not np.issubdtype(counts.dtype, np.integer):
        raise FeatureError(f"num_objects must be {batch} integers")
    n_max = cen.shape[1]
    if (counts < 0).any() or (counts > n_max).any():
        raise FeatureError(f"num_objects must lie in [0, {n_max}]")
    size = _finite_array(image_size, "image size")
    if size.shape != (batch, 2):
        raise FeatureError(f"image_size must have shape ({batch}, 2) as (width, height)")
    if (size <= 0).any():
        raise FeatureError("image width and height must be positive")

    # (array methods rather than np.any / np.all: a batch of one hand is dominated by numpy's
    # per-call overhead, and these skip a Python wrapper each)
    all_real = bool((counts == n_max).all())
    real = np.arange(n_max)[None, :] < counts[:, None]  # (B, N) which centroids are objects
    scale = size[:, None, :]  # (B, 1, 2)
    pose = lm / scale
    cen_n = cen / scale
    if margin is not None:
        _check_inside(pose, None, size, margin, "landmark")
        _check_inside(cen_n, None if all_real else real, size, margin, "object centroid")
    theta = finger_angles(lm, cen)  # (B, N, 3); the first is the paper's relation

    tokens = n_max + 1
    objects = np.zeros((batch, tokens, 2), dtype=np.float32)
    angles = np.zeros((batch, tokens, 3), dtype=np.float32)
    if all_real:
        objects[:, :n_max] = cen_n
        angles[:, :n_max] = theta
    else:
        objects[:, :n_max] = np.where(real[..., None], cen_n, 0.0)
        angles[:, :n_max] = np.where(real[..., None], theta, 0.0)
    rows = np.arange(batch)
    objects[rows, counts] = NON_OBJECT_CENTROID
    angles[rows, counts] = NON_RELATION
    mask = np.arange(tokens)[None, :] > counts[:, None]
    relation = np.ascontiguousarray(angles[..., :1])
    hand = hand_shape(lm).astype(np.float32)
    return FeatureBatch(pose=pose.astype(np.float32), objects=objects, relation=relation,
                        mask=mask, hand=hand, angles=angles)  # fmt: skip


def encode_hand(
    landmarks: npt.ArrayLike,
    centroids: npt.ArrayLike,
    image_size: tuple[float, float],
    *,
    margin: float | None = DEFAULT_MARGIN,
) -> HandFeatures:
    """One hand: landmarks (21, 2) and centroids (N, 2), in pixels, of an image (width, height)."""
    lm = _finite_array(landmarks, "landmarks")
    if lm.shape != (NUM_LANDMARKS, 2):
        raise FeatureError(
            f"landmarks must be {NUM_LANDMARKS} points of (x, y), got shape {lm.shape}"
        )
    cen = _finite_array(centroids, "object centroids")
    if cen.size == 0:
        cen = cen.reshape(0, 2)
    if cen.ndim != 2 or cen.shape[1] != 2:
        raise FeatureError(f"centroids must have shape (N, 2), got {cen.shape}")
    out = encode_batch(
        lm[None],
        cen[None],
        np.array([cen.shape[0]]),
        np.asarray([image_size], dtype=np.float64),
        margin=margin,
    )
    return HandFeatures(pose=out.pose[0], objects=out.objects[0], relation=out.relation[0],
                        hand=out.hand[0], angles=out.angles[0])  # fmt: skip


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


def collate(items: Sequence[HandFeatures]) -> FeatureBatch:
    """Pad hands with different object counts into one batch; padding is masked."""
    if not items:
        raise FeatureError("cannot collate an empty list of hands")
    tokens = max(item.num_tokens for item in items)
    batch = len(items)
    pose = np.stack([item.pose for item in items]).astype(np.float32, copy=False)
    hand = np.stack([item.hand for item in items]).astype(np.float32, copy=False)
    objects = np.zeros((batch, tokens, 2), dtype=np.float32)
    angles = np.zeros((batch, tokens, 3), dtype=np.float32)
    mask = np.ones((batch, tokens), dtype=bool)
    for b, item in enumerate(items):
        t = item.num_tokens
        objects[b, :t] = item.objects
        angles[b, :t] = item.angles
        mask[b, :t] = False
    return FeatureBatch(pose=pose, objects=objects, relation=np.ascontiguousarray(angles[..., :1]),
                        mask=mask, hand=hand, angles=angles)  # fmt: skip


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

"""The model's tensors from pixel landmarks and centroids: one hand (:func:`encode_hand`), many
(:func:`encode_batch`), and hands padded into a batch (:func:`collate`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.features.checks import DEFAULT_MARGIN, FeatureError, _check_inside, _finite_array
from app.features.geometry import (
    NUM_LANDMARKS,
    finger_angles,
    hand_shape,
)

NON_OBJECT_CENTROID = -1.0  # both coordinates of the non-object token
NON_RELATION = -1.0  # the non-relation token's angle

FloatArray = npt.NDArray[np.float32]
BoolArray = npt.NDArray[np.bool_]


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

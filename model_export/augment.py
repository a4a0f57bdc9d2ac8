"""The paper's augmentation, applied jointly to a hand and its objects, streamed into batches.

Each base hand has 2 x 8 x 8 x 8 x 4 = 4,096 variants (572 base samples gave the paper 2,342,912).
Variant v decomposes, lowest factor first, into

- mirror      v % 2           x -> width − x
- shift x     (v // 2) % 8    by SHIFTS[k] · width   (SHIFTS = −10 % … +10 % in 8 even steps)
- shift y     (v // 16) % 8   by SHIFTS[k] · height
- rotation    (v // 128) % 8  by ROTATIONS_DEG[k] about the image centre (−21° … +21°, steps of 6°)
- noise       (v // 1024) % 4 Gaussian σ = NOISE_SIGMA_PX[k] (0.75, 1.5, 2.25, 3 px) added to a
                              random 30 % of the coordinates (landmarks and centroids alike)

applied in that order, in pixels. Mirroring, rotating and shifting move the hand and the objects
together, so the finger-to-object angles (the relation features) do not change; only the noise does.

Points pushed out of the image: after rotating and shifting, the whole point set (landmarks and
centroids) is translated back by the least amount that brings its bounding box inside the image,
so a shift near the border is cut short rather than losing points; where the rotated set is larger
than the image on an axis (rare: a portrait frame turned by 21°) it is centred on that axis and the
points still outside are clipped to the border. Noise is added last and clipped to the image too.
So every variant's coordinates lie in the image, as MediaPipe's and a detector's do.

``AugmentedStream`` walks one epoch as a random permutation of all (hand, variant) pairs, builds
each batch's variants on the fly (vectorised) and turns them into model input with
``app.features.encode_batch``, the same code the service runs; millions of variants never sit in
memory at once.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.features import FeatureBatch, encode_batch
from model_export.dataset import HandItems

N_MIRROR, N_SHIFT, N_ROTATION, N_NOISE = 2, 8, 8, 4
VARIANTS = N_MIRROR * N_SHIFT * N_SHIFT * N_ROTATION * N_NOISE  # 4,096
SHIFTS = np.linspace(-0.10, 0.10, N_SHIFT)
ROTATIONS_DEG = np.linspace(-21.0, 21.0, N_ROTATION)
NOISE_SIGMA_PX = np.array([0.75, 1.5, 2.25, 3.0])
NOISE_SHARE = 0.3

Int64Array = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class VariantParams:
    mirror: npt.NDArray[np.bool_]
    shift: FloatArray  # (B, 2) fraction of width, height
    rotation_deg: FloatArray
    noise_px: FloatArray


def variant_params(variant: npt.ArrayLike) -> VariantParams:
    """The transform of each variant index in [0, 4096)."""
    v = np.asarray(variant, dtype=np.int64)
    if np.any(v < 0) or np.any(v >= VARIANTS):
        raise ValueError(f"variant indices must lie in [0, {VARIANTS})")
    return VariantParams(
        mirror=(v % N_MIRROR).astype(bool),
        shift=np.stack([SHIFTS[(v // 2) % N_SHIFT], SHIFTS[(v // 16) % N_SHIFT]], axis=-1),
        rotation_deg=ROTATIONS_DEG[(v // 128) % N_ROTATION],
        noise_px=NOISE_SIGMA_PX[(v // 1024) % N_NOISE],
    )


def augment_points(
    landmarks: FloatArray,
    centroids: FloatArray,
    num_objects: Int64Array,
    image_size: FloatArray,
    variant: npt.ArrayLike,
    rng: np.random.Generator,
    *,
    noise: bool = True,
) -> tuple[FloatArray, FloatArray]:
    """Apply each row's variant: landmarks (B, 21, 2), centroids (B, N, 2) -> new arrays.

    Only the first ``num_objects[b]`` centroids of row b are objects; the rest are left as they are.
    ``noise=False`` applies the geometric transforms alone (for checks of their invariants).
    """
    p = variant_params(variant)
    batch = landmarks.shape[0]
    pts = np.concatenate([landmarks, centroids], axis=1)  # (B, P, 2)
    real = np.ones(pts.shape[:2], dtype=bool)
    real[:, 21:] = np.arange(centroids.shape[1])[None, :] < num_objects[:, None]
    size = image_size[:, None, :]  # (B, 1, 2)

    pts = np.where(
        p.mirror[:, None, None], np.stack([size[..., 0] - pts[..., 0], pts[..., 1]], -1), pts
    )
    centre = size / 2
    a = np.deg2rad(p.rotation_deg)[:, None]
    d = pts - centre
    cos, sin = np.cos(a), np.sin(a)
    pts = centre + np.stack(
        [cos * d[..., 0] - sin * d[..., 1], sin * d[..., 0] + cos * d[..., 1]], -1
    )
    pts = pts + p.shift[:, None, :] * size

    # bring the point set back inside the image
    big = np.where(real[..., None], pts, np.nan)
    lo, hi = np.nanmin(big, axis=1), np.nanmax(big, axis=1)  # (B, 2)
    sz = image_size
    fits = hi - lo <= sz
    move = np.where(fits, np.maximum(0.0, -lo) - np.maximum(0.0, hi - sz), sz / 2 - (lo + hi) / 2)
    pts = pts + move[:, None, :]

    # noise on exactly 30 % of each row's coordinates, picked at random
    real_coords = np.repeat(real, 2, axis=1)  # (B, 2P), x and y of each point
    k = np.rint(NOISE_SHARE * real_coords.sum(axis=1)).astype(np.int64)
    keys = rng.random(real_coords.shape)
    keys[~real_coords] = 2.0  # padding never takes the noise
    ranks = keys.argsort(axis=1).argsort(axis=1)
    chosen = (ranks < k[:, None]).reshape(batch, -1, 2)
    jitter = rng.normal(size=pts.shape) * p.noise_px[:, None, None]
    pts = pts + np.where(chosen & noise, jitter, 0.0)
    pts = np.clip(pts, 0.0, size)
    pts = np.where(real[..., None], pts, np.concatenate([landmarks, centroids], axis=1))
    return pts[:, :21], pts[:, 21:]


@dataclass(frozen=True)
class TrainingBatch:
    features: FeatureBatch
    label: Int64Array  # (B,) the token that should score highest (an object or the non-object)
    target: npt.NDArray[np.float32]  # (B, T) 1 at the label token, the per-token BCE target
    item: Int64Array  # (B,) the hand rows in ``HandItems``
    variant: Int64Array  # (B,)

    def __len__(self) -> int:
        return len(self.features)


def turn_hands(
    landmarks: FloatArray, size: FloatArray, which: npt.NDArray[np.bool_], rng: np.random.Generator
) -> FloatArray:
    """Rows ``which`` of landmarks (B, 21, 2) turned about their wrist by a uniform random angle,
    then moved back inside the image (B, 2) by the least shift, clipped where the turned hand is
    larger than the image; the other rows as they are. For hands that point at nothing, whose
    label no turn changes: every shape, whatever its finger line crosses, is still no pointing."""
    angle = rng.uniform(-np.pi, np.pi, size=len(landmarks))
    if not which.any():
        return landmarks
    cos, sin = np.cos(angle)[:, None], np.sin(angle)[:, None]
    d = landmarks - landmarks[:, :1]
    turned = landmarks[:, :1] + np.stack(
        [cos * d[..., 0] - sin * d[..., 1], sin * d[..., 0] + cos * d[..., 1]], -1
    )
    lo, hi = turned.min(axis=1), turned.max(axis=1)  # (B, 2)
    move = np.maximum(0.0, -lo) - np.maximum(0.0, hi - size)
    turned = np.clip(turned + move[:, None, :], 0.0, size[:, None, :])
    out: FloatArray = np.where(which[:, None, None], turned, landmarks)
    return out


def make_batch(
    items: HandItems,
    item: npt.ArrayLike,
    variant: npt.ArrayLike,
    rng: np.random.Generator | None,
    *,
    turn_negatives: float = 0.0,
) -> TrainingBatch:
    """The given (hand, variant) pairs as a training batch. ``rng=None``: no augmentation at all
    (the base samples as they are; ``variant`` is then ignored). ``turn_negatives``: besides the
    paper's augmentation, that share of the hands that point at nothing is turned about its
    wrist by any angle (``turn_hands``)."""
    idx = np.asarray(item, dtype=np.int64)
    var = np.asarray(variant, dtype=np.int64)
    counts = items.num_objects[idx]
    n = int(counts.max()) if len(idx) else 0
    lm = items.landmarks[idx]
    cen = items.centroids[idx, :n]
    size = items.image_size[idx]
    if rng is not None:
        lm, cen = augment_points(lm, cen, counts, size, var, rng)
        if turn_negatives > 0:
            which = (items.target[idx] < 0) & (rng.random(len(idx)) < turn_negatives)
            lm = turn_hands(lm, size, which, rng)
    features = encode_batch(lm, cen, counts, size)
    label = items.label_index()[idx]
    target = np.zeros(features.mask.shape, dtype=np.float32)
    target[np.arange(len(idx)), label] = 1.0
    return TrainingBatch(features=features, label=label, target=target, item=idx, variant=var)


class AugmentedStream:
    """Epochs of augmented training batches over every (hand, variant) pair.

    ``per_epoch`` limits an epoch to that many pairs (the first ones of its permutation), for
    epochs shorter than the full len(items) x 4,096.
    """

    def __init__(
        self,
        items: HandItems,
        *,
        batch_size: int = 256,
        seed: int = 0,
        per_epoch: int | None = None,
        turn_negatives: float = 0.0,
    ) -> None:
        if len(items) == 0:
            raise ValueError("no hands to train on")
        self.items = items
        self.batch_size = batch_size
        self.seed = seed
        self.turn_negatives = turn_negatives
        total = len(items) * VARIANTS
        self.per_epoch = total if per_epoch is None else min(per_epoch, total)

    def __len__(self) -> int:
        return -(-self.per_epoch // self.batch_size)

    def epoch(self, epoch: int) -> Iterator[TrainingBatch]:
        rng = np.random.default_rng([self.seed, epoch])
        total = len(self.items) * VARIANTS
        if self.per_epoch == total:
            order = rng.permutation(total)
        else:  # a random subset without building the whole permutation
            order = rng.choice(total, size=self.per_epoch, replace=False)
        for b, start in enumerate(range(0, self.per_epoch, self.batch_size)):
            pairs = order[start : start + self.batch_size]
            noise_rng = np.random.default_rng([self.seed, epoch, b])
            yield make_batch(self.items, pairs // VARIANTS, pairs % VARIANTS, noise_rng,
                             turn_negatives=self.turn_negatives)  # fmt: skip


def all_variants(
    items: HandItems, row: int, *, seed: int = 0, batch_size: int = 1024
) -> Iterator[TrainingBatch]:
    """All 4,096 variants of one hand, in variant order."""
    rng = np.random.default_rng([seed, row])
    for start in range(0, VARIANTS, batch_size):
        var = np.arange(start, min(start + batch_size, VARIANTS))
        yield make_batch(items, np.full(len(var), row), var, rng)

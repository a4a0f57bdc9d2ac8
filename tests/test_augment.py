from __future__ import annotations

import itertools

import numpy as np
import pytest

from app.features import relation_angles
from model_export.augment import (
    NOISE_SHARE,
    VARIANTS,
    AugmentedStream,
    all_variants,
    augment_points,
    make_batch,
    variant_params,
)
from model_export.dataset import HandItems


def items_of(landmarks, centroids, counts, sizes, targets) -> HandItems:
    m = len(landmarks)
    return HandItems(
        landmarks=np.asarray(landmarks, dtype=np.float64),
        centroids=np.asarray(centroids, dtype=np.float64),
        num_objects=np.asarray(counts, dtype=np.int64),
        image_size=np.asarray(sizes, dtype=np.float64),
        target=np.asarray(targets, dtype=np.int64),
        sample=np.arange(m),
        hand=np.zeros(m, dtype=np.int64),
    )


def pointing_case() -> HandItems:
    """A hand in a 640 x 480 frame pointing down-right at object 1; the others are 40°+ off."""
    lm = np.tile([150.0, 60.0], (21, 1))
    direction = np.array([1.0, 1.0]) / np.sqrt(2)
    # a long index finger (50 px a segment), so that 3 px of noise cannot turn it by 40°
    for k, j in enumerate([5, 6, 7, 8]):
        lm[j] = lm[0] + direction * 50 * (k + 1)
    tip = lm[8]
    cen = np.zeros((1, 4, 2))
    cen[0, 0] = tip + [150, -10]  # about 49° off
    cen[0, 1] = tip + direction * 150  # the target
    cen[0, 2] = tip + [-20, 150]  # about 52° off
    return items_of([lm], cen, [3], [[640, 480]], [1])


def test_4096_variants_per_base_sample() -> None:
    assert VARIANTS == 4096
    combos = {
        (bool(p.mirror[i]), *p.shift[i], float(p.rotation_deg[i]), float(p.noise_px[i]))
        for p in [variant_params(np.arange(VARIANTS))]
        for i in range(VARIANTS)
    }
    assert len(combos) == 4096  # every index is a different transform
    p = variant_params(np.arange(VARIANTS))
    assert len(np.unique(p.rotation_deg)) == 8 and len(np.unique(p.noise_px)) == 4
    assert p.noise_px.max() == 3.0 and len(np.unique(p.shift[:, 0])) == 8
    items = pointing_case()
    rows = sum(len(b) for b in all_variants(items, 0))
    assert rows == 4096
    with pytest.raises(ValueError):
        variant_params([VARIANTS])


def test_geometric_transforms_keep_angles_and_the_best_aligned_target() -> None:
    items = pointing_case()
    var = np.arange(VARIANTS // 4)  # every mirror x shift x rotation, lowest noise level
    rng = np.random.default_rng(0)
    lm, cen = augment_points(
        np.repeat(items.landmarks, len(var), 0),
        np.repeat(items.centroids, len(var), 0),
        np.repeat(items.num_objects, len(var)),
        np.repeat(items.image_size, len(var), 0),
        var,
        rng,
        noise=False,
    )
    before = relation_angles(items.landmarks[0], items.centroids[0, :3])
    after = relation_angles(lm, cen[:, :3])
    np.testing.assert_allclose(after, np.broadcast_to(before, after.shape), atol=1e-9)
    assert (after.argmin(axis=1) == 1).all()
    # mirroring actually mirrors: the hand's x moves to width - x
    mirrored = variant_params(var).mirror
    assert not np.allclose(lm[mirrored][:, 8, 0], lm[~mirrored][:, 8, 0])


def test_with_noise_the_clean_target_stays_best_aligned() -> None:
    items = pointing_case()
    for batch in all_variants(items, 0, seed=3):
        theta = batch.features.relation[:, :3, 0]
        assert (theta.argmin(axis=1) == 1).all()
        assert (batch.label == 1).all()


def test_every_variant_stays_inside_the_image() -> None:
    # a hand at the very edge of a portrait frame, objects spread to the corners
    lm = np.tile([5.0, 5.0], (21, 1)) + np.linspace(0, 40, 21)[:, None]
    cen = np.array([[[690.0, 940.0], [2.0, 940.0], [690.0, 3.0]]])
    items = items_of([lm], cen, [3], [[700, 950]], [-1])
    for batch in all_variants(items, 0):
        f = batch.features
        assert (f.pose >= 0).all() and (f.pose <= 1).all()
        real = ~f.mask
        real[np.arange(len(batch)), items.num_objects[0]] = False  # the non-object token
        assert (f.objects[real] >= 0).all() and (f.objects[real] <= 1).all()


def test_noise_touches_30_percent_of_the_coordinates() -> None:
    items = pointing_case()
    n = 64
    var = np.full(n, 3 * 1024)  # no mirror, the smallest shifts, σ = 3 px
    args = (
        np.repeat(items.landmarks, n, 0),
        np.repeat(items.centroids, n, 0),
        np.repeat(items.num_objects, n),
        np.repeat(items.image_size, n, 0),
        var,
    )
    clean = augment_points(*args, np.random.default_rng(1), noise=False)
    noisy = augment_points(*args, np.random.default_rng(1))
    real_coords = (21 + 3) * 2
    changed = (clean[0] != noisy[0]).reshape(n, -1).sum(1) + (clean[1] != noisy[1]).reshape(
        n, -1
    ).sum(1)
    np.testing.assert_array_equal(changed, round(NOISE_SHARE * real_coords))
    # the padding centroid never moves
    assert (noisy[1][:, 3] == items.centroids[0, 3]).all()


def test_the_same_seed_gives_the_same_stream() -> None:
    items = pointing_case()
    a = [
        b.features.pose
        for b in AugmentedStream(items, batch_size=100, seed=5, per_epoch=300).epoch(2)
    ]
    b = [
        b.features.pose
        for b in AugmentedStream(items, batch_size=100, seed=5, per_epoch=300).epoch(2)
    ]
    c = [
        b.features.pose
        for b in AugmentedStream(items, batch_size=100, seed=6, per_epoch=300).epoch(2)
    ]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not all(np.array_equal(x, z) for x, z in zip(a, c, strict=True))


def test_an_epoch_visits_every_hand_variant_pair_once() -> None:
    items = items_of(
        [pointing_case().landmarks[0]] * 2,
        np.repeat(pointing_case().centroids, 2, 0),
        [3, 2],
        [[640, 480]] * 2,
        [1, -1],
    )
    stream = AugmentedStream(items, batch_size=1000, seed=0)
    seen = list(
        itertools.chain.from_iterable(
            zip(b.item.tolist(), b.variant.tolist(), strict=True) for b in stream.epoch(0)
        )
    )
    assert len(stream) == -(-2 * VARIANTS // 1000)
    assert len(seen) == len(set(seen)) == 2 * VARIANTS
    # labels: the target, or the non-object token at index num_objects
    batch = next(stream.epoch(0))
    np.testing.assert_array_equal(batch.label, np.where(batch.item == 0, 1, 2))
    assert (batch.target.sum(1) == 1).all()
    assert (batch.target[np.arange(len(batch)), batch.label] == 1).all()


def test_make_batch_without_rng_is_the_base_sample() -> None:
    items = pointing_case()
    batch = make_batch(items, [0], [123], None)
    np.testing.assert_allclose(batch.features.pose[0], items.landmarks[0] / [640, 480], rtol=1e-6)


def test_turning_a_hand_keeps_its_shape_and_only_turns_those_asked() -> None:
    from model_export.augment import turn_hands

    rng = np.random.default_rng(0)
    lm = rng.uniform(200, 300, size=(4, 21, 2))
    size = np.tile([640.0, 480.0], (4, 1))
    which = np.array([True, False, True, False])
    out = turn_hands(lm, size, which, rng)
    np.testing.assert_array_equal(out[~which], lm[~which])  # the others stay exactly as they were
    for b in np.flatnonzero(which):
        # a rigid turn about the wrist: every distance within the hand is kept
        before = np.linalg.norm(lm[b][:, None] - lm[b][None], axis=-1)
        np.testing.assert_allclose(np.linalg.norm(out[b][:, None] - out[b][None], axis=-1), before)
        np.testing.assert_allclose(out[b, 0], lm[b, 0])  # small hands mid-frame: no shift
        assert not np.allclose(out[b], lm[b])
    edge = np.tile([[630.0, 240.0]], (1, 21, 1)) + np.linspace(0, 60, 21)[None, :, None] * [1, 0]
    moved = turn_hands(edge, size[:1], np.array([True]), np.random.default_rng(3))
    assert (moved >= 0).all() and (moved[..., 0] <= 640).all() and (moved[..., 1] <= 480).all()


def test_a_batch_turns_only_hands_that_point_at_nothing() -> None:
    rng = np.random.default_rng(1)
    lm = rng.uniform(250, 350, size=(6, 21, 2))
    cen = rng.uniform(0, 400, size=(6, 3, 2))
    items = items_of(lm, cen, [3] * 6, [[640, 480]] * 6, [0, -1, 2, -1, -1, 1])
    idx = np.arange(len(items))
    plain = make_batch(items, idx, np.zeros_like(idx), np.random.default_rng(5))
    turned = make_batch(
        items, idx, np.zeros_like(idx), np.random.default_rng(5), turn_negatives=1.0
    )
    pointing = items.target >= 0
    np.testing.assert_array_equal(turned.features.pose[pointing], plain.features.pose[pointing])
    np.testing.assert_array_equal(turned.label, plain.label)
    assert not np.allclose(turned.features.hand[~pointing], plain.features.hand[~pointing])

from __future__ import annotations

import numpy as np
import pytest

from model_export.recorders import KINIVI
from model_export.shapes import BLOCK_ROWS, HandShapes, chirality, place_shape, similarity_fit


def test_similarity_fit_recovers_a_known_transform() -> None:
    rng = np.random.default_rng(0)
    src = rng.normal(size=(21, 2))
    a = np.radians(37)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    dst = 80.0 * src @ rot.T + [300, 200]
    scale, r, t = similarity_fit(src, dst)
    assert scale == np.float64(scale) and abs(scale - 80) < 1e-9
    np.testing.assert_allclose(r, rot, atol=1e-12)
    np.testing.assert_allclose(t, [300, 200], atol=1e-9)


def test_a_mirrored_shape_is_flipped_back_before_it_is_placed() -> None:
    rng = np.random.default_rng(1)
    sim = rng.uniform(100, 200, size=(21, 2))
    mirrored = sim * [-1, 1] / 100.0
    assert chirality(mirrored) != chirality(sim)
    placed = place_shape(mirrored, sim, pointing=False)
    np.testing.assert_allclose(placed, sim, atol=1e-9)
    assert chirality(placed) == chirality(sim)


def test_pools_are_whole_blocks_and_the_test_pool_is_a_fifth(hand_shapes) -> None:
    pool = hand_shapes.pool
    assert set(np.unique(pool)) == {"train", "test"}
    assert 0.15 < np.mean(pool == "test") < 0.25
    for name in hand_shapes.recorders:  # each recorder's rows are cut on their own
        rows = np.flatnonzero(hand_shapes.recorder == name)
        p, classes = pool[rows], hand_shapes.orig_class[rows]
        # a pool changes only at a block boundary or where the class changes
        changes = np.flatnonzero(p[1:] != p[:-1]) + 1
        starts = np.flatnonzero(np.r_[True, classes[1:] != classes[:-1]])
        for c in changes:
            assert (c - starts[starts <= c].max()) % BLOCK_ROWS == 0


def test_kinivi_alone_is_the_first_rows_as_generator_3_numbered_them(hand_shapes) -> None:
    from model_export.shapes import HandShapes

    from .helpers import HAND_SHAPES

    kinivi = HandShapes.load(HAND_SHAPES, "kinivi")
    n = len(kinivi.rows)
    assert n == 4787 and set(kinivi.recorder.tolist()) == {KINIVI}
    raw = np.loadtxt(HAND_SHAPES / "keypoint.csv", delimiter=",")
    np.testing.assert_array_equal(kinivi.rows.reshape(n, 42), raw[:, 1:])
    np.testing.assert_array_equal(hand_shapes.rows[:n], kinivi.rows)
    np.testing.assert_array_equal(hand_shapes.pool[:n], kinivi.pool)
    assert (kinivi.pointing == (raw[:, 0] == 2)).all()


def test_draw_takes_the_asked_pool_families_and_recorders(hand_shapes) -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        row, lm = hand_shapes.draw(("point",), "test", rng)
        assert hand_shapes.family[row] == "point" and hand_shapes.pool[row] == "test"
        assert lm.shape == (21, 2) and np.allclose(lm[0], 0)
    some = ["ksackvil/virtual-trackpad", "Insitee/ASL"]
    for _ in range(50):
        row, _ = hand_shapes.draw(("point", "fist"), "train", rng, some)
        assert hand_shapes.recorder[row] in some
        assert hand_shapes.family[row] in ("point", "fist")
    with pytest.raises(ValueError, match="no real hand shape"):
        hand_shapes.draw(("horns",), "train", rng, ["ksackvil/virtual-trackpad"])


def test_a_pointing_shape_keeps_the_simulated_finger_line(hand_shapes) -> None:
    rng = np.random.default_rng(2)
    sim = rng.uniform(100, 300, size=(21, 2))
    for _ in range(20):
        _, row = hand_shapes.draw(("point",), "train", rng)
        placed = place_shape(row, sim, pointing=True)
        np.testing.assert_allclose(placed[8], sim[8], atol=1e-9)  # the fingertips coincide
        a, b = placed[8] - placed[5], sim[8] - sim[5]
        cos = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
        assert cos > 1 - 1e-12  # the index finger lies along the simulated one


def test_a_not_pointing_row_that_shows_the_index_alone_does_not_show_its_class() -> None:
    """A V whose middle finger is curled, or horns whose little finger is, shows the index alone
    by the pointing rows' own measure; a V, horns, a fist and a pointing finger show their class."""
    from model_export.hand import sample_pose, skeleton

    def row(kind: str) -> np.ndarray:
        local = skeleton(sample_pose(kind, np.random.default_rng(4)))
        return np.stack([local[:, 0], -local[:, 1]], 1)

    cases = [("point", "v", False), ("peace", "v", True), ("point", "horns", False),
             ("horns", "horns", True), ("fist", "fist", True), ("point", "point", True),
             ("open", "point", False)]  # fmt: skip
    shapes = HandShapes(
        rows=np.stack([row(kind) for kind, _, _ in cases]),
        pointing=np.array([fam == "point" for _, fam, _ in cases]),
        family=np.array([fam for _, fam, _ in cases]),
        recorder=np.array(["someone"] * len(cases)),
        orig_class=np.array([fam for _, fam, _ in cases]),
        pool=np.array(["train"] * len(cases)),
    )
    assert shapes.shows_class.tolist() == [want for _, _, want in cases]
    # the rows the generator draws keep every not-pointing row (generator 4's data as it was)
    assert shapes.clean.tolist() == [want or fam != "point" for _, fam, want in cases]

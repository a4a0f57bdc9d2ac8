from __future__ import annotations

import math

import numpy as np
import pytest

from app.features import (
    FeatureError,
    box_centroids,
    check_coordinates,
    collate,
    encode_batch,
    encode_hand,
    finger_angles,
    hand_shape,
    relation_angles,
)


def hand(dip: tuple[float, float], tip: tuple[float, float]) -> np.ndarray:
    """21 landmarks, all at a neutral spot, with the index DIP and TIP placed as given; the PIP and
    MCP continue the finger backwards."""
    lm = np.full((21, 2), 50.0)
    d, t = np.array(dip), np.array(tip)
    lm[7], lm[8] = d, t
    lm[6], lm[5] = d - (t - d), d - 2 * (t - d)
    return lm


def test_angles_worked_out_by_hand() -> None:
    lm = hand((10, 20), (20, 20))  # the finger points along +x from the tip (20, 20)
    objects = np.array(
        [
            [40, 20],  # straight ahead: 0
            [20, 50],  # square to the finger: π/2
            [0, 20],  # behind the hand: π
            [30, 30],  # 45° below the line
            [20 + math.sqrt(3) * 10, 10],  # 30° above it
            [10, 10 + 20],  # (−10, 10) from the tip: 135°
        ]
    )
    theta = relation_angles(lm, objects)
    expected = [0.0, math.pi / 2, math.pi, math.pi / 4, math.pi / 6, 3 * math.pi / 4]
    np.testing.assert_allclose(theta, expected, atol=1e-12)


def test_angles_are_taken_in_pixels_not_in_normalised_coordinates() -> None:
    # In a 200 x 100 image a 45° pixel direction becomes atan(0.1 / 0.05) = 63° once x and y are
    # divided by different sizes: the feature must be the pixel angle.
    lm = hand((90, 50), (100, 50))
    feats = encode_hand(lm, [[110, 60]], (200, 100))
    assert feats.relation[0, 0] == pytest.approx(math.pi / 4, abs=1e-6)


def test_normalisation_and_the_non_object_token() -> None:
    lm = hand((100, 100), (120, 100))
    feats = encode_hand(lm, [[320, 240], [0, 480]], (640, 480))
    np.testing.assert_allclose(feats.pose, lm / [640, 480], rtol=1e-6)
    np.testing.assert_allclose(feats.objects, [[0.5, 0.5], [0.0, 1.0], [-1.0, -1.0]])
    assert feats.relation.shape == (3, 1)
    assert feats.relation[2, 0] == -1.0
    assert feats.pose.dtype == feats.objects.dtype == feats.relation.dtype == np.float32


def test_no_objects_leaves_only_the_non_object_token() -> None:
    feats = encode_hand(hand((10, 10), (20, 10)), np.zeros((0, 2)), (100, 100))
    np.testing.assert_array_equal(feats.objects, [[-1.0, -1.0]])
    np.testing.assert_array_equal(feats.relation, [[-1.0]])


def test_boxes_give_their_centres() -> None:
    np.testing.assert_allclose(box_centroids([[10, 20, 30, 60], [0, 0, 0, 0]]), [[20, 40], [0, 0]])
    with pytest.raises(FeatureError, match="x1 >= x0"):
        box_centroids([[30, 0, 10, 10]])
    with pytest.raises(FeatureError, match="shape"):
        box_centroids([[1, 2, 3]])


def test_centroid_on_the_fingertip_is_angle_zero() -> None:
    lm = hand((10, 10), (20, 10))
    theta = relation_angles(lm, [[20, 10], [20 + 1e-9, 10]])
    np.testing.assert_array_equal(theta, [0.0, 0.0])


def test_zero_length_finger_falls_back_down_the_finger() -> None:
    lm = hand((10, 10), (20, 10))
    lm[7] = lm[8]  # DIP collapsed onto TIP: the PIP -> TIP direction (+x) is used
    assert relation_angles(lm, [[40, 10]])[0] == pytest.approx(0.0)
    assert relation_angles(lm, [[20, 40]])[0] == pytest.approx(math.pi / 2)


def test_collapsed_finger_has_no_direction() -> None:
    lm = np.full((21, 2), 30.0)  # every landmark at one point
    theta = relation_angles(lm, [[40, 10], [0, 0], [30, 30]])
    np.testing.assert_array_equal(theta, [math.pi / 2, math.pi / 2, math.pi / 2])
    feats = encode_hand(lm, [[40, 10]], (100, 100))
    assert np.isfinite(feats.relation).all()


@pytest.mark.parametrize(
    ("landmarks", "objects", "size", "message"),
    [
        (np.zeros((20, 2)), [[1, 1]], (10, 10), "21 points"),
        (np.zeros((21, 3)), [[1, 1]], (10, 10), "21 points"),
        (np.full((21, 2), np.nan), [[1, 1]], (10, 10), "finite"),
        (np.full((21, 2), np.inf), [[1, 1]], (10, 10), "finite"),
        (np.zeros((21, 2)), [[np.nan, 1]], (10, 10), "finite"),
        (np.zeros((21, 2)), [[1, 2, 3]], (10, 10), r"\(N, 2\)"),
        (np.zeros((21, 2)), [[1, 1]], (0, 10), "positive"),
        (np.zeros((21, 2)), [[1, 1]], (10, -5), "positive"),
        (np.zeros((21, 2)), [[1, 1]], (np.inf, 10), "finite"),
        (np.zeros((21, 2)), [["a", 1]], (10, 10), "numbers"),
        (np.full((21, 2), 5.0), [[50, 5]], (10, 10), "far outside"),
        (np.full((21, 2), -5.0), [[5, 5]], (10, 10), "far outside"),
    ],
)
def test_invalid_input_raises_one_typed_error(landmarks, objects, size, message) -> None:
    with pytest.raises(FeatureError, match=message):
        encode_hand(landmarks, objects, size)


def test_landmarks_a_little_outside_the_image_are_accepted() -> None:
    lm = hand((5, 5), (-2, 5))  # MediaPipe reports a hand at the border slightly outside
    assert encode_hand(lm, [[5, 5]], (100, 100)).pose.min() < 0


def test_margin_none_turns_the_range_check_off() -> None:
    lm = np.full((21, 2), 500.0)
    encode_hand(lm, [[5, 5]], (10, 10), margin=None)


def test_collate_pads_and_masks() -> None:
    a = encode_hand(hand((10, 10), (20, 10)), [[30, 10]], (100, 100))
    b = encode_hand(hand((10, 10), (20, 10)), [[30, 10], [20, 40], [0, 0]], (100, 100))
    batch = collate([a, b])
    assert batch.objects.shape == (2, 4, 2) and batch.relation.shape == (2, 4, 1)
    np.testing.assert_array_equal(batch.mask, [[False, False, True, True], [False] * 4])
    np.testing.assert_array_equal(batch.objects[0, :2], a.objects)
    np.testing.assert_array_equal(batch.objects[0, 2:], 0.0)
    np.testing.assert_array_equal(batch.relation[1], b.relation)
    assert set(batch.as_inputs()) == {"pose", "objects", "relation", "mask", "hand", "angles"}
    np.testing.assert_array_equal(batch.hand, np.stack([a.hand, b.hand]))
    with pytest.raises(FeatureError):
        collate([])


def test_encode_batch_matches_hand_by_hand_and_ignores_padding() -> None:
    rng = np.random.default_rng(0)
    lms = rng.uniform(0, 300, size=(3, 21, 2))
    cen = rng.uniform(0, 300, size=(3, 5, 2))
    counts = np.array([5, 2, 0])
    sizes = np.array([[320.0, 320.0], [400.0, 300.0], [300.0, 500.0]])
    batch = encode_batch(lms, cen, counts, sizes)
    # garbage in the unused centroid rows must not change anything
    cen_garbage = cen.copy()
    cen_garbage[1, 2:] = 1e6
    cen_garbage[2, :] = -1e6
    again = encode_batch(lms, cen_garbage, counts, sizes)
    np.testing.assert_array_equal(batch.objects, again.objects)
    np.testing.assert_array_equal(batch.relation, again.relation)
    singles = collate([encode_hand(lms[i], cen[i, : counts[i]], tuple(sizes[i])) for i in range(3)])
    np.testing.assert_allclose(batch.pose, singles.pose)
    t = singles.objects.shape[1]
    np.testing.assert_allclose(batch.objects[:, :t], singles.objects)
    np.testing.assert_allclose(batch.relation[:, :t], singles.relation)
    np.testing.assert_array_equal(batch.mask[:, :t], singles.mask)
    assert batch.mask[:, t:].all()


def test_encode_batch_checks_counts() -> None:
    with pytest.raises(FeatureError, match="num_objects"):
        encode_batch(np.zeros((1, 21, 2)), np.zeros((1, 2, 2)), np.array([3]), np.ones((1, 2)))
    with pytest.raises(FeatureError, match="integers"):
        encode_batch(np.zeros((1, 21, 2)), np.zeros((1, 2, 2)), np.array([1.5]), np.ones((1, 2)))


def test_hand_shape_worked_out_by_hand() -> None:
    lm = np.tile([110.0, 200.0], (21, 1))  # every joint 10 px right of the wrist ...
    lm[0] = (100, 200)  # the wrist
    lm[8] = (100, 160)  # the index tip, 40 px above it: the farthest landmark
    lm[4] = (130, 200)  # the thumb tip, 30 px to its right
    expected = np.tile([0.25, 0.0], (21, 1))
    expected[0], expected[8], expected[4] = (0, 0), (0, -1), (0.75, 0)
    np.testing.assert_allclose(hand_shape(lm), expected, atol=1e-12)
    feats = encode_hand(lm, [[300, 300]], (640, 480))
    np.testing.assert_allclose(feats.hand, expected, atol=1e-6)  # float32 in the features
    assert feats.hand.dtype == np.float32


def test_hand_shape_drops_position_and_size_and_keeps_orientation() -> None:
    rng = np.random.default_rng(0)
    lm = rng.uniform(0, 100, size=(21, 2))
    shape = hand_shape(lm)
    np.testing.assert_allclose(hand_shape(lm * 2.5 + [300, -40]), shape, atol=1e-12)
    turn = np.array([[0.0, -1.0], [1.0, 0.0]])  # a quarter turn in the image turns the shape too
    np.testing.assert_allclose(hand_shape(lm @ turn.T), shape @ turn.T, atol=1e-12)
    assert np.linalg.norm(shape, axis=1).max() == pytest.approx(1.0)
    assert np.array_equal(hand_shape(np.full((21, 2), 7.0)), np.zeros((21, 2)))  # no size at all
    both = hand_shape(np.stack([lm, lm * 3]))
    np.testing.assert_allclose(both[1], shape, atol=1e-12)


def test_finger_angles_worked_out_by_hand() -> None:
    # a finger bent at its DIP: MCP (0, 0) -> PIP (10, 0) -> DIP (20, 0) -> TIP (20 + 10/√2, 10/√2)
    lm = np.full((21, 2), -50.0)
    lm[5], lm[6], lm[7] = (0, 0), (10, 0), (20, 0)
    tip = np.array([20 + 10 / math.sqrt(2), 10 / math.sqrt(2)])
    lm[8] = tip
    ahead = tip + [10, 0]  # straight on along +x from the tip
    theta = finger_angles(lm, [ahead])[0]
    # DIP -> TIP points 45° down from +x; PIP -> TIP and MCP -> TIP less, as worked out below
    expected = [math.pi / 4, math.atan2(10 / math.sqrt(2), 10 + 10 / math.sqrt(2)),
                math.atan2(10 / math.sqrt(2), 20 + 10 / math.sqrt(2))]  # fmt: skip
    np.testing.assert_allclose(theta, expected, atol=1e-12)
    np.testing.assert_allclose(finger_angles(lm, [ahead])[:, 0], relation_angles(lm, [ahead]))
    feats = encode_hand(lm, [ahead, tip + [0, 30]], (640, 480), margin=None)
    np.testing.assert_allclose(feats.angles[0], expected, atol=1e-6)
    np.testing.assert_array_equal(feats.angles[2], [-1.0, -1.0, -1.0])  # the non-relation token
    np.testing.assert_array_equal(feats.relation[:, 0], feats.angles[:, 0])
    # a PIP on the tip falls back to the MCP; a finger that is one point has no direction
    lm[6] = tip
    assert finger_angles(lm, [ahead])[0, 1] == pytest.approx(expected[2])
    np.testing.assert_array_equal(
        finger_angles(np.full((21, 2), 5.0), [[9.0, 9.0]]), [[math.pi / 2] * 3]
    )


@pytest.mark.parametrize("margin", [0.0, 0.25, 0.5])
def test_check_coordinates_at_the_margins_edge(margin) -> None:  # type: ignore[no-untyped-def]
    """The quick screen of the common case agrees with the exact rule at its edge: a point on
    the margin's edge is taken, one a millionth of the image beyond it refused, NaN refused."""
    w, h = 640.0, 480.0
    inside = np.tile([[320.0, 240.0]], (21, 1))
    for corner in ([-margin * w, -margin * h], [(1 + margin) * w, (1 + margin) * h]):
        hand = inside.copy()
        hand[8] = corner
        check_coordinates([hand], np.array([corner]), (w, h), margin)  # on the edge: taken
        beyond = np.sign(np.array(corner) - [320.0, 240.0]) * 1e-6 * np.array([w, h])
        for where in ("hand", "object"):
            hand2, cen = hand.copy(), np.array([[100.0, 100.0]])
            if where == "hand":
                hand2[8] = hand2[8] + beyond
            else:
                cen = cen * 0 + corner + beyond
            with pytest.raises(FeatureError, match="far outside"):
                check_coordinates([hand2], cen, (w, h), margin)
    nan = inside.copy()
    nan[3, 0] = np.nan
    with pytest.raises(FeatureError, match="finite"):
        check_coordinates([nan], np.zeros((0, 2)), (w, h), margin)
    check_coordinates([inside, inside], np.zeros((0, 2)), (w, h), margin)  # no objects

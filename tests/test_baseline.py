from __future__ import annotations

import numpy as np
import pytest

from app.baseline import baseline_scores, hand_vector, line_distances
from app.features import FeatureError, hand_shape


def hand_along_x() -> np.ndarray:
    lm = np.full((21, 2), 50.0)
    lm[0] = [0.0, 0.0]  # wrist
    lm[8] = [100.0, 0.0]  # index tip: the line runs along +x
    return lm


def test_line_distance_and_beyond_the_tip() -> None:
    d, beyond = line_distances(hand_along_x(), [[200, 30], [300, -5], [50, 2], [100, 40]])
    np.testing.assert_allclose(d, [30, 5, 2, 40])
    assert beyond.tolist() == [True, True, False, False]


def test_the_nearest_object_beyond_the_tip_wins_when_pointing() -> None:
    scores = baseline_scores(hand_along_x(), [[200, 30], [300, -5], [50, 2]], p_pointing=0.9)
    assert int(np.argmax(scores)) == 1
    assert scores[2] == 0.0  # behind the tip
    assert scores[-1] == pytest.approx(0.1)
    assert scores[1] == pytest.approx(0.9) and scores[0] < scores[1]


def test_not_pointing_puts_the_non_object_token_first() -> None:
    scores = baseline_scores(hand_along_x(), [[200, 0]], p_pointing=0.2)
    assert int(np.argmax(scores)) == 1


def test_nothing_beyond_the_tip_means_no_target() -> None:
    scores = baseline_scores(hand_along_x(), [[-50, 0]], p_pointing=0.99)
    assert int(np.argmax(scores)) == 1 and scores[0] == 0.0
    collapsed = np.zeros((21, 2))
    assert int(np.argmax(baseline_scores(collapsed, [[5, 5]], 0.99))) == 1


def test_hand_vector_drops_position_and_scale() -> None:
    rng = np.random.default_rng(0)
    lm = rng.uniform(0, 100, size=(21, 2))
    v = hand_vector(lm)
    assert v.shape == (42,) and v.dtype == np.float32
    np.testing.assert_allclose(hand_vector(lm * 3 + [40, -7]), v, rtol=1e-6, atol=1e-6)
    # the hand feature of MM-ITF's models, flattened: the farthest landmark is 1 from the wrist
    np.testing.assert_allclose(v, hand_shape(lm).reshape(42), rtol=1e-6)
    assert np.linalg.norm(v.reshape(21, 2), axis=1).max() == pytest.approx(1.0)
    assert hand_vector(np.stack([lm, lm])).shape == (2, 42)
    with pytest.raises(FeatureError):
        hand_vector(np.zeros((20, 2)))

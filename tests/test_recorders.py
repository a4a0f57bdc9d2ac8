"""The recorders of the real shapes: every class has a family, and the leave-recorder-out folds."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from model_export.recorders import (
    FAMILIES,
    INDEX_WITH_OTHERS,
    KINIVI,
    family,
    fold_of,
    recorder_folds,
)


def test_every_class_of_every_recorder_has_a_family(hand_shapes) -> None:
    assert len(hand_shapes.recorders) == 31 and KINIVI in hand_shapes.recorders
    assert set(hand_shapes.family.tolist()) == set(FAMILIES)
    # a pointing row is of the pointing family, and no other row is
    assert ((hand_shapes.family == "point") == hand_shapes.pointing).all()
    # the index finger out with others is in many people's recordings
    with_others = np.isin(hand_shapes.family, INDEX_WITH_OTHERS)
    assert len(set(hand_shapes.recorder[with_others].tolist())) >= 10


def test_a_class_name_a_recorder_used_for_another_shape_is_its_own() -> None:
    assert family("any/one", "Stop") == "palm"
    assert family("huyg1108/hand-gesture-recognition-mediapipe-for-car", "Stop") == "horns"
    with pytest.raises(KeyError, match="no hand-shape family"):
        family("any/one", "Moonwalk")


def test_folds_split_recorders_never_rows_and_spread_the_pointing_ones(hand_shapes) -> None:
    pointing = Counter(hand_shapes.recorder[hand_shapes.pointing].tolist())
    total = Counter(hand_shapes.recorder.tolist())
    folds = recorder_folds(dict(pointing), dict(total), 5)
    assert folds == recorder_folds(dict(pointing), dict(total), 5)  # fixed by the counts
    names = [r for f in folds for r in f]
    assert sorted(names) == sorted(total) and len(names) == len(set(names))
    rows = [sum(total[r] for r in f) for f in folds]
    assert max(rows) / min(rows) < 1.2  # about as many rows each
    for f in folds:  # every fold holds pointing hands of at least one person
        assert sum(pointing[r] for r in f) > 0
    assert fold_of(folds, KINIVI) in range(5)


def test_folds_need_at_least_two_and_no_more_than_the_recorders() -> None:
    counts = {"a": 10, "b": 5, "c": 3}
    assert recorder_folds({"a": 1}, counts, 3) == [("a",), ("b",), ("c",)]
    for k in (1, 4):
        with pytest.raises(ValueError, match="cannot be cut"):
            recorder_folds({}, counts, k)

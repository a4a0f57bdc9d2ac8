"""The checks on real hands: held-out real shapes in tabletop frames, and real photos (here the
committed synthetic stand-in of ``tests/data/hand_photos``, through the real MediaPipe)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.features import INDEX_DIP, INDEX_MCP, INDEX_TIP
from model_export.hand import sample_pose, skeleton
from model_export.realchecks import (
    FRAME,
    OFF_LINE_DEG,
    line_angle,
    photo_cases,
    shape_case,
    shape_cases,
)

STAND_IN = Path(__file__).resolve().parent / "data" / "hand_photos"


def row_of(kind: str, seed: int) -> np.ndarray:
    """A hand shape in the real rows' format: the kinematic hand seen from the front, the wrist
    at (0, 0), divided by the largest magnitude."""
    local = skeleton(sample_pose(kind, np.random.default_rng(seed)))
    row = np.stack([local[:, 0], -local[:, 1]], 1)
    return row / np.abs(row).max()


def check_case(case, pointing: bool) -> None:  # type: ignore[no-untyped-def]
    (hand,) = case.hands
    lm = hand.landmarks
    centres = case.centroids()
    w, h = case.width, case.height
    assert (w, h) == FRAME and 6 <= len(centres) <= 7
    assert (lm >= 0).all() and (lm[:, 0] <= w).all() and (lm[:, 1] <= h).all()
    assert (centres >= 0).all() and (centres[:, 0] <= w).all() and (centres[:, 1] <= h).all()
    tip = lm[INDEX_TIP]
    base = lm[INDEX_MCP] if pointing else lm[INDEX_DIP]
    line = (tip - base) / np.linalg.norm(tip - base)
    angles = line_angle(tip, line, centres)
    on = int(np.argmin(angles))
    assert angles[on] < 1e-6  # one object exactly on the finger's line ...
    assert (np.delete(angles, on) >= OFF_LINE_DEG).all()  # ... and every other one well off it
    assert hand.target == (on if pointing else None)


@pytest.mark.parametrize(("kind", "label"), [("fist", 1), ("open", 0), ("ok", 3), ("point", 2)])
def test_a_shape_case_puts_one_object_on_the_finger_line(kind: str, label: int) -> None:
    for seed in range(5):
        case = shape_case(seed, row_of(kind, seed), label, np.random.default_rng(seed))
        assert case is not None
        check_case(case, pointing=label == 2)
        assert "real_shape_check" in case.hands[0].tags


def test_shape_cases_are_every_row_of_the_test_pool(hand_shapes) -> None:
    cases = shape_cases(hand_shapes)
    rows = [int(c.hands[0].shape.split(":")[1]) for c in cases]
    test_rows = np.flatnonzero(hand_shapes.pool == "test")
    assert len(rows) == len(set(rows)) and len(rows) >= 0.98 * len(test_rows)
    assert set(rows) <= set(test_rows.tolist())  # never a row that training scenes draw from
    for c in cases[::25]:
        check_case(c, pointing=c.hands[0].target is not None)
    assert shape_cases(hand_shapes)[0].to_json() == cases[0].to_json()  # the same every time


def test_photo_cases_on_the_synthetic_stand_in() -> None:
    from app.detectors.hands import HandDetector

    with HandDetector() as detector:
        cases, photos = photo_cases(STAND_IN, detector, layouts=4)
    assert [(p["file"], p["hands"]) for p in photos] == [
        ("fist.png", 1), ("index_up.png", 1), ("open_palm.png", 1)
    ]  # fmt: skip
    assert len(cases) == 12
    for c in cases:
        (hand,) = c.hands
        assert hand.target is None and c.width == 800 and c.height == 600
        tip, dip = hand.landmarks[INDEX_TIP], hand.landmarks[INDEX_DIP]
        angles = line_angle(tip, (tip - dip) / np.linalg.norm(tip - dip), c.centroids())
        assert len(angles) == 5 and np.sort(angles)[0] < 1e-6
        assert (np.sort(angles)[1:] >= OFF_LINE_DEG).all()
    assert sum("index_up" in c.hands[0].tags for c in cases) == 4


def test_the_evaluation_scores_the_photos_and_the_geometry_rule_never_says_none() -> None:
    from model_export.evaluate import geometry_scorer, onnx_scorer, photo_check

    from .conftest import ROOT

    baseline = onnx_scorer("baseline", ROOT / "weights" / "baseline_mlp.onnx")
    scorers = {"geometry": geometry_scorer(), "baseline": baseline}
    report = photo_check(scorers, STAND_IN)
    assert report["cases"] == 15
    rates = report["rates"]
    assert rates["geometry"]["not_pointing"] == {"correct": 0, "n": 10, "rate": 0.0}
    assert rates["geometry"]["index_up"]["n"] == 5
    assert 0 <= rates["baseline"]["not_pointing"]["rate"] <= 1

"""The checks on real hands: held-out real shapes in tabletop frames, and real photos (here the
committed synthetic stand-in of ``tests/data/hand_photos``, through the real MediaPipe)."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from app.features import INDEX_MCP, INDEX_TIP
from model_export.hand import sample_pose, skeleton
from model_export.realchecks import (
    FRAMES,
    LINES,
    NOT_POINTING_LINES,
    OFF_LINE_DEG,
    POINT_SPREAD_DEG,
    line_angle,
    photo_cases,
    shape_case,
    shape_cases,
)

from .helpers import STAND_IN_PHOTOS


def row_of(kind: str, seed: int) -> np.ndarray:
    """A hand shape in the real rows' format: the kinematic hand seen from the front, the wrist
    at (0, 0), divided by the largest magnitude."""
    local = skeleton(sample_pose(kind, np.random.default_rng(seed)))
    row = np.stack([local[:, 0], -local[:, 1]], 1)
    return row / np.abs(row).max()


def check_case(case, pointing: bool, line: str = "mcp") -> None:  # type: ignore[no-untyped-def]
    (hand,) = case.hands
    lm = hand.landmarks
    centres = case.centroids()
    w, h = case.width, case.height
    assert (w, h) in FRAMES and 6 <= len(centres) <= 7
    assert (lm >= 0).all() and (lm[:, 0] <= w).all() and (lm[:, 1] <= h).all()
    assert (centres >= 0).all() and (centres[:, 0] <= w).all() and (centres[:, 1] <= h).all()
    assert hand.target is None or pointing
    tip = lm[INDEX_TIP]
    if line == "off":
        return
    base = lm[LINES["mcp" if pointing else line]]
    direction = (tip - base) / np.linalg.norm(tip - base)
    angles = line_angle(tip, direction, centres)
    on = int(np.argmin(angles))
    assert angles[on] < 1e-6  # one object exactly on the line, beyond the tip
    if pointing:
        assert hand.target == on
        assert (np.delete(angles, on) >= OFF_LINE_DEG).all()  # every other one well off it
        finger = tip - lm[INDEX_MCP]  # down the image, to the left or the right; never up
        off_down = (np.degrees(np.arctan2(finger[1], finger[0])) - 90 + 180) % 360 - 180
        assert abs(off_down) <= POINT_SPREAD_DEG + 1e-6


@pytest.mark.parametrize("line", [*NOT_POINTING_LINES, "point"])
@pytest.mark.parametrize("kind", ["fist", "open", "ok", "point"])
def test_a_shape_case_puts_an_object_on_the_asked_line(kind: str, line: str) -> None:
    pointing = line == "point"
    if pointing != (kind == "point"):
        return
    for seed in range(5):
        case = shape_case(f"c{seed}", row_of(kind, seed), pointing, kind, "mcp" if pointing
                          else line, np.random.default_rng(seed), ["recorder:someone"])  # fmt: skip
        assert case is not None
        check_case(case, pointing, "mcp" if pointing else line)
        tags = case.hands[0].tags
        assert {"real_shape_check", f"family_{kind}", "recorder:someone"} <= set(tags)
        assert ("pointing" in tags) == pointing and ("resting" in tags) != pointing


def test_a_pointing_case_whose_tip_stays_near_the_wrist_is_foreshortened() -> None:
    """The tag the real-shape tables' "foreshortened" row counts: the index tip within a palm of
    the wrist on the image (the finger at or away from the camera)."""
    from app.features import WRIST
    from model_export.realchecks import FORESHORTENED, MIDDLE_MCP

    row = row_of("point", 0)
    short = row.copy()
    # the finger end-on, its tip over the palm: PIP, DIP and tip between the MCP and the palm's
    # middle, as a finger pointing at the camera from a hand held low shows on the image
    middle = (row[0] + row[9]) / 2
    short[6:9] = row[5] + (middle - row[5]) * np.array([[0.4], [0.6], [0.8]])
    for shape, want in ((row, False), (short, True)):
        case = shape_case("c", shape, True, "point", "mcp", np.random.default_rng(1))
        assert case is not None
        lm = case.hands[0].landmarks
        reach = np.linalg.norm(lm[INDEX_TIP] - lm[WRIST]) / np.linalg.norm(
            lm[MIDDLE_MCP] - lm[WRIST]
        )
        assert (reach < FORESHORTENED) == want == ("foreshortened" in case.hands[0].tags)


@pytest.mark.slow
def test_shape_cases_are_every_clean_row_of_the_asked_recorders(hand_shapes) -> None:
    recorders = ["Djerry11/NeuroRaceML", "huyg1108/hand-gesture-recognition-mediapipe-for-car"]
    cases = shape_cases(hand_shapes, recorders=recorders)
    rows = [int(c.hands[0].shape.split("-")[1]) for c in cases]
    wanted = np.flatnonzero(np.isin(hand_shapes.recorder, recorders) & hand_shapes.shows_class)
    assert len(rows) == len(set(rows)) and len(rows) >= 0.98 * len(wanted)
    assert set(rows) <= set(wanted.tolist())
    # Djerry11's frames between gestures, labelled "Gear 1", are no pointing shape: left out
    assert (~hand_shapes.clean[hand_shapes.recorder == recorders[0]]).sum() > 50
    lines = Counter(next(t for t in c.hands[0].tags if t.startswith("line_")) for c in cases
                    if c.hands[0].target is None)  # fmt: skip
    assert set(lines) == {f"line_{x}" for x in NOT_POINTING_LINES}
    assert min(lines.values()) > 0.15 * sum(lines.values())  # every line about as often
    for c in cases[::40]:
        tags = c.hands[0].tags
        line = next(t for t in tags if t.startswith(("line_", "points_")))
        check_case(c, c.hands[0].target is not None, line[5:] if line.startswith("line_")
                   else "mcp")  # fmt: skip
        assert any(t in (f"recorder:{r}" for r in recorders) for t in tags)
    again = shape_cases(hand_shapes, recorders=recorders[:1])
    assert again[0].to_json() == cases[0].to_json()  # the same every time


def test_photo_cases_on_the_synthetic_stand_in() -> None:
    from app.hands.landmarker import HandLandmarker

    with HandLandmarker() as detector:
        cases, photos = photo_cases(STAND_IN_PHOTOS, detector, layouts=4)
    assert [(p["file"], p["hands"]) for p in photos] == [
        ("fist.png", 1), ("index_up.png", 1), ("open_palm.png", 1)
    ]  # fmt: skip
    assert len(cases) == 24  # 3 hands, 4 layouts on each of the two lines
    for c in cases:
        (hand,) = c.hands
        assert c.width == 800 and c.height == 600
        line = "dip" if "line_dip" in hand.tags else "mcp"
        tip, base = hand.landmarks[INDEX_TIP], hand.landmarks[LINES[line]]
        angles = line_angle(tip, (tip - base) / np.linalg.norm(tip - base), c.centroids())
        assert len(angles) == 5 and np.sort(angles)[0] < 1e-6
        assert (np.sort(angles)[1:] >= OFF_LINE_DEG).all()
        # a finger held up points: the object on its line is its target
        assert hand.target == (int(np.argmin(angles)) if "index_up" in hand.tags else None)
    assert sum("line_mcp" in c.hands[0].tags for c in cases) == 12
    assert sum("index_up" in c.hands[0].tags for c in cases) == 8


def test_the_evaluation_scores_the_photos_and_the_geometry_rule_never_says_none() -> None:
    from model_export.evaluate import geometry_scorer, onnx_scorer, photo_check

    from .helpers import ROOT

    baseline = onnx_scorer("baseline", ROOT / "weights" / "baseline_mlp.onnx")
    scorers = {"geometry": geometry_scorer(), "baseline": baseline}
    report = photo_check(scorers, STAND_IN_PHOTOS)
    assert report["cases"] == 30
    rates = report["rates"]
    assert rates["geometry"]["not_pointing"] == {"correct": 0, "n": 20, "rate": 0.0}
    assert rates["geometry"]["not_pointing_mcp"]["n"] == 10
    # the rule names the object on the raised finger's DIP -> TIP line; on the MCP -> TIP line
    # it need not be the nearest in angle to the DIP -> TIP one
    assert rates["geometry"]["index_up"]["n"] == 10
    assert rates["geometry"]["index_up"]["correct"] >= 5
    assert 0 <= rates["baseline"]["not_pointing"]["rate"] <= 1


def test_the_fold_check_tells_a_head_s_miss_from_another_object() -> None:
    """A pointing hand answered "not pointing" is the head's miss, one answered with another
    object the ranking's: the split ``mmitf evaluate`` prints."""
    from model_export.evaluate import recorder_fold_check

    rngs = [np.random.default_rng(i) for i in range(6)]
    cases = [shape_case(f"c{i}", row_of("point", i), True, "point", "mcp", rng,
                        ["recorder:someone"]) for i, rng in enumerate(rngs)]  # fmt: skip
    assert all(c is not None for c in cases)

    def answer(pick):  # type: ignore[no-untyped-def]
        def scorer(items):  # type: ignore[no-untyped-def]
            pairs = zip(items.num_objects, items.target, strict=True)
            return [np.eye(n + 1)[pick(n, t)] for n, t in pairs]

        return scorer

    none = recorder_fold_check([(["someone"], answer(lambda n, t: n))], cases)
    other = recorder_fold_check([(["someone"], answer(lambda n, t: (t + 1) % n))], cases)
    right = recorder_fold_check([(["someone"], answer(lambda n, t: t))], cases)
    assert none["pointing_misses"] == {"not_pointing": 6, "another_object": 0}
    assert other["pointing_misses"] == {"not_pointing": 0, "another_object": 6}
    assert right["pointing_misses"] == {"not_pointing": 0, "another_object": 0}


@pytest.mark.slow
def test_not_pointing_rows_that_show_the_index_alone_count_in_no_clean_group(hand_shapes) -> None:
    """AnisHerdev's "Scissor" frames whose middle finger is curled show the index alone: with
    ``unclean`` they come as ``unclean_resting``, in none of the clean rows' groups."""
    recorder = "AnisHerdev/RockPaperScissor_AIML_Tkinter_CV"
    own = hand_shapes.recorder == recorder
    assert 20 < (~hand_shapes.shows_class[own]).sum() < 0.2 * own.sum()
    assert hand_shapes.clean[own].all()  # the generator still draws them
    cases = shape_cases(hand_shapes, recorders=[recorder], unclean=True)
    unclean = [c.hands[0].tags for c in cases if "unclean" in c.hands[0].tags]
    assert len(unclean) >= 0.9 * (~hand_shapes.shows_class[own]).sum()
    for tags in unclean:
        assert "unclean_resting" in tags and f"recorder:{recorder}" in tags
        assert not {"resting", "family_v", "index_with_others"} & set(tags)
    assert len(cases) - len(unclean) >= 0.98 * hand_shapes.shows_class[own].sum()


def test_pinch_cases_are_the_simulator_s_pinches_laid_out_as_real_rows() -> None:
    from model_export.pinchcases import PINCH_KINDS, PINCH_VIEWS, behind, pinch_cases

    cases = pinch_cases(n=10, seed=3)
    assert len(cases) == 10 * len(PINCH_KINDS) * len(PINCH_VIEWS)
    for case in cases:
        (hand,) = case.hands
        kind = next(t[6:] for t in hand.tags if t.startswith("class:"))
        line = next(t[5:] for t in hand.tags if t.startswith("line_"))
        check_case(case, False, line)
        assert {"recorder:simulator", "resting"} <= set(hand.tags)
        lm = hand.landmarks
        gap = np.linalg.norm(lm[4] - lm[8]) / np.linalg.norm(lm - lm[0], axis=1).max()
        if kind == "pinch":  # the tips meet on the image, from every side
            assert gap < 0.2
    assert behind(np.array([0.0, 0.6, 0.6])) and not behind(np.array([0.0, 0.6, -0.6]))

"""The shipped weights: the files match the manifest, load with dynamic B and T, agree with the
models rebuilt from their checkpoints, and reproduce the manifest's figures."""

from __future__ import annotations

import pytest

# the training side: a serving install (no train extra) skips these
pytest.importorskip("torch", reason="needs the train extra")

import json
from pathlib import Path

import numpy as np

from app.inference.engine import BaselineEngine, MMITFEngine, sha256
from model_export.export import (
    padding_check,
    parity_baseline,
    parity_mmitf,
    random_batch,
)
from model_export.train import load_checkpoint

from .helpers import HAND_PHOTOS, HAND_SHAPES, WEIGHTS, need

MANIFEST = json.loads((WEIGHTS / "manifest.json").read_text())
FILES = sorted(MANIFEST["files"])


SHIPPED = {"mmitf3.onnx", "mmitf2.onnx", "mmitf3-hand-loc.onnx", "mmitf2-hand.onnx",
           "mmitf3-gated.onnx", "baseline_mlp.onnx"}  # fmt: skip


def test_the_paper_s_models_and_the_variants_are_shipped_with_the_default() -> None:
    assert set(FILES) == SHIPPED
    assert MANIFEST["default"] == "mmitf3-gated"
    gated = MANIFEST["files"]["mmitf3-gated.onnx"]
    # its head learnt from all 31 recorders, so its real-shape figures are the folds'
    assert len(gated["pointing_head"]["recorders"]) == 31
    assert gated["evaluation"]["real_shapes"] is None
    folds = gated["evaluation"]["recorder_folds"]
    assert len(folds["folds"]) == 5 and folds["pointing"]["n"] > 3000
    # the paper's models read what the paper gives them, and only that
    paper = MANIFEST["files"]["mmitf3.onnx"]
    assert [i["name"] for i in paper["inputs"]] == ["pose", "objects", "relation", "mask"]
    assert paper["config"]["hand_shape"] == "none" and not paper["config"]["finger_angles"]


@pytest.mark.parametrize("name", FILES)
def test_every_model_is_calibrated_and_evaluated_on_real_hands(name: str) -> None:
    entry = MANIFEST["files"][name]
    assert entry["calibration"]["temperature"] > 0
    evaluation = entry["evaluation"]
    shapes = evaluation["real_shapes"] or evaluation["recorder_folds"]
    assert shapes["not_pointing"]["n"] > 15000 and shapes["pointing"]["n"] > 1500
    assert evaluation["photos"]["not_pointing"]["n"] > 0
    if entry["training"]["data"] == evaluation["data"]:
        # scored on scenes of the data it was calibrated on, its temperature does no harm (the
        # models of generator 2's data, scored on generator 3's, are less well calibrated there:
        # docs/model.md, "Calibrated probabilities")
        assert evaluation["ece"]["calibrated"] <= evaluation["ece"]["softmax_t1"] + 0.01
    assert {"resting", "hard_negative", "aligned"} <= set(evaluation["cases"])


@pytest.mark.parametrize("name", FILES)
def test_files_match_the_manifest(name: str) -> None:
    entry = MANIFEST["files"][name]
    assert sha256(WEIGHTS / name) == entry["sha256"]
    assert (WEIGHTS / name).stat().st_size == entry["bytes"]
    assert sha256(WEIGHTS / entry["checkpoint"]["path"]) == entry["checkpoint"]["sha256"]
    assert entry["training"]["command"].startswith("mmitf train")
    assert isinstance(entry["training"]["seed"], int)
    assert entry["evaluation"] is not None
    assert entry["evaluation"]["file_sha256"] == entry["sha256"]  # measured on this very file


@pytest.mark.parametrize("name", FILES)
def test_onnx_agrees_with_the_model_rebuilt_from_its_checkpoint(name: str) -> None:
    entry = MANIFEST["files"][name]
    kind, model, ckpt = load_checkpoint(WEIGHTS / entry["checkpoint"]["path"])
    assert kind == entry["kind"] and ckpt["model_args"] == entry["config"]
    if kind == "baseline":
        engine_b = BaselineEngine(WEIGHTS / name)
        assert parity_baseline(model, engine_b).max_abs_diff <= 1e-4  # type: ignore[arg-type]
        return
    engine = MMITFEngine(WEIGHTS / name)
    assert engine.input_names == [i["name"] for i in entry["inputs"]]
    assert parity_mmitf(model, engine).max_abs_diff <= 1e-4  # type: ignore[arg-type]
    assert padding_check(engine).max_abs_diff <= 1e-5
    for b, t in ((1, 2), (2, 65), (64, 11)):
        assert engine.scores(random_batch(b, t, np.random.default_rng(b))).shape == (b, t)


@pytest.mark.slow
def test_the_manifest_figures_on_the_regenerated_test_scenes() -> None:
    need(HAND_SHAPES)
    from model_export.dataset import hand_items
    from model_export.evaluate import metrics, onnx_scorer
    from model_export.shapes import HandShapes
    from model_export.synth import SimConfig, generate

    entry = MANIFEST["files"][f"{MANIFEST['default']}.onnx"]
    config = SimConfig.from_json(entry["training"]["data_config"])
    test_ids = entry["evaluation"]["test_scenes"]
    _, test, split = generate(config, HandShapes.load(HAND_SHAPES), only=test_ids)
    assert list(split.test) == test_ids and {s.scene for s in test} == set(test_ids)
    items = hand_items(test)
    for name in FILES:
        e = MANIFEST["files"][name]
        got = metrics(onnx_scorer(e["kind"], Path(WEIGHTS / name))(items), items)
        assert got["n"] == e["evaluation"]["test_hands"]
        for key in ("accuracy", "top2"):
            assert got[key] == pytest.approx(e["evaluation"]["test"][key], abs=1e-3)


@pytest.mark.slow
def test_the_manifest_real_hand_figures_reproduce() -> None:
    """The real shapes of the recorders each file did not learn from, and the real photos,
    scored again with the shipped files, give the manifest's rates (what docs/model.md
    quotes)."""
    need(HAND_SHAPES)
    need(HAND_PHOTOS)
    from model_export.evaluate import onnx_scorer, photo_check, real_shape_check
    from model_export.folds import trained_on
    from model_export.realchecks import shape_cases
    from model_export.shapes import HandShapes

    table = HandShapes.load(HAND_SHAPES)
    scorers = {e["kind"]: onnx_scorer(e["kind"], WEIGHTS / n) for n, e in MANIFEST["files"].items()}
    seen = {e["kind"]: trained_on(e, table.recorders) for e in MANIFEST["files"].values()}
    shapes = real_shape_check(scorers, shape_cases(table, unclean=True), seen)
    photos = photo_check(scorers, HAND_PHOTOS)["rates"]
    for e in MANIFEST["files"].values():
        summary = e["evaluation"]["real_shapes"]
        pairs = [(photos, e["evaluation"]["photos"])]
        if summary is None:  # learnt from every recorder: its figures are the folds'
            assert shapes["out_of_recorder"][e["kind"]] == []
        else:
            assert summary["recorders"] == len(shapes["out_of_recorder"][e["kind"]])
            pairs.append((shapes["rates"], {k: v for k, v in summary.items() if k != "recorders"}))
        for got, shipped in pairs:
            for group, cell in shipped.items():
                assert got[e["kind"]][group]["n"] == cell["n"]
                # MediaPipe and ONNX Runtime on another CPU round a little differently: a hand
                # on the edge of a decision may tip, no more
                assert abs(got[e["kind"]][group]["correct"] - cell["correct"]) <= 1, group


@pytest.mark.slow
def test_the_default_s_pinch_figure_reproduces() -> None:
    """The simulator's pinches and Cs seen from behind, scored again with the shipped default,
    give the manifest's target value (docs/model.md's pinch row)."""
    from model_export.evaluate import onnx_scorer
    from model_export.pinchcases import pinch_check

    name = f"{MANIFEST['default']}.onnx"
    entry = MANIFEST["files"][name]
    (target,) = [t for t in entry["evaluation"]["targets"] if "pinch" in t["target"]]
    rates = pinch_check({"default": onnx_scorer(entry["kind"], WEIGHTS / name)})["rates"]
    got = min(rates["default"]["pinch_behind"]["rate"], rates["default"]["measure_behind"]["rate"])
    assert got == pytest.approx(target["value"], abs=1 / 300 + 1e-4)
    assert target["met"] and got >= target["bar"]

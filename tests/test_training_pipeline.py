"""A quick train -> export -> ONNX parity -> evaluate round trip through the command line."""

from __future__ import annotations

import pytest

# the training side: a serving install (no train extra) skips these
pytest.importorskip("torch", reason="needs the train extra")

import json

import numpy as np

from app.inference.engine import MMITFEngine, sha256
from mmitf_cli.main import main
from model_export.export import random_batch
from model_export.train import load_checkpoint

from .helpers import HAND_SHAPES, STAND_IN_PHOTOS, TABLETOP

pytestmark = pytest.mark.slow  # trains, exports and evaluates


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline")
    data = root / "data"
    assert main(["data", str(data), "--scenes", "10", "--frames", "4", "--test", "2",
                 "--folds", "2", "--real-shapes", "0"]) == 0  # fmt: skip
    for kind in KINDS[:-1]:
        assert main(["train", "--data", str(data), "--model", kind, "--quick", "--no-progress",
                     "--out", str(root / f"{kind}.pt")]) == 0  # fmt: skip
    if HAND_SHAPES.exists():  # the gated model's head learns from the real recorders
        assert main(["train", "--data", str(data), "--model", "mmitf3-gated", "--quick",
                     "--no-progress", "--transformer", str(root / "mmitf3-hand-loc.pt"),
                     "--hand-shapes", str(HAND_SHAPES), "--leave-out", "Insitee/ASL",
                     "--out", str(root / "mmitf3-gated.pt")]) == 0  # fmt: skip
    return root


# the paper's three, a variant and the variant gated by a pointing head
KINDS = ("mmitf3", "mmitf2", "baseline", "mmitf3-hand-loc", "mmitf3-gated")


def kinds() -> tuple[str, ...]:
    return KINDS if HAND_SHAPES.exists() else KINDS[:-1]


def test_checkpoints_rebuild_from_their_stored_arguments(trained) -> None:
    kind, model, ckpt = load_checkpoint(trained / "mmitf2.pt")
    assert kind == "mmitf2" and ckpt["model_args"]["modalities"] == 2
    assert model.cfg.modalities == 2 and not model.training
    assert ckpt["train_args"]["epochs"] == 2 and ckpt["command"].startswith("mmitf train")
    assert len(ckpt["history"]["epochs"]) >= 1
    calibration = ckpt["history"]["calibration"]
    assert calibration["temperature"] > 0 and calibration["nll"] <= calibration["nll_t1"] + 1e-9
    _, variant, ckpt = load_checkpoint(trained / "mmitf3-hand-loc.pt")
    assert ckpt["model_args"]["hand_shape"] == "token" and variant.cfg.finger_angles
    if HAND_SHAPES.exists():
        kind, gated, ckpt = load_checkpoint(trained / "mmitf3-gated.pt")
        assert kind == "mmitf3-gated" and gated.cfg.pointing_head
        head = ckpt["pointing_head"]
        assert "Insitee/ASL" not in head["recorders"] and len(head["recorders"]) == 30
        assert head["config"]["steps"] == 50 and head["simulated_hands"] > 0
        # the transformer is the one it was given, untouched
        _, given, _ = load_checkpoint(trained / "mmitf3-hand-loc.pt")
        own = {k: v for k, v in gated.state_dict().items() if not k.startswith("pointing.")}
        assert all((own[k] == v).all() for k, v in given.state_dict().items())


def test_export_checks_parity_and_writes_the_manifest(trained, capsys) -> None:
    weights = trained / "weights"
    ckpts = [str(trained / f"{k}.pt") for k in kinds()]
    assert main(["export", *ckpts, "--out", str(weights)]) == 0
    manifest = json.loads((weights / "manifest.json").read_text())
    assert set(manifest["files"]) == {f"{k}.onnx" for k in kinds() if k != "baseline"} | {
        "baseline_mlp.onnx"
    }
    for name, entry in manifest["files"].items():
        assert entry["sha256"] == sha256(weights / name)
        assert entry["checks"]["parity"]["max_abs_diff"] <= 1e-4
        assert entry["training"]["seed"] == 0
        assert entry["checkpoint"]["sha256"] == sha256(weights / entry["checkpoint"]["path"])
        # the temperature the training fitted, for the service
        ckpt = load_checkpoint(trained / f"{entry['kind']}.pt")[2]
        assert entry["calibration"] == ckpt["history"]["calibration"]
    variant = manifest["files"]["mmitf3-hand-loc.onnx"]
    assert [i["name"] for i in variant["inputs"]] == ["pose", "objects", "angles", "mask", "hand"]
    assert [o["name"] for o in variant["outputs"]] == ["scores", "logits"]
    m3 = manifest["files"]["mmitf3.onnx"]
    assert [i["name"] for i in m3["inputs"]] == ["pose", "objects", "relation", "mask"]
    assert m3["checks"]["padding"]["max_abs_diff"] <= 1e-5
    assert m3["config"]["modalities"] == 3 and m3["config"]["d_model"] == 48
    assert [i["name"] for i in manifest["files"]["mmitf2.onnx"]["inputs"]] == [
        "pose",
        "objects",
        "mask",
    ]
    # dynamic B and T beyond what the exporter traced
    engine = MMITFEngine(weights / "mmitf3.onnx")
    for b, t in ((1, 2), (3, 65)):
        assert engine.scores(random_batch(b, t, np.random.default_rng(0))).shape == (b, t)
    assert "parity max" in capsys.readouterr().out


def test_evaluate_writes_the_report_and_fills_the_manifest(trained) -> None:
    weights = trained / "weights"
    if not (weights / "manifest.json").exists():
        ckpts = [str(trained / f"{k}.pt") for k in kinds()]
        main(["export", *ckpts, "--out", str(weights)])
    out = trained / "eval"
    args = ["evaluate", "--data", str(trained / "data"), "--weights", str(weights), "--out",
            str(out), "--cv", "--quick", "--update-manifest", "--real", str(TABLETOP),
            "--photos", str(STAND_IN_PHOTOS), "--hand-shapes", str(HAND_SHAPES), "--cv-jobs", "2",
            "--folds-only", "0", "1"]  # fmt: skip
    if HAND_SHAPES.exists():  # the gated model's leave-recorder-out folds, on a sample of rows
        args += ["--recorder-folds", "2", "--shape-every", "40", "--fold-models", "mmitf3-gated"]
    assert main(args) == 0
    report = json.loads((out / "evaluation.json").read_text())
    assert set(report["test"]) == set(kinds())
    # the real-hand checks, beside the DIP -> TIP rule; calibration; the default's targets
    photos = report["photos"]["rates"]
    rules = {"geometry", "geometry_pip", "geometry_mcp"}
    assert set(photos) == {*kinds(), *rules} and photos["geometry"]["not_pointing"]["n"] == 20
    # which not_pointing hands were taken for pointing: the rule misses all 20 cases (the stand-in's
    # two not-pointing hands, 5 layouts on each of two lines)
    misses = report["photos"]["misses"]
    assert set(misses) == set(photos) and sum(misses["geometry"].values()) == 20
    for kind in photos:
        wrong = photos[kind]["not_pointing"]["n"] - photos[kind]["not_pointing"]["correct"]
        assert sum(misses[kind].values()) == wrong
    assert set(report["feature_scale"]) == {"hand_extent", "dip_tip"}
    if HAND_SHAPES.exists():
        shapes = report["real_shapes"]
        assert shapes["rates"]["geometry"]["not_pointing"]["rate"] == 0.0
        assert shapes["rates"]["mmitf3"]["pointing"]["n"] > 40
        # out-of-recorder: this data drew no real shape, so every model is scored on all 31
        # recorders, but the gated model not on the 30 its head learnt from
        assert len(shapes["out_of_recorder"]["mmitf3"]) == 31
        assert shapes["out_of_recorder"]["mmitf3-gated"] == ["Insitee/ASL"]
        folds = report["recorder_folds"]["mmitf3-gated"]
        held_out = [r for fold in folds["folds"] for r in fold]
        assert len(folds["folds"]) == 2
        assert sorted(held_out) == sorted(shapes["out_of_recorder"]["mmitf3"])
        assert {r["recorder"] for r in folds["recorders"]} <= set(held_out)
        assert 0 <= folds["ece"] <= 1 and folds["rates"]["pointing"]["n"] > 40
        assert any("leave-recorder-out" in t["target"] for t in report["targets"]) is (
            report["default"] == "mmitf3-gated"
        )
    for kind in kinds():
        cal = report["calibration"][kind]
        assert {"top_score", "softmax_t1", "calibrated"} <= set(cal) and cal["temperature"] > 0
    assert (out / "reliability.png").read_bytes()[:4] == b"\x89PNG"
    assert [t["target"] for t in report["targets"]][:1] and report["default"] == "mmitf3"
    for kind in report["test"]:
        assert 0 <= report["test"][kind]["accuracy"] <= 1
        if kind != "mmitf3-gated":
            assert len(report["cv"][kind]["folds"]) == 2
        assert (out / f"confusion_{kind}.png").read_bytes()[:4] == b"\x89PNG"
        conf = np.array(report["confusion"][kind]["matrix"])
        # each share is rounded to 4 decimals in the report: a row of 17 may be 8.5e-4 off
        assert np.allclose(conf.sum(1)[conf.sum(1) > 0], 1.0, rtol=0, atol=1e-3)
    if TABLETOP.exists():
        assert {r["frame"] for r in report["real"]["frames"]} == {"frame1", "frame13", "frame15"}
    md = (out / "evaluation.md").read_text()
    assert "MM-ITF, 3 modalities" in md and "± " in md
    manifest = json.loads((weights / "manifest.json").read_text())
    evaluation = manifest["files"]["mmitf3.onnx"]["evaluation"]
    assert evaluation["test"]["accuracy"] == pytest.approx(
        report["test"]["mmitf3"]["accuracy"], abs=1e-4
    )
    assert evaluation["file_sha256"] == manifest["files"]["mmitf3.onnx"]["sha256"]
    assert evaluation["cv"]["accuracy"]["mean"] == pytest.approx(
        report["cv"]["mmitf3"]["mean_std"]["accuracy"]["mean"]
    )
    assert evaluation["photos"] == photos["mmitf3"] and "ece" in evaluation
    assert evaluation["targets"] == report["targets"]  # the served default's

    # re-exporting the same checkpoint keeps its evaluation; evaluating again without --cv
    # measures the file again and keeps the cross-validation, which is the training's
    assert main(["export", str(trained / "mmitf3.pt"), "--out", str(weights)]) == 0
    kept = json.loads((weights / "manifest.json").read_text())["files"]["mmitf3.onnx"]
    assert kept["evaluation"] == evaluation
    assert main(["evaluate", "--data", str(trained / "data"), "--weights", str(weights), "--out",
                 str(trained / "eval2"), "--update-manifest"]) == 0  # fmt: skip
    again = json.loads((weights / "manifest.json").read_text())["files"]["mmitf3.onnx"]
    assert again["evaluation"]["cv"] == evaluation["cv"]
    assert again["evaluation"]["test"] == evaluation["test"]

    # an entry that came from another checkpoint loses its evaluation when this one replaces it
    other = json.loads((weights / "manifest.json").read_text())
    other["files"]["mmitf3.onnx"]["checkpoint"]["sha256"] = "0" * 64
    (weights / "manifest.json").write_text(json.dumps(other))
    assert main(["export", str(trained / "mmitf3.pt"), "--out", str(weights)]) == 0
    replaced = json.loads((weights / "manifest.json").read_text())["files"]
    assert replaced["mmitf3.onnx"]["evaluation"] is None
    assert replaced["mmitf2.onnx"]["evaluation"] is not None  # not exported now: kept

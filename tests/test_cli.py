from __future__ import annotations

import json

import pytest

from mmitf_cli.main import main
from model_export.dataset import load_dataset

from .helpers import HAND_SHAPES, ROOT, TABLETOP, need


def test_data_writes_the_dataset_and_the_split(tmp_path, capsys) -> None:
    need(HAND_SHAPES)
    out = tmp_path / "ds"
    code = main(["data", str(out), "--scenes", "12", "--frames", "3", "--test", "2",
                 "--folds", "5", "--hand-shapes", str(HAND_SHAPES)])  # fmt: skip
    assert code == 0
    ds = load_dataset(out)
    assert len(ds.samples) == 36 and len(ds.split.test) == 2 and len(ds.split.folds) == 5
    meta = json.loads((out / "meta.json").read_text())
    assert meta["config"]["n_scenes"] == 12 and meta["config"]["real_shapes"] == 0.25
    assert "wrote 36 base samples" in capsys.readouterr().out


def test_data_without_hand_shapes_says_what_to_do(tmp_path, capsys) -> None:
    code = main(["data", str(tmp_path / "ds"), "--hand-shapes", str(tmp_path / "nowhere")])
    assert code == 2
    assert "--real-shapes 0" in capsys.readouterr().err
    assert main(["data", str(tmp_path / "ds"), "--real-shapes", "0", "--scenes", "10",
                 "--frames", "2", "--test", "2", "--folds", "2"]) == 0  # fmt: skip


def test_synth_preview_draws_a_png(tmp_path) -> None:
    pytest.importorskip("matplotlib", reason="needs the train extra")
    out = tmp_path / "preview.png"
    assert main(["synth", "--preview", str(out), "--n", "4", "--scenes", "10", "--frames", "2",
                 "--real-shapes", "0", "--test", "2", "--folds", "2"]) == 0  # fmt: skip
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_synth_preview_of_a_written_dataset(tmp_path) -> None:
    pytest.importorskip("matplotlib", reason="needs the train extra")
    ds = tmp_path / "ds"
    main(["data", str(ds), "--real-shapes", "0", "--scenes", "10", "--frames", "2",
          "--test", "2", "--folds", "2"])  # fmt: skip
    out = tmp_path / "p.png"
    assert main(["synth", "--preview", str(out), "--data", str(ds), "--n", "3"]) == 0
    assert out.stat().st_size > 1000


def test_synth_real_draws_mediapipe_on_the_tabletop_frames(tmp_path, capsys) -> None:
    pytest.importorskip("matplotlib", reason="needs the train extra")
    need(TABLETOP)
    out = tmp_path / "real.png"
    assert main(["synth", "--preview", str(out), "--real", str(TABLETOP)]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"
    assert "drew 3 real frames" in capsys.readouterr().out


def test_real_samples_carry_the_annotated_target() -> None:
    need(TABLETOP)
    from app.hands.landmarker import HandLandmarker
    from model_export.realframes import real_frame_paths, real_sample

    with HandLandmarker() as detector:
        samples = {p.name: real_sample(p, detector) for p in real_frame_paths(TABLETOP)}
    f1 = samples["frame1.jpg"]
    assert [f1.objects[h.target].label for h in f1.hands if h.target is not None] == ["red"]
    f15 = samples["frame15.jpg"]
    assert len(f15.hands) == 2 and all(h.target is None for h in f15.hands)


def test_unknown_command_exits_with_usage() -> None:
    with pytest.raises(SystemExit):
        main(["nonsense"])


def test_predict_runs_the_image_pipeline_in_process(tmp_path, capsys) -> None:
    need(TABLETOP)
    notes = json.loads((TABLETOP / "annotations.json").read_text())["frame1.jpg"]
    objects = tmp_path / "objects.json"
    objects.write_text(
        json.dumps([{"label": o["label"], "box": o["box"]} for o in notes["objects"]])
    )
    drawn = tmp_path / "annotated.jpg"
    assert main(["predict", str(TABLETOP / "frame1.jpg"), "--objects", str(objects),
                 "--out", str(drawn)]) == 0  # fmt: skip
    out = json.loads(capsys.readouterr().out)
    default = json.loads((ROOT / "weights" / "manifest.json").read_text())["default"]
    assert out["hands"][0]["target"]["label"] == "red" and out["model"]["name"] == default
    from PIL import Image

    with Image.open(drawn) as img:
        assert img.size == (700, 950)
    # without objects and without a detector: what to do, as an exit code and on stderr
    assert main(["predict", str(TABLETOP / "frame1.jpg")]) == 2
    assert "--objects objects.json" in capsys.readouterr().err


def test_predict_names_a_bad_input_file_in_one_line(tmp_path, capsys) -> None:
    """Each was a traceback or pydantic's multi-line report."""
    need(TABLETOP)
    frame = str(TABLETOP / "frame1.jpg")
    bad = tmp_path / "bad.json"
    bad.write_text('[{"label": "x", "centroid": [1]}]')
    assert main(["predict", frame, "--objects", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: 0.centroid" in err and len(err.strip().splitlines()) == 1, err
    bad.write_text("nope")
    assert main(["predict", frame, "--objects", str(bad)]) == 2
    assert f"{bad} is not valid JSON" in capsys.readouterr().err
    bad.write_text("[]")
    assert main(["predict", str(tmp_path), "--objects", str(bad)]) == 2  # a folder
    assert "Is a directory" in capsys.readouterr().err


def test_serve_refuses_a_broken_weights_or_detector_folder(tmp_path, monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    (tmp_path / "detector").mkdir()
    monkeypatch.setenv("MMITF_DETECTOR_DIR", str(tmp_path / "detector"))
    assert main(["serve", "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "refusing to start" in err and "detector.json" in err
    assert main(["serve", "--port", "0", "--weights", str(tmp_path)]) == 2
    assert "manifest.json" in capsys.readouterr().err


def _weights_copy(folder):  # type: ignore[no-untyped-def]
    import shutil

    shutil.copytree(ROOT / "weights", folder, ignore=shutil.ignore_patterns("checkpoints"))
    return folder


def _reseal(folder, name: str) -> None:  # type: ignore[no-untyped-def]
    """Write the file's new sha256 into the manifest, as a hand-edited folder would have it."""
    from app.inference.engine import sha256

    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["files"][name]["sha256"] = sha256(folder / name)
    (folder / "manifest.json").write_text(json.dumps(manifest))


@pytest.mark.parametrize(
    ("damage", "says"),
    [
        ("missing", "is named in manifest.json but missing"),
        ("truncated", "sha256"),
        ("corrupt", "cannot be loaded as the mmitf2 model"),
        ("swapped", "its manifest entry (mmitf2) lists pose, objects, mask"),
        ("manifest", "manifest.json cannot be read"),
        ("kind", "is not a weights manifest"),
        ("default", "the manifest's default mmitf9"),
    ],
)
def test_serve_refuses_broken_weights_with_one_line(tmp_path, capsys, damage, says) -> None:  # type: ignore[no-untyped-def]
    """A missing, corrupt or mismatched weights file, or a broken manifest: ``mmitf serve``
    exits 2 with one line that names the file, before it listens (never a half-ready service)."""
    weights = _weights_copy(tmp_path / "weights")
    target = weights / "mmitf2.onnx"
    manifest = json.loads((weights / "manifest.json").read_text())
    if damage == "missing":
        target.unlink()
    elif damage == "truncated":
        target.write_bytes(target.read_bytes()[:1000])
    elif damage == "corrupt":  # not ONNX at all, yet the manifest agrees with its bytes
        target.write_bytes(b"\x08\x07garbage" * 100)
        _reseal(weights, "mmitf2.onnx")
    elif damage == "swapped":  # another model's graph under this name, manifest updated
        target.write_bytes((weights / "mmitf3-hand-loc.onnx").read_bytes())
        _reseal(weights, "mmitf2.onnx")
    elif damage == "manifest":
        (weights / "manifest.json").write_text('{"files": {')
    elif damage == "kind":
        manifest["files"]["mmitf2.onnx"]["kind"] = "mmitf9"
        (weights / "manifest.json").write_text(json.dumps(manifest))
    elif damage == "default":
        manifest["default"] = "mmitf9"
        (weights / "manifest.json").write_text(json.dumps(manifest))
    assert main(["serve", "--port", "0", "--weights", str(weights)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mmitf serve: refusing to start: ") and says in err, err
    assert len(err.strip().splitlines()) == 1, err


def test_every_setting_can_be_given_as_its_environment_variable(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Environment values are strings: each setting takes its own default spelled as one (an
    int Literal refused MMITF_HAND_MODEL_COMPLEXITY=0)."""
    from app.settings import Settings

    defaults = Settings()
    for name in Settings.model_fields:
        value = getattr(defaults, name)
        if value is None or isinstance(value, (list, tuple, dict)):
            continue
        text = str(value).lower() if isinstance(value, bool) else str(value)
        monkeypatch.setenv(f"MMITF_{name.upper()}", text)
    assert Settings() == defaults
    monkeypatch.setenv("MMITF_HAND_MODEL_COMPLEXITY", "0")
    assert Settings().hand_model_complexity == 0
    monkeypatch.setenv("MMITF_HAND_MODEL_COMPLEXITY", "2")
    with pytest.raises(ValueError, match="hand_model_complexity"):
        Settings()


def test_the_service_takes_the_names_of_every_model_the_training_side_makes() -> None:
    pytest.importorskip("torch", reason="needs the train extra")
    from typing import get_args

    from app.inference.engine import ModelName
    from model_export.variants import FILE_NAMES, KINDS, MODELS, TITLES

    assert set(get_args(ModelName)) == set(KINDS)
    assert set(FILE_NAMES) == set(TITLES) == set(KINDS) and "baseline" not in MODELS
    # every variant is a configuration the model accepts
    from model_export.model import MMITFConfig

    for fields in MODELS.values():
        MMITFConfig(**fields)


def test_a_command_of_an_extra_this_install_lacks_says_which_extra(monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    """``mmitf train`` on a serving install (no torch): one line naming the extra, exit 2."""
    import sys

    monkeypatch.setitem(sys.modules, "torch", None)  # import torch raises ModuleNotFoundError
    for name in [m for m in sys.modules if m.startswith("model_export.train")]:
        monkeypatch.delitem(sys.modules, name)
    assert main(["train", "--data", "nowhere", "--out", "nowhere.pt"]) == 2
    assert "pip install 'mmitf[train]'" in capsys.readouterr().err


def test_evaluate_depth_writes_its_report(tmp_path, capsys) -> None:
    """``mmitf evaluate --depth`` on 3 held-out simulated RGB-D scenes: rays, places and the
    table as the geometry recovers them, with and without the depth camera's faults."""
    out = tmp_path / "eval"
    assert main(["evaluate", "--depth", "--depth-scenes", "3", "--weights", str(ROOT / "weights"),
                 "--out", str(out)]) == 0  # fmt: skip
    report = json.loads((out / "depth.json").read_text())
    assert report["scenes"] == "8000-8002"
    for name in ("with_faults", "without_faults"):
        r = report[name]
        assert r["pointing_hands"] > 0 and r["ray_deg"]["index_line"]["median"] < 10
        assert r["table"]["fitted"] > 0 and r["table"]["offset_cm"]["median"] < 2
        assert r["place_cm"]["n"] > 0 and r["place_cm"]["median"] < 10
    assert "pointed place error cm" in capsys.readouterr().out


def test_evaluate_without_data_says_what_to_pass(capsys) -> None:
    with pytest.raises(SystemExit, match="--data is required"):
        main(["evaluate"])


def test_data_generator_3_is_the_shipped_transformers_data() -> None:
    """docs/model.md's data command draws what the shipped default's manifest says its data was
    (generator 4 added cameras beside the person, bent fingers and index-out negatives, which
    ``--shape-sources kinivi`` alone keeps)."""
    import re

    from mmitf_cli.main import build_parser
    from mmitf_cli.training import sim_config
    from model_export.synth import SimConfig

    manifest = json.loads((ROOT / "weights" / "manifest.json").read_text())
    entry = manifest["files"][f"{manifest['default']}.onnx"]
    shipped = SimConfig.from_json(entry["training"]["data_config"])
    doc = (ROOT / "docs" / "model.md").read_text()
    command = re.search(r"^mmitf data (data/synth [^#\n]*)", doc, re.M)
    assert command is not None, "docs/model.md's data command"
    args = build_parser().parse_args(["data", *command[1].split()])
    assert sim_config(args) == shipped
    four = build_parser().parse_args(["data", "out", "--extra-train-scenes", "270",
                                      "--shape-sources", "kinivi"])  # fmt: skip
    assert sim_config(four) != shipped  # the flag alone draws generator 4's cameras and hands
    assert sim_config(four).pinch == 1.0  # and generator 5's pinches
    g4 = build_parser().parse_args(["data", "out", "--generator", "4"])
    assert sim_config(g4).pinch == 0.0 and sim_config(g4).index_out == 1.0

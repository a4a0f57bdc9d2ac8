"""What ``mmitf export`` and ``mmitf evaluate`` do: checkpoints -> ``weights/`` and its manifest;
the paper's evaluation of the shipped files -> JSON, Markdown and patch confusion matrices."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from model_export.dataset import hand_items, load_dataset
from model_export.evaluate import (
    METRICS,
    breakdown,
    cross_validate,
    draw_confusion,
    metrics,
    onnx_scorer,
    patch_confusion,
    real_frame_check,
)
from model_export.variants import FILE_NAMES, ORDER, TITLES

MANIFEST_FORMAT = 1
# Table 1 of Müller et al. (their recordings); None where the paper gives no figure
PAPER = {
    "baseline": {"accuracy": 0.89, "top2": 0.96},
    "mmitf2": {"accuracy": 0.71, "top2": 0.92},
    "mmitf3": {"accuracy": 0.90, "precision": 0.88, "recall": 0.92, "f1": 0.90, "top2": 0.96},
}


def read_manifest(folder: Path) -> dict[str, Any]:
    path = Path(folder) / "manifest.json"
    if not path.is_file():
        return {"format": MANIFEST_FORMAT, "default": "mmitf3", "files": {}}
    manifest: dict[str, Any] = json.loads(path.read_text())
    return manifest


def export_checkpoints(
    checkpoints: Sequence[Path], out: Path, *, default: str | None = None, keep: bool = True
) -> dict[str, Any]:
    """Export each checkpoint to ``out``, check it, and (re)write ``out/manifest.json``; entries of
    files not exported now are kept (``keep=False``: dropped, their files deleted). The checkpoint
    itself is copied to ``out/checkpoints/`` so the ONNX files can be checked against the model
    rebuilt from its stored arguments. ``default`` sets the model the service answers with when a
    request names none."""
    import shutil

    from app.engine import BaselineEngine, MMITFEngine, sha256
    from model_export.export import (
        BASELINE_OPSET,
        export_baseline,
        export_mmitf,
        io_spec,
        padding_check,
        parity_baseline,
        parity_mmitf,
        write_manifest,
    )
    from model_export.graph import OPSET as MMITF_OPSET
    from model_export.model import MMITF, PointingMLP
    from model_export.train import load_checkpoint

    out = Path(out)
    manifest = read_manifest(out)
    exported = set()
    for ckpt_path in checkpoints:
        kind, model, ckpt = load_checkpoint(ckpt_path)
        name = FILE_NAMES[kind]
        exported.add(name)
        path = out / name
        checks: dict[str, Any] = {}
        if kind == "baseline":
            assert isinstance(model, PointingMLP)
            export_baseline(model, path)
            input_names = ["hand"]
            checks["parity"] = parity_baseline(model, BaselineEngine(path)).to_json()
        else:
            assert isinstance(model, MMITF)
            input_names = export_mmitf(model, path)
            engine = MMITFEngine(path)
            checks["parity"] = parity_mmitf(model, engine).to_json()
            checks["padding"] = padding_check(engine).to_json()
        history = ckpt["history"]
        kept = out / "checkpoints" / f"{kind}.pt"
        kept.parent.mkdir(parents=True, exist_ok=True)
        if Path(ckpt_path).resolve() != kept.resolve():
            shutil.copyfile(ckpt_path, kept)
        kept_sha = sha256(kept)
        previous = manifest["files"].get(name, {})
        evaluation = None  # filled by `mmitf evaluate --update-manifest`
        if previous.get("checkpoint", {}).get("sha256") == kept_sha:
            # the same trained model in a new file: its evaluation stays until re-run (its
            # `file_sha256` names the file it was measured on; the cross-validation is the
            # training recipe's and is kept by an evaluation without --cv)
            evaluation = previous.get("evaluation")
        manifest["files"][name] = {
            "kind": kind,
            "sha256": sha256(path),
            "bytes": path.stat().st_size,
            "opset": BASELINE_OPSET if kind == "baseline" else MMITF_OPSET,
            **io_spec(kind, input_names),
            "config": ckpt["model_args"],
            "parameters": ckpt.get("parameters"),
            "training": {
                "command": ckpt.get("command"),
                "seed": ckpt["train_args"]["seed"],
                "args": ckpt["train_args"],
                "data": ckpt.get("data_meta", {}).get("command"),
                "data_config": ckpt.get("data_meta", {}).get("config"),
                "fold": ckpt.get("fold"),
                "best_epoch": history["best_epoch"],
                "val_loss": round(history["best_val_loss"], 5),
                "val_accuracy": round(history["best_val_accuracy"], 4),
                "seconds": round(history["seconds"], 1),
            },
            "checkpoint": {"path": f"checkpoints/{kind}.pt", "sha256": kept_sha},
            "checks": checks,
            # the service's probabilities: softmax(logits / temperature) (app/calibration.py)
            "calibration": history.get("calibration") or None,
            "evaluation": evaluation,
        }
    if not keep:
        for name in set(manifest["files"]) - exported:
            entry = manifest["files"].pop(name)
            (out / name).unlink(missing_ok=True)
            (out / entry["checkpoint"]["path"]).unlink(missing_ok=True)
    if default is not None:
        kinds = {e["kind"] for e in manifest["files"].values()}
        if default not in kinds:
            raise ValueError(f"the default {default} is not among the models {sorted(kinds)}")
        manifest["default"] = default
    manifest["format"] = MANIFEST_FORMAT
    write_manifest(out / "manifest.json", manifest)
    return manifest


def _fmt(m: dict[str, Any], key: str) -> str:
    v = m[key]
    return f"{v['mean']:.3f} ± {v['std']:.3f}" if isinstance(v, dict) else f"{v:.3f}"


RULE_TITLES = {"geometry": "DIP → TIP rule", "geometry_pip": "PIP → TIP rule",
               "geometry_mcp": "MCP → TIP rule"}  # fmt: skip


def _title(kind: str) -> str:
    return TITLES.get(kind, RULE_TITLES.get(kind, kind))


def _ordered(kinds: Sequence[str]) -> list[str]:
    return [k for k in ORDER if k in kinds] + sorted(k for k in kinds if k not in ORDER)


# rows of the hard-case table, and the tags the manifest keeps for each model
CASE_ROWS = ("pointing", "resting", "hard_negative", "finger_on_object", "aligned",
             "aligned_front", "aligned_behind", "bimanual", "two_hands", "real_shape", "outlier",
             "spurious_object")  # fmt: skip
MANIFEST_TAGS = ("pointing", "resting", "hard_negative", "finger_on_object", "aligned",
                 "aligned_front", "aligned_behind", "bimanual")  # fmt: skip


def targets(report: dict[str, Any], kind: str) -> list[dict[str, Any]]:
    """Issue 14's targets for the served model ``kind``: what it reached, the bar, met or not."""
    rows: list[dict[str, Any]] = []

    def add(name: str, value: float | None, bar: float | None) -> None:
        if value is None or bar is None:
            return
        rows.append({"target": name, "value": round(value, 4), "bar": round(bar, 4),
                     "met": bool(value >= bar)})  # fmt: skip

    shapes = report.get("real_shapes", {}).get("rates", {})
    photos = report.get("photos", {}).get("rates", {})
    if kind in shapes:
        add("held-out real shapes, not pointing -> 'not pointing'",
            shapes[kind]["not_pointing"]["rate"], 0.97)  # fmt: skip
        geometry = shapes.get("geometry", {}).get("pointing", {}).get("rate")
        add("held-out real shapes, pointing -> the target", shapes[kind]["pointing"]["rate"], 0.95)
        if geometry is not None:
            add("... above the DIP -> TIP geometry rule", shapes[kind]["pointing"]["rate"],
                geometry + 1e-9)  # fmt: skip
    if kind in photos:
        add("real photos, not_pointing -> 'not pointing'", photos[kind]["not_pointing"]["rate"],
            0.97)  # fmt: skip
    bd = report["breakdown"].get(kind, {})
    add("simulated test scenes, top-1", report["test"][kind]["accuracy"], 0.95)
    if "baseline" in report["breakdown"] and bd.get("aligned", {}).get("n"):
        add("aligned-distractor cases (>= baseline + 0.15)", bd["aligned"]["accuracy"],
            report["breakdown"]["baseline"]["aligned"]["accuracy"] + 0.15)  # fmt: skip
    for tag in ("resting", "hard_negative"):
        if bd.get(tag, {}).get("n"):
            add(f"simulated {tag.replace('_', ' ')} -> 'not pointing'", bd[tag]["accuracy"], 0.97)
    real = report.get("real", {}).get("all_correct", {})
    if kind in real:
        add("the three real tabletop frames right", float(real[kind]), 1.0)
    return rows


def _rate(cell: dict[str, Any]) -> str:
    return f"{cell['rate']:.3f} ({cell['correct']}/{cell['n']})"


def _markdown(report: dict[str, Any]) -> str:
    lines = []
    kinds = _ordered([k for k in report["test"]])
    if report.get("cv"):
        n_folds = len(next(iter(report["cv"].values()))["folds"])
        lines += [
            f"Cross-validation ({n_folds} folds; test scenes {report['test_scenes']}; "
            "mean ± std over the folds), beside the paper's Table 1 (their recordings):",
            "",
            "| model | " + " | ".join(METRICS) + " | paper: accuracy | paper: top-2 |",
            "|---|" + "---|" * (len(METRICS) + 2),
        ]
        for kind in _ordered(list(report["cv"])):
            ms = report["cv"][kind]["mean_std"]
            paper = PAPER.get(kind, {})
            cells = [f"{paper[k]:.2f}" if k in paper else "–" for k in ("accuracy", "top2")]
            lines.append(f"| {_title(kind)} | " + " | ".join(_fmt(ms, k) for k in METRICS)
                         + " | " + " | ".join(cells) + " |")  # fmt: skip
        lines.append("")
    lines += [
        f"Shipped weights on the {report['test_hands']} hands of the held-out test scenes:",
        "",
        "| model | " + " | ".join(METRICS) + " |",
        "|---|" + "---|" * len(METRICS),
    ]
    for kind in kinds:
        lines.append(
            f"| {_title(kind)} | "
            + " | ".join(_fmt(report["test"][kind], k) for k in METRICS)
            + " |"
        )
    cols = kinds + [k for k in ("geometry", "geometry_pip", "geometry_mcp")
                    if k in report["breakdown"]]  # fmt: skip
    lines += ["", "Cases of the simulated test scenes (shipped weights): accuracy (hands)", ""]
    lines.append("| case | " + " | ".join(_title(k) for k in cols) + " |")
    lines.append("|---|" + "---|" * len(cols))
    first = report["breakdown"][kinds[0]]
    for tag in [t for t in CASE_ROWS if t in first] + [t for t in first if t.startswith("obj")]:
        n = first[tag]["n"]
        if n == 0:
            continue
        cells = [f"{report['breakdown'][k][tag]['accuracy']:.3f}" for k in cols]
        lines.append(f"| {tag} ({n}) | " + " | ".join(cells) + " |")
    if report.get("feature_scale"):
        ext, dip = report["feature_scale"]["hand_extent"], report["feature_scale"]["dip_tip"]
        lines += ["", f"In `pose` (landmarks over the image size) the test scenes' hands span "
                  f"{ext['p50']:.3f} of the frame from the wrist (10th / 90th percentile "
                  f"{ext['p10']:.3f} / {ext['p90']:.3f}); their DIP -> TIP segment is "
                  f"{dip['p50']:.4f} ({dip['p10']:.4f} / {dip['p90']:.4f})."]  # fmt: skip
    for key, title, groups in (
        ("real_shapes", "Held-out real hand shapes in tabletop frames (the test pool; "
         "`model_export/realchecks.py`): rate of the right answer (hands)",
         (("not_pointing", "not pointing (Open, Close, OK) -> 'not pointing'"),
          ("close", "… Close (fists)"), ("open", "… Open (palms)"), ("ok", "… OK"),
          ("pointing", "pointing (Pointer) -> the target"))),
        ("photos", "Real photos (MediaPipe on `images/hands`, objects laid around each hand): "
         "rate of 'not pointing' (hands x layouts)",
         (("not_pointing", "not_pointing photos"),
          ("index_up", "index_up photos (a finger raised at the camera: either answer)"))),
    ):  # fmt: skip
        if not report.get(key):
            continue
        rates = report[key]["rates"]
        cols_k = [k for k in cols if k in rates]
        lines += ["", title + ":", "", "| case | " + " | ".join(_title(k) for k in cols_k) + " |",
                  "|---|" + "---|" * len(cols_k)]  # fmt: skip
        for g, label in groups:
            lines.append(f"| {label} | " + " | ".join(_rate(rates[k][g]) for k in cols_k) + " |")
        misses = report[key].get("misses", {})
        named = [k for k in kinds if misses.get(k)]  # the models; the rules miss every one
        if named:
            lines += ["", "not_pointing photo hands taken for pointing (photo-hand: layouts):", ""]
            lines += [f"- {_title(k)}: " + ", ".join(f"{h} {n}" for h, n in misses[k].items())
                      for k in named]  # fmt: skip
    if report.get("calibration"):
        lines += ["", "Calibration on the test scenes: expected calibration error of the top "
                  "token (10 bins)", "", "| model | temperature | raw top score | softmax, T = 1 "
                  "| calibrated |", "|---|---|---|---|---|"]  # fmt: skip
        for kind in kinds:
            c = report["calibration"].get(kind)
            if c:
                lines.append(f"| {_title(kind)} | {c['temperature']:.3f} | "
                             f"{c['top_score']['ece']:.3f} | {c['softmax_t1']['ece']:.3f} | "
                             f"{c['calibrated']['ece']:.3f} |")  # fmt: skip
    if report.get("real"):
        lines += ["", "Real tabletop frames (MediaPipe hands, annotated cubes):", ""]
        lines.append("| frame | hand | truth | " + " | ".join(_title(k) for k in kinds) + " |")
        lines.append("|---|---|---|" + "---|" * len(kinds))
        for row in report["real"]["frames"]:
            cells = [f"{row[k] or 'none'} {'✓' if row[f'{k}_ok'] else '✗'}" for k in kinds]
            lines.append(f"| {row['frame']} | {row['handedness']} | {row['truth'] or 'none'} | "
                         + " | ".join(cells) + " |")  # fmt: skip
    if report.get("targets"):
        default = report["default"]
        lines += ["", f"Targets of issue 14 for the served default ({_title(default)}):", "",
                  "| target | value | bar | met |", "|---|---|---|---|"]  # fmt: skip
        for t in report["targets"]:
            lines.append(f"| {t['target']} | {t['value']:.3f} | {t['bar']:.3f} | "
                         f"{'yes' if t['met'] else '**no**'} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def run_evaluation(
    *,
    data: Path,
    weights: Path,
    out: Path,
    real: Path | None,
    cv: bool,
    folds: Sequence[int] | None,
    quick: bool,
    update_manifest: bool,
    cv_epochs: int | None = None,
    cv_samples_per_epoch: int | None = None,
    hand_shapes: Path | None = None,
    photos: Path | None = None,
    reliability_png: Path | None = None,
    cv_jobs: int = 1,
    cv_models: Sequence[str] | None = None,
) -> dict[str, Any]:
    from model_export.evaluate import (
        GEOMETRY_LINES,
        calibration_check,
        feature_scale,
        geometry_scorer,
        photo_check,
        real_shape_check,
    )
    from model_export.model import MMITFConfig
    from model_export.train import QUICK, TrainConfig

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ds = load_dataset(data)
    manifest = read_manifest(weights)
    if not manifest["files"]:
        raise FileNotFoundError(
            f"no manifest.json with exported files in {weights}; run mmitf export"
        )
    test = ds.scenes(ds.split.test)
    items = hand_items(test)
    report: dict[str, Any] = {
        "data": str(data),
        "data_config": ds.meta.get("config"),
        "test_scenes": list(ds.split.test),
        "test_hands": len(items),
        "default": manifest.get("default", "mmitf3"),
        "test": {},
        "breakdown": {},
        "confusion": {},
        "calibration": {},
    }
    scorers = {}
    for name, entry in manifest["files"].items():
        kind = entry["kind"]
        scorer = onnx_scorer(kind, Path(weights) / name)
        scorers[kind] = scorer
        scores = scorer(items)
        report["test"][kind] = metrics(scores, items)
        report["breakdown"][kind] = breakdown(test, scores)
        conf = patch_confusion(scores, items)
        report["confusion"][kind] = conf.to_json()
        title = f"{_title(kind)}: patch confusion, test scenes (rows: true patch)"
        draw_confusion(conf, out / f"confusion_{kind}.png", title)
        temperature = float((entry.get("calibration") or {}).get("temperature", 1.0))
        cal = calibration_check(onnx_scorer(kind, Path(weights) / name, logits=True), scorer,
                                items, temperature)  # fmt: skip
        report["calibration"][kind] = cal
    if report["calibration"]:
        from model_export.calibrate import Reliability, draw_reliability

        def rel(d: dict[str, Any]) -> Reliability:
            return Reliability(ece=d["ece"], bins=d["bins"])

        ordered = [(_title(k), rel(report["calibration"][k]["top_score"]),
                    rel(report["calibration"][k]["calibrated"]))
                   for k in _ordered(list(report["calibration"]))]  # fmt: skip
        draw_reliability(ordered, reliability_png or out / "reliability.png")
    rules = {name: geometry_scorer(line) for name, line in GEOMETRY_LINES.items()}
    for name, rule in rules.items():
        report["breakdown"][name] = breakdown(test, rule(items))
    report["feature_scale"] = feature_scale(items)
    checks = {**scorers, **rules}
    if hand_shapes is not None and Path(hand_shapes).exists():
        report["real_shapes"] = real_shape_check(checks, hand_shapes)
    if photos is not None and Path(photos).exists():
        report["photos"] = photo_check(checks, photos)
    if real is not None and Path(real).exists():
        report["real"] = real_frame_check(scorers, real)
    if cv:
        cfgs = {
            e["kind"]: MMITFConfig(**e["config"])
            for e in manifest["files"].values()
            if e["kind"] != "baseline"
        }
        train_cfg = QUICK
        if not quick:
            # the shipped models' training arguments, with a smaller budget if asked for
            args = next(iter(manifest["files"].values()))["training"]["args"]
            train_cfg = TrainConfig(**args)
            if cv_epochs:
                train_cfg = replace(train_cfg, epochs=cv_epochs)
            if cv_samples_per_epoch:
                train_cfg = replace(train_cfg, samples_per_epoch=cv_samples_per_epoch)
        kinds = _ordered([k for k in scorers if cv_models is None or k in cv_models])
        report["cv"] = cross_validate(ds, kinds, cfgs, train_cfg, folds=folds, jobs=cv_jobs)
        report["cv_train_args"] = train_cfg.to_dict()
    if report["default"] in scorers:
        report["targets"] = targets(report, report["default"])
    report["markdown"] = _markdown(report)
    (out / "evaluation.json").write_text(json.dumps(report, indent=1, default=_json_default) + "\n")
    (out / "evaluation.md").write_text(report["markdown"])
    if update_manifest:
        from model_export.export import write_manifest

        for entry in manifest["files"].values():
            kind = entry["kind"]
            # not re-run for this model: an evaluation there is of this checkpoint's training
            # recipe (export keeps it only for the same checkpoint)
            cv_figures = report.get("cv", {}).get(kind, {}).get("mean_std") or (
                entry.get("evaluation") or {}
            ).get("cv")
            cal = report["calibration"][kind]
            entry["evaluation"] = {
                "file_sha256": entry["sha256"],  # the file these figures were measured on
                "data": ds.meta.get("command"),
                "test_scenes": list(ds.split.test),
                "test": {k: round(v, 4) for k, v in report["test"][kind].items() if k in METRICS},
                "test_hands": len(items),
                "cases": {t: {"accuracy": round(report["breakdown"][kind][t]["accuracy"], 4),
                              "hands": report["breakdown"][kind][t]["n"]}
                          for t in MANIFEST_TAGS if report["breakdown"][kind][t]["n"]},
                "real_shapes": report.get("real_shapes", {}).get("rates", {}).get(kind),
                "photos": report.get("photos", {}).get("rates", {}).get(kind),
                "ece": {k: cal[k]["ece"] for k in ("top_score", "softmax_t1", "calibrated")},
                "cv": cv_figures,
                "real_frames_all_correct": report.get("real", {}).get("all_correct", {}).get(kind),
            }  # fmt: skip
            if kind == report["default"] and report.get("targets"):
                entry["evaluation"]["targets"] = report["targets"]
        write_manifest(Path(weights) / "manifest.json", manifest)
    return report


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"cannot serialise {type(value)}")

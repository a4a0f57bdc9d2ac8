"""What ``mmitf export`` and ``mmitf evaluate`` do: checkpoints -> ``weights/`` and its manifest;
the paper's evaluation of the shipped files -> JSON, Markdown and patch confusion matrices."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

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
from model_export.pinchcases import pinch_check, pinch_labels
from model_export.recorders import FAMILIES
from model_export.variants import FILE_NAMES, ORDER, TITLES

if TYPE_CHECKING:
    from app.inference.engine import ModelName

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

    from app.inference.engine import BaselineEngine, MMITFEngine, sha256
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
            # the service's probabilities: softmax(logits / temperature)
            # (app/inference/calibration.py)
            "calibration": history.get("calibration") or None,
            # a gated model's head: the recorders it learnt from and how (model_export/pointing.py)
            "pointing_head": ckpt.get("pointing_head"),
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
    if kind.endswith(" (folds)"):
        return _title(kind.removesuffix(" (folds)")) + ", leave-recorder-out folds"
    title = TITLES.get(cast("ModelName", kind))  # a model's, else a rule's or the name itself
    return title or RULE_TITLES.get(kind, kind)


def _ordered(kinds: Sequence[str]) -> list[str]:
    return [k for k in ORDER if k in kinds] + sorted(k for k in kinds if k not in ORDER)


# rows of the hard-case table, and the tags the manifest keeps for each model
CASE_ROWS = ("pointing", "resting", "hard_negative", "finger_on_object", "aligned",
             "aligned_front", "aligned_behind", "bimanual", "two_hands", "real_shape", "outlier",
             "spurious_object")  # fmt: skip
MANIFEST_TAGS = ("pointing", "resting", "hard_negative", "finger_on_object", "aligned",
                 "aligned_front", "aligned_behind", "bimanual")  # fmt: skip


MIN_RECORDER_HANDS = 20  # a recorder's rate counts against a bar from this many hands up
MIN_FAMILY_HANDS = 20  # ... and a family's


def _worst_recorder(rows: Sequence[dict[str, Any]], group: str) -> float | None:
    rates = [r[group]["rate"] for r in rows if r.get(group) and r[group]["n"] >= MIN_RECORDER_HANDS]
    return min(rates) if rates else None


def targets(report: dict[str, Any], kind: str) -> list[dict[str, Any]]:
    """Issue 38's targets for the served model ``kind`` (issue 27's, raised): what it reached,
    the bar, met or not. Real shapes are out-of-recorder: the leave-recorder-out folds' when
    they ran, else the shipped file's on the recorders it did not learn from."""
    rows: list[dict[str, Any]] = []

    def add(name: str, value: float | None, bar: float | None) -> None:
        if value is None or bar is None:
            return
        rows.append({"target": name, "value": round(value, 4), "bar": round(bar, 4),
                     "met": bool(value >= bar)})  # fmt: skip

    folds = report.get("recorder_folds", {}).get(kind)
    shipped = report.get("real_shapes", {})
    rates = folds["rates"] if folds else shipped.get("rates", {}).get(kind)
    recorders = folds["recorders"] if folds else shipped.get("recorders", {}).get(kind)
    where = "leave-recorder-out folds" if folds else "recorders it did not learn from"
    if rates:
        add(f"real pointing shapes -> the target ({where})", rates["pointing"]["rate"], 0.98)
        add(f"... worst recorder (>= {MIN_RECORDER_HANDS} hands)",
            _worst_recorder(recorders or [], "pointing"), 0.95)  # fmt: skip
        add(f"real not-pointing shapes -> 'not pointing', objects on every line ({where})",
            rates["not_pointing"]["rate"], 0.99)  # fmt: skip
        families = [rates[f"family_{f}"]["rate"] for f in FAMILIES if f != "point"
                    and rates.get(f"family_{f}", {}).get("n", 0) >= MIN_FAMILY_HANDS]  # fmt: skip
        add("... worst family (V, horns, three, fist, ...)", min(families, default=None), 0.97)
        add(f"... worst recorder (>= {MIN_RECORDER_HANDS} hands)",
            _worst_recorder(recorders or [], "not_pointing"), 0.97)  # fmt: skip
    pinch = report.get("pinch", {}).get("rates", {}).get(kind)
    if pinch:
        add(
            "simulated pinch and C seen from behind the hand -> 'not pointing'",
            min(pinch["pinch_behind"]["rate"], pinch["measure_behind"]["rate"]),
            0.97,
        )
    photos = report.get("photos", {}).get("rates", {})
    if kind in photos:
        add("real photos, not_pointing -> 'not pointing' (DIP -> TIP and MCP -> TIP layouts)",
            photos[kind]["not_pointing"]["rate"], 1.0)  # fmt: skip
    bd = report["breakdown"].get(kind, {})
    add("simulated test scenes, top-1", report["test"][kind]["accuracy"], 0.97)
    if bd.get("aligned", {}).get("n"):
        add("aligned-distractor cases", bd["aligned"]["accuracy"], 0.92)
    real = report.get("real", {}).get("all_correct", {})
    if kind in real:
        add("the three real tabletop frames right", float(real[kind]), 1.0)
    if folds and folds.get("ece") is not None:
        rows.append({"target": "calibration ECE on the folds (<= 0.03)",
                     "value": round(folds["ece"], 4), "bar": 0.03,
                     "met": bool(folds["ece"] <= 0.03)})  # fmt: skip
    return rows


def _rate(cell: dict[str, Any]) -> str:
    rate = cell["correct"] / cell["n"] if cell["n"] else float("nan")
    return f"{rate:.3f} ({cell['correct']}/{cell['n']})"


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
    if report.get("real_shapes"):
        lines += _shape_lines(report, cols)
    if report.get("pinch"):
        rates = report["pinch"]["rates"]
        cols_k = [k for k in cols if k in rates]
        lines += ["", "The simulator's pinches and Cs (`model_export/pinchcases.py`: the thumb and "
                  "the index curled towards each other, which no recorder shows), either hand, an "
                  "object on one of the finger's lines in turn -> 'not pointing': rate of the "
                  "right answer (hands)", "",
                  "| case | " + " | ".join(_title(k) for k in cols_k) + " |",
                  "|---|" + "---|" * len(cols_k)]  # fmt: skip
        for g, label in pinch_labels():
            lines.append(f"| {label} | " + " | ".join(_rate(rates[k][g]) for k in cols_k) + " |")
    if report.get("photos"):
        rates = report["photos"]["rates"]
        cols_k = [k for k in cols if k in rates]
        lines += ["", "Real photos (MediaPipe on `images/hands`, objects laid around each hand, "
                  "one on its DIP -> TIP or its MCP -> TIP line): rate of the right answer "
                  "(hands x layouts)", "",
                  "| case | " + " | ".join(_title(k) for k in cols_k) + " |",
                  "|---|" + "---|" * len(cols_k)]  # fmt: skip
        for g, label in (
            ("not_pointing", "not_pointing photos -> 'not pointing'"),
            ("not_pointing_dip", "… object on the DIP -> TIP line"),
            ("not_pointing_mcp", "… object on the MCP -> TIP line"),
            ("index_up", "index_up photos -> the object on the finger's line"),
        ):
            lines.append(f"| {label} | " + " | ".join(_rate(rates[k][g]) for k in cols_k) + " |")
        misses = report["photos"].get("misses", {})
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
        lines += ["", f"Targets of issue 38 for the served default ({_title(default)}):", "",
                  "| target | value | bar | met |", "|---|---|---|---|"]  # fmt: skip
        for t in report["targets"]:
            lines.append(f"| {t['target']} | {t['value']:.4f} | {t['bar']:.2f} | "
                         f"{'yes' if t['met'] else '**no**'} |")  # fmt: skip
    return "\n".join(lines) + "\n"


SHAPE_ROWS = (
    ("pointing", "pointing -> the target"),
    ("points_down", "… finger down the image"), ("points_left", "… to the left"),
    ("points_right", "… to the right"), ("towards_camera", "… at the webcam (foreshortened)"),
    ("foreshortened", "… its tip within a palm of the wrist on the image (any class)"),
    ("not_pointing", "not pointing -> 'not pointing'"),
    ("line_dip", "… an object on the DIP -> TIP line"), ("line_pip", "… on PIP -> TIP"),
    ("line_mcp", "… on MCP -> TIP"), ("line_wrist", "… on wrist -> TIP"),
    ("line_off", "… on none of them"),
    ("index_with_others", "… index finger out with others"),
    ("unclean_pointing", "pointing rows that show no pointing shape (left out above) -> the "
     "object on the finger's line"),
    ("unclean_not_pointing", "not-pointing rows that show the index alone, their class's "
     "other finger curled (left out above) -> 'not pointing'"),
    *((f"family_{f}", f"… family {f}") for f in FAMILIES if f != "point"),
)  # fmt: skip


def _shape_lines(report: dict[str, Any], cols: Sequence[str]) -> list[str]:
    """The real-shape tables: every model out-of-recorder, then the folds by recorder."""
    shapes = report["real_shapes"]
    rates = dict(shapes["rates"])
    folds = report.get("recorder_folds", {})
    for kind, fold in folds.items():
        rates[f"{kind} (folds)"] = fold["rates"]
    cols_k = [k for k in cols if k in rates] + [f"{k} (folds)" for k in folds]
    lines = ["", "Real hand shapes of 31 recorders in frames (`model_export/realchecks.py`), "
             "**out-of-recorder**: each model scored on the recorders it did not learn from "
             "(the shipped files), or on each leave-recorder-out fold's own (folds). Rate of "
             "the right answer (hands):", "",
             "| case | " + " | ".join(_title(k) for k in cols_k) + " |",
             "|---|" + "---|" * len(cols_k)]  # fmt: skip
    for g, label in SHAPE_ROWS:
        cells = [rates[k].get(g) for k in cols_k]
        if all(c is None or not c["n"] for c in cells):
            continue
        lines.append(f"| {label} | " + " | ".join(_rate(c) if c and c["n"] else "–"
                                                  for c in cells) + " |")  # fmt: skip
    seen = ", ".join(f"{_title(k)} {len(v)}" for k, v in shapes["out_of_recorder"].items()
                     if k in cols)  # fmt: skip
    lines += ["", f"Recorders each shipped file is scored on: {seen}."]
    for kind, fold in folds.items():
        lines += [
            "",
            f"{_title(kind)}, leave-recorder-out ({len(fold['folds'])} folds), per "
            "recorder, worst first:",
            "",
            "| recorder | pointing -> target | not pointing -> none |",
            "|---|---|---|",
        ]
        for row in fold["recorders"]:
            cells = [_rate(row[g]) if row.get(g) else "–" for g in ("pointing", "not_pointing")]
            lines.append(f"| {row['recorder']} | " + " | ".join(cells) + " |")
        if (misses := fold.get("pointing_misses")) is not None:
            lines += ["", f"Its pointing hands answered wrong: {misses['not_pointing']} as "
                      f"\"not pointing\" (the head), {misses['another_object']} with another "
                      "object (the transformer's ranking)."]  # fmt: skip
    return lines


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
    recorder_folds: int | None = None,
    fold_models: Sequence[str] | None = None,
    shape_every: int = 1,
    fold_temperature: bool = False,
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
    rules = {name: geometry_scorer(line) for name, line in GEOMETRY_LINES.items()}
    for name, rule in rules.items():
        report["breakdown"][name] = breakdown(test, rule(items))
    report["feature_scale"] = feature_scale(items)
    checks = {**scorers, **rules}
    if hand_shapes is not None and Path(hand_shapes).exists():
        from model_export.folds import trained_on
        from model_export.realchecks import shape_cases
        from model_export.shapes import HandShapes

        shapes = HandShapes.load(hand_shapes)
        cases = shape_cases(shapes, every=shape_every, unclean=True)
        seen = {e["kind"]: trained_on(e, shapes.recorders) for e in manifest["files"].values()}
        report["real_shapes"] = real_shape_check(checks, cases, seen)
        report["pinch"] = pinch_check(checks)
        if recorder_folds:
            report["recorder_folds"] = _recorder_folds(
                manifest, weights, data, shapes, cases, recorder_folds, fold_models, cv_epochs,
                cv_samples_per_epoch, out / "folds", fold_temperature)  # fmt: skip
            for kind in report["recorder_folds"] if fold_temperature else ():
                # the test scenes' calibration, again at the temperature of the folds
                name, entry = next((n, e) for n, e in manifest["files"].items()
                                   if e["kind"] == kind)  # fmt: skip
                report["calibration"][kind] = calibration_check(
                    onnx_scorer(kind, Path(weights) / name, logits=True), scorers[kind], items,
                    float(entry["calibration"]["temperature"]))  # fmt: skip
    if report["calibration"]:
        from model_export.calibrate import Reliability, draw_reliability

        def rel(d: dict[str, Any]) -> Reliability:
            return Reliability(ece=d["ece"], bins=d["bins"])

        ordered = [(_title(k), rel(report["calibration"][k]["top_score"]),
                    rel(report["calibration"][k]["calibrated"]))
                   for k in _ordered(list(report["calibration"]))]  # fmt: skip
        draw_reliability(ordered, reliability_png or out / "reliability.png")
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
        # a gated model's decision is its head's, learnt from recorders, not scenes: its
        # out-of-recorder folds are --recorder-folds
        kinds = _ordered([k for k in scorers if (cv_models is None or k in cv_models)
                          and not cfgs.get(k, MMITFConfig()).pointing_head])  # fmt: skip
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
                # out-of-recorder: the recorders this file did not learn from
                "real_shapes": _shape_summary(report.get("real_shapes", {}), kind),
                "recorder_folds": _fold_summary(report.get("recorder_folds", {}).get(kind)),
                "photos": report.get("photos", {}).get("rates", {}).get(kind),
                "ece": {k: cal[k]["ece"] for k in ("top_score", "softmax_t1", "calibrated")},
                "cv": cv_figures,
                "real_frames_all_correct": report.get("real", {}).get("all_correct", {}).get(kind),
            }  # fmt: skip
            if kind == report["default"] and report.get("targets"):
                entry["evaluation"]["targets"] = report["targets"]
        write_manifest(Path(weights) / "manifest.json", manifest)
    return report


def _recorder_folds(
    manifest: dict[str, Any],
    weights: Path,
    data: Path,
    shapes: Any,
    cases: Sequence[Any],
    k: int,
    kinds: Sequence[str] | None,
    cv_epochs: int | None,
    cv_samples_per_epoch: int | None,
    cache: Path | None = None,
    fit_temperature_on_folds: bool = False,
) -> dict[str, Any]:
    """``model_export/folds.py`` for each of ``kinds`` (default: the served default): the
    leave-recorder-out folds' rates, per recorder, and the calibration of their answers. With
    ``fit_temperature_on_folds`` each model's temperature is fitted again on its folds' answers
    and written into its manifest entry (``manifest``, in memory)."""
    from app.inference.calibration import probabilities
    from model_export.calibrate import reliability, top_confidence
    from model_export.evaluate import recorder_fold_check
    from model_export.folds import fold_models, folds_of
    from model_export.train import TrainConfig, mmitf_scores

    folds = folds_of(shapes, k)
    out: dict[str, Any] = {}
    for entry in manifest["files"].values():
        kind = entry["kind"]
        if kind not in (kinds or [manifest["default"]]) or kind == "baseline":
            continue
        train_cfg = TrainConfig(**entry["training"]["args"])
        if cv_epochs:
            train_cfg = replace(train_cfg, epochs=cv_epochs)
        if cv_samples_per_epoch:
            train_cfg = replace(train_cfg, samples_per_epoch=cv_samples_per_epoch)
        models = fold_models(Path(weights) / entry["checkpoint"]["path"], data, shapes, folds,
                             train_cfg, cache=cache)  # fmt: skip

        scorers = [(f, partial(mmitf_scores, m, logits=True))
                   for f, m in zip(folds, models, strict=True)]  # fmt: skip
        check = recorder_fold_check(scorers, cases)
        items, logits = check.pop("items"), check.pop("scores")
        if fit_temperature_on_folds:
            entry["calibration"] = fold_calibration(logits, items.label_index(), len(folds))
        temperature = float((entry.get("calibration") or {}).get("temperature", 1.0))
        conf = top_confidence([probabilities(z, temperature) for z in logits],
                              items.label_index())  # fmt: skip
        check["ece"] = reliability(*conf).ece
        check["temperature"] = temperature
        out[kind] = check
    return out


MANIFEST_SHAPE_GROUPS = ("pointing", "not_pointing", "index_with_others", "line_dip", "line_mcp",
                         "towards_camera")  # fmt: skip


def _shape_summary(shapes: dict[str, Any], kind: str) -> dict[str, Any] | None:
    rates = shapes.get("rates", {}).get(kind)
    if rates is None or not shapes["out_of_recorder"][kind]:
        return None  # it learnt from every recorder: its figures are the folds
    return {"recorders": len(shapes["out_of_recorder"][kind]),
            **{g: rates[g] for g in MANIFEST_SHAPE_GROUPS}}  # fmt: skip


def _fold_summary(folds: dict[str, Any] | None) -> dict[str, Any] | None:
    if folds is None:
        return None
    return {"folds": folds["folds"], "ece": round(folds["ece"], 4),
            **{g: folds["rates"][g] for g in MANIFEST_SHAPE_GROUPS},
            "worst_recorders": folds["recorders"][:5]}  # fmt: skip


def fold_calibration(logits: list[Any], labels: Any, folds: int) -> dict[str, Any]:
    """The temperature that minimises the negative log-likelihood of the folds' answers
    (out-of-recorder real hands), as the manifest's ``calibration``."""
    from model_export.calibrate import fit_temperature, nll

    t = fit_temperature(logits, labels)
    return {
        "temperature": round(t, 4),
        "source": "recorder_folds",
        "fitted_on": f"the leave-recorder-out folds' answers: {len(labels)} real hands of "
        f"recorders each fold's model did not learn from ({folds} folds)",
        "hands": len(labels),
        "nll_t1": round(nll(logits, labels, 1.0), 4),
        "nll": round(nll(logits, labels, t), 4),
    }


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"cannot serialise {type(value)}")

"""The training side of the ``mmitf`` command line: ``data``, ``synth``, ``train`` and ``export``
(``evaluate`` is ``mmitf_cli/evaluation.py``).

Each command imports ``model_export`` (torch and the rest of the training dependencies) only
when it runs, so ``mmitf serve`` starts without them."""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app.inference.engine import MODEL_NAMES

if TYPE_CHECKING:
    from model_export.dataset import Sample, Split
    from model_export.synth import SimConfig, SimulatedScene

# ../shared/data beside a source checkout; elsewhere pass the paths explicitly
SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def register(sub: Any) -> None:
    """Add the data and training commands to the ``mmitf`` parser's subcommands."""
    p = sub.add_parser("data", help="write simulated base samples and the paper's scene split")
    p.add_argument("out", type=Path, help="output folder")
    _add_sim_args(p)
    p.set_defaults(func=cmd_data)

    p = sub.add_parser("synth", help="draw simulated samples, or real frames, to a PNG")
    p.add_argument("--preview", type=Path, required=True, help="PNG to write")
    p.add_argument("--n", type=int, default=16, help="samples to draw (default 16)")
    p.add_argument("--data", type=Path, help="draw from this dataset instead of simulating")
    p.add_argument(
        "--real",
        type=Path,
        action="append",
        help="a real frame (or a folder of them) with annotations.json beside it; repeatable",
    )
    _add_sim_args(p)
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("train", help="train MM-ITF or the baseline's pointing MLP")
    p.add_argument("--data", type=Path, required=True, help="a dataset written by `mmitf data`")
    p.add_argument("--model", choices=MODEL_NAMES, default="mmitf3",
                   help="which model (model_export/variants.py)")  # fmt: skip
    p.add_argument("--fold", type=int, default=0, help="train / validation scenes of this fold")
    p.add_argument("--no-extra", action="store_true", help="leave out the extra training scenes")
    p.add_argument("--out", type=Path, required=True, help="checkpoint to write (.pt)")
    p.add_argument("--quick", action="store_true", help="a tiny run, for tests")
    p.add_argument("--epochs", type=int)
    p.add_argument("--samples-per-epoch", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--patience", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--threads", type=int)
    p.add_argument("--turn-negatives", type=float, metavar="SHARE",
                   help="also turn this share of the non-pointing hands about the wrist by any "
                        "angle (not the paper's; default 0)")  # fmt: skip
    p.add_argument("--d-model", type=int, default=48)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--layers", type=int, default=2, help="encoder and decoder layers each")
    p.add_argument("--ffn", type=int, default=96)
    p.add_argument("--dropout", type=float, default=0.1)
    p.add_argument("--relation-location", action="store_true",
                   help="ablation: add object locations to the relationship tokens")  # fmt: skip
    p.add_argument("--hand-shape", choices=["none", "channel", "token", "both"],
                   help="ablation: how it reads the hand (default: the model's own)")  # fmt: skip
    p.add_argument("--transformer", type=Path, metavar="CKPT",
                   help="a gated model (mmitf3-gated): take its transformer from this checkpoint "
                        "of the same model without the head, and train only the head")  # fmt: skip
    p.add_argument("--hand-shapes", type=Path, default=None,
                   help="a gated model's head learns from these real shapes (default: "
                        "$MMITF_HAND_SHAPES or ../shared/data/hand_shapes)")  # fmt: skip
    p.add_argument("--leave-out", nargs="*", default=[], metavar="RECORDER",
                   help="recorders the head does not learn from (a fold's head)")  # fmt: skip
    p.add_argument("--head-steps", type=int, help="the head's training steps (default 6000)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("export", help="export checkpoints to ONNX with parity checks and manifest")
    p.add_argument("checkpoints", type=Path, nargs="+", help="checkpoints from `mmitf train`")
    p.add_argument("--out", type=Path, default=Path("weights"))
    p.add_argument("--default", choices=MODEL_NAMES, help="the model of requests that name none")
    p.add_argument("--only", action="store_true",
                   help="keep only these models in the folder (delete the others)")  # fmt: skip
    p.set_defaults(func=cmd_export)


def _default_hand_shapes() -> Path:
    return Path(os.environ.get("MMITF_HAND_SHAPES", SHARED_DATA / "hand_shapes"))


def _add_sim_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenes", type=int, default=30, help="number of scenes (default 30)")
    p.add_argument("--frames", type=int, default=20, help="frames per scene (default 20)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--test", type=int, default=6, help="held-out test scenes (default 6)")
    p.add_argument("--folds", type=int, default=8, help="cross-validation folds (default 8)")
    p.add_argument("--extra-train-scenes", type=int, default=0,
                   help="more scenes, for training only (default 0)")  # fmt: skip
    p.add_argument(
        "--real-shapes",
        type=float,
        default=0.25,
        help="share of hands given a real MediaPipe hand configuration (default 0.25; 0: off)",
    )
    p.add_argument(
        "--hard-negatives",
        type=float,
        default=0.5,
        help="share of non-pointing hands held up, reaching or grasping instead of resting "
        "(default 0.5)",
    )
    p.add_argument(
        "--raised",
        type=float,
        default=1.0,
        help="weight of the hard negatives raised before the camera (fists, palms shown to it); "
        "0 draws the first models' data (generator 2). Default 1",
    )
    p.add_argument(
        "--hand-shapes",
        type=Path,
        default=None,
        help="folder of keypoint.csv (default: $MMITF_HAND_SHAPES or ../shared/data/hand_shapes)",
    )
    p.add_argument("--shape-sources", choices=["all", "kinivi"], default="all",
                   help="real shapes of all 31 recorders (default), or of kinivi's keypoint.csv "
                        "alone, as generator 3 drew them")  # fmt: skip
    p.add_argument("--generator", type=int, choices=[3, 4, 5], default=5,
                   help="5 (default): 4 and hard negatives that pinch or hold a C between thumb "
                        "and index; 4: every recorder's shapes, cameras beside the person, bent "
                        "fingers, the index out with others; 3: the shipped transformers' data "
                        "(kinivi's shapes alone, none of those)")  # fmt: skip
    p.add_argument("--leave-out-recorders", nargs="*", default=[], metavar="RECORDER",
                   help="draw no real shape of these recorders (a fold's data)")  # fmt: skip


def sim_config(args: argparse.Namespace) -> SimConfig:
    """The simulator's config ``mmitf data`` (and ``synth``) draws with."""
    from dataclasses import replace

    from model_export.synth import SimConfig

    cfg = SimConfig(
        n_scenes=args.scenes,
        frames_per_scene=args.frames,
        seed=args.seed,
        n_test=args.test,
        n_folds=args.folds,
        extra_train_scenes=args.extra_train_scenes,
        real_shapes=args.real_shapes,
        hard_negatives=args.hard_negatives,
        raised=args.raised,
        shape_sources=args.shape_sources,
    )
    if args.generator < 5:  # what generator 5 added, off (SimConfig.from_json's legacy values)
        cfg = replace(cfg, pinch=0.0)
    if args.generator == 3:  # ... and what generator 4 added
        cfg = replace(cfg, shape_sources="kinivi", side_cameras=0.0, bent_fingers=0.0,
                      index_out=0.0)  # fmt: skip
    return cfg


def _simulate(
    args: argparse.Namespace,
) -> tuple[SimConfig, list[SimulatedScene], list[Sample], Split]:
    from dataclasses import replace

    from model_export.shapes import HandShapes
    from model_export.synth import generate

    cfg = sim_config(args)
    shapes = None
    if cfg.real_shapes > 0:
        shapes = HandShapes.load(args.hand_shapes or _default_hand_shapes(), cfg.shape_sources)
        if args.leave_out_recorders:
            unknown = set(args.leave_out_recorders) - set(shapes.recorders)
            if unknown:
                raise SystemExit(f"--leave-out-recorders: no recorder named {sorted(unknown)}")
            kept = [r for r in shapes.recorders if r not in args.leave_out_recorders]
            cfg = replace(cfg, shape_recorders=tuple(kept))
    scenes, samples, split = generate(cfg, shapes)
    return cfg, scenes, samples, split


def cmd_data(args: argparse.Namespace) -> int:
    from model_export.dataset import save_dataset

    start = time.perf_counter()
    cfg, scenes, samples, split = _simulate(args)
    meta = {
        "generator": args.generator,  # what it drew (--generator), not the newest there is
        "config": cfg.to_json(),
        "command": args.invocation,
        "hand_shapes": str(args.hand_shapes or _default_hand_shapes())
        if args.real_shapes
        else None,
    }
    save_dataset(args.out, samples, [s.to_json() for s in scenes], split, meta)
    hands = sum(len(s.hands) for s in samples)
    print(
        f"wrote {len(samples)} base samples ({hands} hands) of {len(scenes)} scenes to {args.out} "
        f"in {time.perf_counter() - start:.1f} s; split: {len(split.test)} test scenes, "
        f"{len(split.folds)} folds of {len(split.folds[0][0])} train / "
        f"{len(split.folds[0][1])} validation scenes, {len(split.extra_train)} extra for training"
    )
    return 0


def cmd_synth(args: argparse.Namespace) -> int:
    from model_export.preview import draw_grid, pick_for_preview

    if args.real:
        from app.hands.landmarker import HandLandmarker
        from model_export.realframes import real_frame_paths, real_sample

        paths = [p for path in args.real for p in real_frame_paths(path)]
        with HandLandmarker() as detector:
            real = [real_sample(p, detector) for p in paths]
        out = draw_grid(real, args.preview, cols=min(4, len(real)), title="real frames: MediaPipe")
        print(f"drew {len(real)} real frames to {out}")
        return 0

    if args.data:
        from model_export.dataset import load_dataset, read_jsonl

        samples = load_dataset(args.data).samples
        scene_rows = read_jsonl(Path(args.data) / "scenes.jsonl")
    else:
        _, scenes, samples, _ = _simulate(args)
        scene_rows = [s.to_json() for s in scenes]
    outlines = {int(r["scene"]): r["table_outline_px"] for r in scene_rows}
    chosen = pick_for_preview(samples, args.n, seed=args.seed)
    out = draw_grid(chosen, args.preview, outlines=outlines, title="simulated frames")
    print(f"drew {len(chosen)} simulated frames to {out}")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from torch import nn

    from model_export.dataset import hand_items, load_dataset
    from model_export.model import MMITF, MMITFConfig, count_parameters
    from model_export.pointing import transformer_of
    from model_export.train import (
        QUICK,
        TrainConfig,
        calibrate,
        mmitf_logits_of,
        save_checkpoint,
        train_baseline,
        train_mmitf,
    )
    from model_export.variants import MODELS

    ds = load_dataset(args.data)
    train_ids = ds.split.train(args.fold, extra=not args.no_extra)
    val_ids = ds.split.folds[args.fold][1]
    train, val = ds.scenes(train_ids), ds.scenes(val_ids)
    cfg = QUICK if args.quick else TrainConfig()
    overrides = {k: v for k, v in {
        "epochs": args.epochs, "samples_per_epoch": args.samples_per_epoch,
        "batch_size": args.batch_size, "lr": args.lr, "seed": args.seed, "threads": args.threads,
        "patience": args.patience, "turn_negatives": args.turn_negatives,
    }.items() if v is not None}  # fmt: skip
    cfg = replace(cfg, **overrides)
    print(
        f"training {args.model} on fold {args.fold}: {len(train)} frames of {len(train_ids)} "
        f"scenes, validating on {len(val)} frames of {len(val_ids)} scenes",
        flush=True,
    )
    gated = False
    if args.model == "baseline":
        model: nn.Module
        model, history = train_baseline(train, val, cfg, progress=not args.no_progress)
    else:
        variant = dict(MODELS[args.model])  # what sets the model apart; flags add to it
        if args.relation_location:
            variant["relation_location"] = True
        if args.hand_shape:
            variant["hand_shape"] = args.hand_shape
        gated = bool(variant.pop("pointing_head", False))
        model_cfg = MMITFConfig(
            d_model=args.d_model, heads=args.heads, encoder_layers=args.layers,
            decoder_layers=args.layers, ffn=args.ffn, dropout=args.dropout, **variant,
        )  # fmt: skip
        if gated and args.transformer:
            try:
                model, history, cfg = transformer_of(args.transformer, model_cfg)
            except ValueError as exc:
                raise SystemExit(str(exc)) from None
        else:
            model, history = train_mmitf(train, val, model_cfg, cfg, progress=not args.no_progress)
        if gated:
            assert isinstance(model, MMITF)
            joined, head_record = _with_head(args, model, train)
            history.calibration = calibrate(mmitf_logits_of(joined), hand_items(val), seed=cfg.seed)
            model = joined
    extra = {
        "command": args.invocation,
        "data": str(args.data),
        "data_meta": ds.meta,
        "fold": args.fold,
        "parameters": count_parameters(model),
    }
    if gated:
        extra["pointing_head"] = head_record
    save_checkpoint(args.out, args.model, model, cfg, history, extra)
    print(f"best epoch {history.best_epoch}: validation loss {history.best_val_loss:.4f}, "
          f"accuracy {history.best_val_accuracy:.4f} ({history.seconds:.0f} s); "
          f"wrote {args.out}")  # fmt: skip
    return 0


def _with_head(
    args: argparse.Namespace, transformer: Any, train: list[Sample]
) -> tuple[Any, dict[str, Any]]:
    """``--leave-out`` and ``--head-steps`` for ``model_export.pointing.with_head``."""
    from model_export.pointing import HeadConfig, with_head
    from model_export.shapes import HandShapes

    shapes = HandShapes.load(args.hand_shapes or _default_hand_shapes())
    unknown = set(args.leave_out) - set(shapes.recorders)
    if unknown:
        raise SystemExit(f"--leave-out: no recorder named {sorted(unknown)}")
    steps = args.head_steps or (50 if args.quick else HeadConfig.steps)
    model, record = with_head(transformer, shapes, args.leave_out, train, HeadConfig(steps=steps))
    print(f"pointing head: {record['rows']} rows of {len(record['recorders'])} recorders "
          f"({record['seconds']:.0f} s)", flush=True)  # fmt: skip
    return model, record


def cmd_export(args: argparse.Namespace) -> int:
    from model_export.pack import export_checkpoints

    manifest = export_checkpoints(args.checkpoints, args.out, default=args.default,
                                  keep=not args.only)  # fmt: skip
    for name, entry in manifest["files"].items():
        checks = entry["checks"]
        print(f"{name}: sha256 {entry['sha256'][:12]}..., parity max |Δ| "
              f"{checks['parity']['max_abs_diff']:.1e}"
              + (f", padding max |Δ| {checks['padding']['max_abs_diff']:.1e}"
                 if "padding" in checks else ""))  # fmt: skip
    print(f"wrote {Path(args.out) / 'manifest.json'}")
    return 0

"""``mmitf evaluate``: the paper's evaluation of the shipped files on simulated scenes, real
hands of every recorder (out-of-recorder, by leave-recorder-out folds), real photos and the real
tabletop frames (``model_export/pack.py``, ``run_evaluation``).

It imports ``model_export`` only when it runs, so ``mmitf serve`` starts without it."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from app.inference.engine import MODEL_NAMES
from mmitf_cli.training import SHARED_DATA


def register(sub: Any) -> None:
    """Add ``evaluate`` and ``rgbd`` to the ``mmitf`` parser's subcommands."""
    r = sub.add_parser("rgbd", help="a simulated RGB-D frame as a request: keypoints and depth")
    r.add_argument("out", type=Path, help="folder to write keypoints.json, depth.png, "
                   "truth.json and preview.png to")  # fmt: skip
    r.add_argument("--scene", type=int, default=8000,
                   help="the simulated scene (default 8000: held out)")  # fmt: skip
    r.add_argument("--frame", type=int, default=0, help="its frame (default 0)")
    r.add_argument("--no-faults", action="store_true", help="the depth without its faults")
    r.set_defaults(func=cmd_rgbd)

    p = sub.add_parser("evaluate", help="the paper's evaluation on simulated and real frames")
    p.add_argument("--data", type=Path, help="the simulated dataset (mmitf generate); required "
                   "but with --depth")  # fmt: skip
    p.add_argument("--depth", action="store_true",
                   help="evaluate the depth side alone on simulated RGB-D frames (rays, pointed "
                        "places, 3D targets): OUT/depth.json")  # fmt: skip
    p.add_argument("--depth-scenes", type=int, default=60,
                   help="simulated RGB-D scenes (5 frames each) for --depth")  # fmt: skip
    p.add_argument("--weights", type=Path, default=Path("weights"))
    p.add_argument("--out", type=Path, default=Path("runs/evaluation"))
    p.add_argument("--real", type=Path, default=SHARED_DATA / "images" / "tabletop",
                   help="real tabletop frames with annotations.json")  # fmt: skip
    p.add_argument("--cv", action="store_true", help="also run the 8-fold cross-validation")
    p.add_argument("--folds-only", type=int, nargs="*", dest="folds_only",
                   help="cross-validate on these folds only")  # fmt: skip
    p.add_argument("--quick", action="store_true", help="tiny cross-validation runs, for tests")
    p.add_argument("--cv-epochs", type=int, help="epochs per fold (default: the shipped models')")
    p.add_argument("--cv-samples-per-epoch", type=int, help="samples per fold epoch")
    p.add_argument("--cv-models", nargs="+", choices=MODEL_NAMES,
                   help="cross-validate these only (default: every shipped model)")  # fmt: skip
    p.add_argument("--cv-jobs", type=int, default=1,
                   help="trainings at once, a process of one thread each (default 1)")  # fmt: skip
    p.add_argument("--update-manifest", action="store_true",
                   help="write the figures into the weights' manifest.json")  # fmt: skip
    p.add_argument("--hand-shapes", type=Path, default=SHARED_DATA / "hand_shapes",
                   help="real hand shapes of every recorder, scored out-of-recorder")  # fmt: skip
    p.add_argument("--photos", type=Path, default=SHARED_DATA / "images" / "hands",
                   help="real photos of hands with labels.csv")  # fmt: skip
    p.add_argument("--recorder-folds", type=int, metavar="K",
                   help="leave-recorder-out: K folds of the real shapes' recorders, the model "
                        "(--fold-models, default the served one) learnt again without each fold "
                        "and scored on it")  # fmt: skip
    p.add_argument("--fold-models", nargs="+", choices=MODEL_NAMES,
                   help="the models of --recorder-folds (default: the served one)")  # fmt: skip
    p.add_argument("--fold-temperature", action="store_true",
                   help="fit each --fold-models model's temperature on its folds' answers "
                        "(out-of-recorder real hands); --update-manifest writes it")  # fmt: skip
    p.add_argument("--shape-every", type=int, default=1, metavar="N",
                   help="score every N-th real-shape row only (default 1: all)")  # fmt: skip
    p.add_argument("--reliability", type=Path,
                   help="the reliability diagram's PNG (default: OUT/reliability.png)")  # fmt: skip
    p.set_defaults(func=cmd_evaluate)


def cmd_evaluate(args: argparse.Namespace) -> int:
    if args.depth:
        return _depth(args)
    if args.data is None:
        raise SystemExit("mmitf evaluate: --data is required (but with --depth)")
    from model_export.pack import run_evaluation

    report = run_evaluation(
        data=args.data,
        weights=args.weights,
        out=args.out,
        real=args.real,
        cv=args.cv,
        folds=args.folds_only,
        quick=args.quick,
        update_manifest=args.update_manifest,
        cv_epochs=args.cv_epochs,
        cv_samples_per_epoch=args.cv_samples_per_epoch,
        hand_shapes=args.hand_shapes,
        photos=args.photos,
        reliability_png=args.reliability,
        cv_jobs=args.cv_jobs,
        cv_models=args.cv_models,
        recorder_folds=args.recorder_folds,
        fold_models=args.fold_models,
        fold_temperature=args.fold_temperature,
        shape_every=args.shape_every,
    )
    print(report["markdown"])
    print(f"wrote {Path(args.out) / 'evaluation.json'} and {Path(args.out) / 'evaluation.md'}")
    return 0


def _depth(args: argparse.Namespace) -> int:
    import json

    from model_export.evaluate_depth import evaluate_depth, table

    report = evaluate_depth(args.weights, n_scenes=args.depth_scenes)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "depth.json").write_text(json.dumps(report, indent=1))
    print(table(report))
    print(f"wrote {args.out / 'depth.json'}")
    return 0


def cmd_rgbd(args: argparse.Namespace) -> int:
    """Write one simulated RGB-D frame as ``POST /predict``'s multipart parts (``keypoints``,
    ``depth``), what is true of it, and a preview: the depth coloured, the hands drawn."""
    import json

    import cv2
    import numpy as np

    from model_export.rgbd import as_request, frame_of

    fr = frame_of(args.scene, args.frame, faults=not args.no_faults)
    request, png, truth = as_request(fr)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "keypoints.json").write_text(json.dumps(request) + "\n")
    (args.out / "depth.png").write_bytes(png)
    (args.out / "truth.json").write_text(json.dumps(truth, indent=1) + "\n")
    depth = fr.depth
    valid = depth > 0
    lo, hi = np.percentile(depth[valid], [1, 99]) if valid.any() else (0.0, 1.0)
    scaled = np.clip((depth - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
    preview = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)
    preview[~valid] = 0
    for o in fr.sample.objects:
        x0, y0, x1, y1 = (round(v) for v in o.box)
        cv2.rectangle(preview, (x0, y0), (x1, y1), (255, 255, 255), 1)
    for h in fr.sample.hands:
        for u, v in h.landmarks:
            cv2.circle(preview, (round(u), round(v)), 2, (255, 255, 255), -1)
    cv2.imwrite(str(args.out / "preview.png"), preview)
    pointing = sum(h.target is not None for h in fr.sample.hands)
    print(f"scene {args.scene} frame {args.frame}: {fr.sample.width} x {fr.sample.height}, "
          f"{len(fr.sample.hands)} hand(s), {pointing} pointing, {len(fr.sample.objects)} objects, "
          f"seen {fr.viewpoint} the table; wrote {args.out}/keypoints.json, depth.png, "
          "truth.json, preview.png")  # fmt: skip
    return 0

"""The pointing head alone on the leave-recorder-out folds: how ``docs/model.md`` chose its recipe.

    python scripts/head_folds.py [--data data/synth] [--config '{"hidden": 128}']
        [--pointing-share 0.6] [--posed-pointing point_flexed point] [--end-on-deg 30]

For each of the 5 folds of ``mmitf evaluate --recorder-folds 5`` a head is trained
(``model_export.pointing.train_pointing_head``, ``HeadConfig`` with ``--config``'s fields
changed; the posed hands' mix changed by the other flags) without the fold's recorders, and
reads their rows that show their class: a row is right when P(pointing) > 0.5 says what its
label says. Not the gated answer of ``mmitf evaluate`` (which also weighs the transformer's
ranking), but within a few hands of it, and a run takes 1 to 2 minutes instead of a whole
evaluation. Also scored: the simulator's pinches and Cs (``model_export.pinchcases``' kinds)
seen from behind the hand and from any side, 300 of each per fold. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from model_export import pointing  # noqa: E402
from model_export.dataset import load_dataset  # noqa: E402
from model_export.folds import folds_of  # noqa: E402
from model_export.hand import chiral, sample_pose, seen_from, skeleton  # noqa: E402
from model_export.pinchcases import PINCH_KINDS, behind  # noqa: E402
from model_export.shapes import HandShapes  # noqa: E402


def pinches(kind: str, view: str, fold: int, n: int = 300) -> np.ndarray:
    rng = np.random.default_rng([fold, 99, PINCH_KINDS.index(kind)])
    out = []
    while len(out) < n:
        world = chiral(skeleton(sample_pose(kind, rng)), "Right" if rng.random() < 0.5 else "Left")
        px, d = seen_from(world, rng)
        if view == "any" or behind(d):
            out.append(px)
    return np.array(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=ROOT / "data/synth")
    p.add_argument("--hand-shapes", type=Path, default=ROOT.parent / "shared/data/hand_shapes")
    p.add_argument("--config", default="{}", help="HeadConfig fields to change, as JSON")
    p.add_argument("--pointing-share", type=float, help="of the posed hands (POSED_POINTING_SHARE)")
    p.add_argument("--posed-pointing", nargs="+", help="their pointing kinds (POSED_POINTING)")
    p.add_argument("--posed-not-pointing", nargs="+", help="the others (POSED_NOT_POINTING)")
    p.add_argument("--end-on-deg", type=float, help="END_ON_DEG")
    args = p.parse_args()
    if args.pointing_share is not None:
        pointing.POSED_POINTING_SHARE = args.pointing_share
    if args.posed_pointing:
        pointing.POSED_POINTING = tuple(args.posed_pointing)
    if args.posed_not_pointing:
        pointing.POSED_NOT_POINTING = tuple(args.posed_not_pointing)
    if args.end_on_deg is not None:
        pointing.END_ON_DEG = args.end_on_deg
    cfg = replace(pointing.HeadConfig(), **json.loads(args.config))
    shapes = HandShapes.load(args.hand_shapes)
    ds = load_dataset(args.data)
    train = ds.scenes(ds.split.train(0))
    counts: dict[str, list[int]] = {}
    recorders: dict[str, list[int]] = {}

    def count(table: dict[str, list[int]], key: str, right: np.ndarray) -> None:
        cell = table.setdefault(key, [0, 0])
        cell[0] += int(right.sum())
        cell[1] += int(right.size)

    start = time.perf_counter()
    for k, fold in enumerate(folds_of(shapes, 5)):
        kept = [r for r in shapes.recorders if r not in fold]
        head, _ = pointing.train_pointing_head(shapes, kept, cfg,
                                               pointing.sim_hands(train, shapes, fold))  # fmt: skip
        rows = np.flatnonzero(np.isin(shapes.recorder, list(fold)) & shapes.shows_class)
        lm = shapes.rows[rows]
        p_point = pointing.head_pointing(head, lm)
        right = np.where(shapes.pointing[rows], p_point > 0.5, p_point < 0.5)
        reach = np.linalg.norm(lm[:, 8] - lm[:, 0], axis=1)
        palm = np.linalg.norm(lm[:, 9] - lm[:, 0], axis=1)
        family = np.where(shapes.pointing[rows], "point", shapes.family[rows])
        for fam in np.unique(family):
            count(counts, str(fam), right[family == fam])
        count(counts, "not_pointing", right[~shapes.pointing[rows]])
        count(counts, "foreshortened", right[shapes.pointing[rows] & (reach < palm)])
        points = shapes.pointing[rows]
        for rec in np.unique(shapes.recorder[rows]):
            for label, sel in (("pointing", points), ("not", ~points)):
                mask = (shapes.recorder[rows] == rec) & sel
                if mask.any():
                    count(recorders, f"{rec}:{label}", right[mask])
        for kind in PINCH_KINDS:
            for view in ("behind", "any"):
                p_pinch = pointing.head_pointing(head, pinches(kind, view, k))
                count(counts, f"{kind}_{view}", p_pinch < 0.5)
    rates = {k: round(a / n, 4) for k, (a, n) in counts.items()}
    worst = sorted(recorders.items(), key=lambda kv: kv[1][0] / kv[1][1])[:3]
    print(json.dumps({"config": cfg.to_dict(), "pointing_share": pointing.POSED_POINTING_SHARE,
                      "posed_pointing": pointing.POSED_POINTING, "rates": rates,
                      "worst_recorders": {k: round(a / n, 4) for k, (a, n) in worst},
                      "seconds": round(time.perf_counter() - start)}))  # fmt: skip


if __name__ == "__main__":
    main()

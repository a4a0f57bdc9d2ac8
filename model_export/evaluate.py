"""The paper's evaluation protocol, on simulated scenes and on the real tabletop frames.

Every hand is one decision: which object it points at, or none (the non-object token). With ŷ the
top-scoring token and y the truth:

- accuracy  = share of hands with ŷ = y (resting hands count: their y is "none");
- precision = of the hands where the model names an object (ŷ ≠ none), the share where it is y;
- recall    = of the pointing hands (y ≠ none), the share where ŷ = y;
- F1        = 2 · precision · recall / (precision + recall);
- top-2     = share of hands whose y is among the two best-scoring tokens.

Cross-validation (``cross_validate``): per fold, train on its 21 scenes with early stopping on its
3 validation scenes, then score the 6 held-out test scenes; the table gives mean ± std over the 8
folds.

The patch confusion matrix cuts each image into ``cols`` x ``rows`` equal patches, maps the true
and the predicted object's centroid to its patch (x · cols // width, y · rows // height), adds a
class for "no object", drops the patches no hand falls in (neither truly nor predicted), and
normalises each row.
"""

from __future__ import annotations

import textwrap
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from model_export.dataset import HandItems, Sample, hand_items
from model_export.recorders import FAMILIES

Scores = list[npt.NDArray[np.floating[Any]]]
Scorer = Callable[[HandItems], Scores]

METRICS = ("accuracy", "precision", "recall", "f1", "top2")
BREAKDOWN_TAGS = (
    "pointing", "resting", "hard_negative", "finger_on_object", "aligned", "aligned_front",
    "aligned_behind", "bimanual", "two_hands", "one_object", "many_objects", "real_shape",
    "outlier", "spurious_object",
)  # fmt: skip
OBJECT_BUCKETS = ((1, 1), (2, 5), (6, 9), (10, 12))


def decide(
    scores: Sequence[npt.NDArray[np.floating[Any]]], num_objects: npt.ArrayLike
) -> npt.NDArray[Any]:
    """Top token per hand, -1 where it is the non-object token."""
    n = np.asarray(num_objects)
    top = np.array([int(np.argmax(s)) for s in scores], dtype=np.int64)
    return np.where(top == n, -1, top)


def metrics(scores: Scores, items: HandItems) -> dict[str, float]:
    if len(items) == 0:
        return {**dict.fromkeys(METRICS, float("nan")), "n": 0}
    pred = decide(scores, items.num_objects)
    truth = items.target
    correct = pred == truth
    named = pred >= 0
    pointing = truth >= 0
    tp = float(np.sum(correct & pointing))
    precision = tp / named.sum() if named.any() else float("nan")
    recall = tp / pointing.sum() if pointing.any() else float("nan")
    f1 = (
        2 * precision * recall / (precision + recall)
        if np.isfinite(precision) and np.isfinite(recall) and precision + recall > 0
        else float("nan")
    )
    labels = items.label_index()
    top2 = np.mean([int(y) in np.argsort(-s)[:2] for s, y in zip(scores, labels, strict=True)])
    return {
        "accuracy": float(np.mean(correct)),
        "precision": float(precision),
        "recall": float(recall),
        "f1": float(f1),
        "top2": float(top2),
        "n": len(items),
    }


def breakdown(samples: Sequence[Sample], scores: Scores) -> dict[str, dict[str, float]]:
    """Metrics per hard-case tag and per number of objects."""
    items = hand_items(samples)
    tags = [samples[s].hands[h].tags for s, h in zip(items.sample, items.hand, strict=True)]
    groups: dict[str, npt.NDArray[Any]] = {}
    for tag in BREAKDOWN_TAGS:
        groups[tag] = np.array([tag in t for t in tags], dtype=bool)
    for lo, hi in OBJECT_BUCKETS:
        groups[f"objects {lo}-{hi}" if lo != hi else f"objects {lo}"] = (
            items.num_objects >= lo
        ) & (items.num_objects <= hi)
    out = {}
    for name, sel in groups.items():
        idx = np.flatnonzero(sel)
        out[name] = metrics([scores[i] for i in idx], items.take(idx))
    return out


@dataclass(frozen=True)
class PatchConfusion:
    classes: list[str]  # "r{row}c{col}" per kept patch, then "none"
    counts: npt.NDArray[Any]  # (C, C) true x predicted
    matrix: npt.NDArray[Any]  # rows normalised

    def to_json(self) -> dict[str, Any]:
        return {
            "classes": self.classes,
            "counts": self.counts.astype(int).tolist(),
            "matrix": np.round(self.matrix, 4).tolist(),
        }


def patch_confusion(
    scores: Scores, items: HandItems, cols: int = 4, rows: int = 4
) -> PatchConfusion:
    pred = decide(scores, items.num_objects)
    n_patches = cols * rows
    none = n_patches

    def patch(b: int, obj: int) -> int:
        if obj < 0:
            return none
        x, y = items.centroids[b, obj]
        w, h = items.image_size[b]
        c = min(int(x * cols // w), cols - 1)
        r = min(int(y * rows // h), rows - 1)
        return r * cols + c

    counts = np.zeros((n_patches + 1, n_patches + 1))
    for b in range(len(items)):
        counts[patch(b, int(items.target[b])), patch(b, int(pred[b]))] += 1
    keep = np.flatnonzero((counts.sum(0) + counts.sum(1)) > 0)
    counts = counts[np.ix_(keep, keep)]
    sums = counts.sum(1, keepdims=True)
    matrix = np.divide(counts, sums, out=np.zeros_like(counts), where=sums > 0)
    names = [f"r{k // cols}c{k % cols}" for k in range(n_patches)] + ["none"]
    return PatchConfusion(classes=[names[k] for k in keep], counts=counts, matrix=matrix)


def draw_confusion(conf: PatchConfusion, path: Any, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    size = max(4.0, 0.42 * len(conf.classes))
    fig, ax = plt.subplots(figsize=(size + 1.2, size))
    im = ax.imshow(conf.matrix, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(len(conf.classes)), conf.classes, rotation=90, fontsize=7)
    ax.set_yticks(range(len(conf.classes)), conf.classes, fontsize=7)
    ax.set_xlabel("predicted patch")
    ax.set_ylabel("true patch")
    for i in range(len(conf.classes)):
        for j in range(len(conf.classes)):
            v = conf.matrix[i, j]
            if v >= 0.005:
                ax.text(j, i, f"{v:.2f}"[1:] if v < 1 else "1", ha="center", va="center",
                        fontsize=5.5, color="white" if v > 0.6 else "black")  # fmt: skip
    ax.set_title(textwrap.fill(title, 48), fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def mean_std(runs: Sequence[dict[str, float]]) -> dict[str, dict[str, float]]:
    return {
        k: {
            "mean": float(np.mean([r[k] for r in runs])),
            "std": float(np.std([r[k] for r in runs])),
        }
        for k in METRICS
    }


# --------------------------------------------------------------------------- scorers


def torch_mmitf_scorer(model: Any) -> Scorer:
    from model_export.train import mmitf_scores

    def score(items: HandItems) -> Scores:
        return list(mmitf_scores(model, items))

    return score


def torch_baseline_scorer(mlp: Any) -> Scorer:
    from app.baseline import baseline_scores
    from model_export.train import baseline_pointing

    def score(items: HandItems) -> Scores:
        p = baseline_pointing(mlp, items)
        return [
            baseline_scores(
                items.landmarks[i], items.centroids[i, : items.num_objects[i]], float(p[i])
            )
            for i in range(len(items))
        ]

    return score


GEOMETRY_LINES = {"geometry": 0, "geometry_pip": 1, "geometry_mcp": 2}  # column of ``angles``


def geometry_scorer(line: int = 0) -> Scorer:
    """A geometry rule: the object at the smallest angle θ to a line of the index finger (the
    ``angles`` feature's column ``line``: 0 DIP -> TIP, the paper's relation; 1 PIP -> TIP; 2
    MCP -> TIP), no learning. It always names an object: it has no "not pointing"."""
    from app.features import finger_angles

    def score(items: HandItems) -> Scores:
        out: Scores = []
        for i in range(len(items)):
            n = int(items.num_objects[i])
            s = np.full(n + 1, -10.0)  # the non-object token never wins
            if n:
                s[:n] = -finger_angles(items.landmarks[i], items.centroids[i, :n])[:, line]
            out.append(s)
        return out

    return score


def feature_scale(items: HandItems) -> dict[str, dict[str, float]]:
    """How large a hand is in ``pose`` (landmarks over the image size): the largest
    wrist-to-landmark distance and the DIP -> TIP length, 10th / 50th / 90th percentile."""
    pose = items.landmarks / items.image_size[:, None, :]
    extent = np.linalg.norm(pose - pose[:, :1], axis=-1).max(axis=1)
    dip_tip = np.linalg.norm(pose[:, 8] - pose[:, 7], axis=-1)
    out = {}
    for name, v in (("hand_extent", extent), ("dip_tip", dip_tip)):
        p10, p50, p90 = (float(x) for x in np.percentile(v, [10, 50, 90]))
        out[name] = {"p10": round(p10, 4), "p50": round(p50, 4), "p90": round(p90, 4)}
    return out


def onnx_scorer(kind: str, path: Any, threads: int = 1, *, logits: bool = False) -> Scorer:
    """Score with a shipped ONNX file through the serving engine (what the service runs);
    ``logits``: the logits the service's probabilities come from
    (``app/inference/calibration.py``), not
    the scores."""
    from app.inference.calibration import baseline_logits
    from app.inference.engine import BaselineEngine, MMITFEngine
    from model_export.augment import make_batch

    if kind == "baseline":
        engine_b = BaselineEngine(path, threads=threads)

        def score_b(items: HandItems) -> Scores:
            cents = [items.centroids[i, : items.num_objects[i]] for i in range(len(items))]
            scores = engine_b.scores(items.landmarks, cents)
            return [baseline_logits(s) for s in scores] if logits else list(scores)

        return score_b
    engine = MMITFEngine(path, threads=threads)

    def score(items: HandItems) -> Scores:
        out: Scores = []
        for start in range(0, len(items), 256):
            idx = np.arange(start, min(start + 256, len(items)))
            batch = make_batch(items, idx, np.zeros_like(idx), None)
            s = engine.run(batch.features)[1 if logits else 0]
            out.extend(s[r, : items.num_objects[i] + 1].copy() for r, i in enumerate(idx))
        return out

    return score


# --------------------------------------------------------------------------- protocol


def _cv_run(dataset: Any, kind: str, fold: int, model_cfg: Any, train_cfg: Any) -> dict[str, Any]:
    """Train ``kind`` on one fold and score the held-out test scenes (one cross-validation run;
    a worker process runs it when ``cross_validate`` has several jobs)."""
    from model_export.train import train_baseline, train_mmitf

    test_items = hand_items(dataset.scenes(dataset.split.test))
    train_ids, val_ids = dataset.split.train(fold), dataset.split.folds[fold][1]
    train, val = dataset.scenes(train_ids), dataset.scenes(val_ids)
    if kind == "baseline":
        mlp, history = train_baseline(train, val, train_cfg, progress=False)
        scorer = torch_baseline_scorer(mlp)
    else:
        model, history = train_mmitf(train, val, model_cfg, train_cfg, progress=False)
        scorer = torch_mmitf_scorer(model)
    m: dict[str, Any] = dict(metrics(scorer(test_items), test_items))
    m.update(kind=kind, fold=fold, best_epoch=history.best_epoch,
             val_accuracy=history.best_val_accuracy, seconds=round(history.seconds, 1))  # fmt: skip
    return m


def cross_validate(
    dataset: Any,
    kinds: Sequence[str],
    model_cfgs: dict[str, Any],
    train_cfg: Any,
    *,
    folds: Sequence[int] | None = None,
    progress: bool = True,
    jobs: int = 1,
) -> dict[str, Any]:
    """Train every kind on every fold, score the held-out test scenes; per fold and mean ± std.

    ``jobs`` > 1 runs that many trainings at once, each in its own process on one thread (on
    small models two single-threaded trainings get more done than one on two threads)."""
    from dataclasses import replace

    chosen = list(range(len(dataset.split.folds))) if folds is None else list(folds)
    runs = [(kind, k) for kind in kinds for k in chosen]
    results: dict[tuple[str, int], dict[str, Any]] = {}

    def report(m: dict[str, Any]) -> None:
        results[(m["kind"], m["fold"])] = m
        if progress:
            print(f"{m['kind']} fold {m['fold']}: test accuracy {m['accuracy']:.3f}, top-2 "
                  f"{m['top2']:.3f} ({m['seconds']:.0f} s)", flush=True)  # fmt: skip

    if jobs <= 1:
        for kind, k in runs:
            report(_cv_run(dataset, kind, k, model_cfgs.get(kind), train_cfg))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        single = replace(train_cfg, threads=1)
        context = multiprocessing.get_context("spawn")  # no torch threads inherited by a fork
        with ProcessPoolExecutor(max_workers=jobs, mp_context=context) as pool:
            futures = [pool.submit(_cv_run, dataset, kind, k, model_cfgs.get(kind), single)
                       for kind, k in runs]  # fmt: skip
            for future in futures:
                report(future.result())
    out: dict[str, Any] = {}
    for kind in kinds:
        folds_of = [results[(kind, k)] for k in chosen]
        out[kind] = {"folds": folds_of, "mean_std": mean_std(folds_of)}
    return out


def real_frame_check(scorers: dict[str, Scorer], folder: Any) -> dict[str, Any]:
    """Each model's answer for every hand MediaPipe finds on the real tabletop frames."""
    from app.hands.landmarker import HandLandmarker
    from model_export.realframes import real_frame_paths, real_sample

    with HandLandmarker() as detector:
        samples = [real_sample(p, detector) for p in real_frame_paths(folder)]
    items = hand_items(samples)
    result: dict[str, Any] = {"frames": []}
    answers = {kind: decide(scorer(items), items.num_objects) for kind, scorer in scorers.items()}
    all_ok = dict.fromkeys(scorers, True)
    for r in range(len(items)):
        s = samples[items.sample[r]]
        truth = int(items.target[r])
        row: dict[str, Any] = {
            "frame": s.id,
            "hand": int(items.hand[r]),
            "handedness": s.hands[items.hand[r]].handedness,
            "truth": s.objects[truth].label if truth >= 0 else None,
        }
        for kind, pred in answers.items():
            p = int(pred[r])
            row[kind] = s.objects[p].label if p >= 0 else None
            row[f"{kind}_ok"] = p == truth
            all_ok[kind] &= p == truth
        result["frames"].append(row)
    result["all_correct"] = all_ok
    return result


# --------------------------------------------------------------------------- real-hand checks


def answers_right(
    scorers: dict[str, Scorer], samples: Sequence[Sample]
) -> tuple[HandItems, list[list[str]], dict[str, npt.NDArray[np.bool_]]]:
    """Every hand of ``samples`` scored once by each scorer: the hands, their tags, and per
    scorer whether each hand got its true answer (the target, or "not pointing")."""
    items = hand_items(samples)
    tags = [samples[s].hands[h].tags for s, h in zip(items.sample, items.hand, strict=True)]
    right = {kind: decide(scorer(items), items.num_objects) == items.target
             for kind, scorer in scorers.items()}  # fmt: skip
    return items, tags, right


# groups of the real-shape cases (``realchecks.shape_cases``' tags); a hand is in a group when it
# has any of the group's tags
SHAPE_GROUPS: dict[str, tuple[str, ...]] = {
    "not_pointing": ("resting",),
    "pointing": ("pointing",),
    "index_with_others": ("index_with_others",),
    "towards_camera": ("towards_camera",),
    "foreshortened": ("pointing+foreshortened",),
    # rows that do not show their class's shape (HandShapes.shows_class), in no other group:
    # pointing rows whose index finger does not reach out, not-pointing rows of the index alone
    "unclean_pointing": ("unclean_pointing",),
    "unclean_not_pointing": ("unclean_resting",),
    **{f"line_{line}": (f"line_{line}",) for line in ("dip", "pip", "mcp", "wrist", "off")},
    **{f"points_{d}": (f"points_{d}",) for d in ("down", "left", "right")},
    **{f"family_{f}": (f"family_{f}",) for f in FAMILIES},
}
PHOTO_GROUPS = {"not_pointing": ("not_pointing",), "index_up": ("index_up",),
                "not_pointing_dip": ("not_pointing+line_dip",),
                "not_pointing_mcp": ("not_pointing+line_mcp",)}  # fmt: skip


def _recorder_of(tags: Sequence[str]) -> str:
    return next(t for t in tags if t.startswith("recorder:"))[len("recorder:") :]


def recorder_table(
    tags: Sequence[Sequence[str]], right: npt.NDArray[np.bool_], keep: npt.NDArray[np.bool_]
) -> list[dict[str, Any]]:
    """Per recorder of the kept hands: the pointing and the not-pointing hands' rates of the
    right answer, the worst recorder first (by the lower of its two rates)."""
    by: dict[str, dict[str, list[bool]]] = {}
    for ts, ok, k in zip(tags, right, keep, strict=True):
        if k and "unclean" not in ts:
            cell = by.setdefault(_recorder_of(ts), {"pointing": [], "not_pointing": []})
            cell["pointing" if "pointing" in ts else "not_pointing"].append(bool(ok))
    rows = []
    for name, cells in by.items():
        row: dict[str, Any] = {"recorder": name}
        for group, oks in cells.items():
            row[group] = ({"correct": int(sum(oks)), "n": len(oks),
                           "rate": round(sum(oks) / len(oks), 4)} if oks else None)  # fmt: skip
        rows.append(row)

    def worst(row: dict[str, Any]) -> float:
        return float(min(row[g]["rate"] for g in ("pointing", "not_pointing") if row[g]))

    return sorted(rows, key=lambda r: (worst(r), r["recorder"]))


def _rates(
    tags: Sequence[Sequence[str]], right: npt.NDArray[np.bool_], keep: npt.NDArray[np.bool_],
    groups: Mapping[str, Sequence[str]],
) -> dict[str, dict[str, float]]:  # fmt: skip
    out = {}
    for name, wanted in groups.items():
        sel = keep & np.array([_has(ts, wanted) for ts in tags], dtype=bool)
        n, k = int(sel.sum()), int(right[sel].sum())
        out[name] = {"correct": k, "n": n, "rate": round(k / n, 4) if n else float("nan")}
    return out


def _has(tags: Sequence[str], wanted: Sequence[str]) -> bool:
    """Whether ``tags`` hold one of ``wanted``; a wanted "a+b" needs both."""
    return any(all(part in tags for part in w.split("+")) for w in wanted)


def real_shape_check(
    scorers: dict[str, Scorer],
    cases: Sequence[Sample],
    trained_on: Mapping[str, Sequence[str]] | None = None,
) -> dict[str, Any]:
    """Real shapes of every recorder in frames (``realchecks.shape_cases(..., unclean=True)``),
    each scorer scored on the recorders it did not learn from (``trained_on``: scorer ->
    recorders; none for a rule): per group, and per recorder worst first."""
    _, tags, right = answers_right(scorers, cases)
    recorders = np.array([_recorder_of(ts) for ts in tags])
    out: dict[str, Any] = {"cases": len(cases), "out_of_recorder": {}, "rates": {},
                           "recorders": {}}  # fmt: skip
    for kind, ok in right.items():
        seen = set((trained_on or {}).get(kind, ()))
        keep = ~np.isin(recorders, sorted(seen))
        out["out_of_recorder"][kind] = sorted(set(recorders[keep].tolist()))
        out["rates"][kind] = _rates(tags, ok, keep, SHAPE_GROUPS)
        out["recorders"][kind] = recorder_table(tags, ok, keep)
    return out


def recorder_fold_check(
    fold_scorers: Sequence[tuple[Sequence[str], Scorer]], cases: Sequence[Sample]
) -> dict[str, Any]:
    """Leave-recorder-out: each fold's scorer (trained without the fold's recorders) scored on
    the cases of those recorders; the folds' answers pooled, per group and per recorder."""
    items = hand_items(cases)
    tags = [cases[s].hands[h].tags for s, h in zip(items.sample, items.hand, strict=True)]
    recorders = np.array([_recorder_of(ts) for ts in tags])
    fold = np.full(len(items), -1)
    for k, (held_out, _) in enumerate(fold_scorers):
        fold[np.isin(recorders, list(held_out))] = k
    if (fold < 0).any():
        raise ValueError(f"cases of recorders in no fold: {sorted(set(recorders[fold < 0]))}")
    scores: Scores = [np.zeros(0)] * len(items)
    for k, (_, scorer) in enumerate(fold_scorers):
        idx = np.flatnonzero(fold == k)
        for i, sc in zip(idx, scorer(items.take(idx)), strict=True):
            scores[i] = sc
    answered = decide(scores, items.num_objects)
    right = answered == items.target
    keep = np.ones(len(items), dtype=bool)
    missed = (
        ~right
        & (items.target < items.num_objects)
        & np.array(["pointing" in ts and "unclean" not in ts for ts in tags], dtype=bool)
    )  # a clean pointing hand answered wrong: "not pointing", or another object
    return {
        "folds": [sorted(r) for r, _ in fold_scorers],
        "cases": len(cases),
        "pointing_misses": {
            "not_pointing": int((missed & (answered < 0)).sum()),
            "another_object": int((missed & (answered >= 0)).sum()),
        },
        "rates": _rates(tags, right, keep, SHAPE_GROUPS),
        "recorders": recorder_table(tags, right, keep),
        "items": items,
        "scores": scores,
    }


def photo_check(scorers: dict[str, Scorer], folder: Any) -> dict[str, Any]:
    """MediaPipe on the real photos of hands, objects laid around each hand on its DIP -> TIP and
    on its MCP -> TIP line (``model_export/realchecks.py``). ``not_pointing`` hands should answer
    "not pointing", ``index_up`` hands the object on their finger's line."""
    from app.hands.landmarker import HandLandmarker
    from model_export.realchecks import photo_cases

    with HandLandmarker() as detector:
        cases, photos = photo_cases(folder, detector)
    answered = answers_right(scorers, cases)
    items, tags, right = answered
    # which not_pointing hands each scorer took for pointing, in how many of their layouts
    misses: dict[str, dict[str, int]] = {}
    for kind, ok in right.items():
        wrong = [cases[items.sample[i]].id.rsplit("-", 1)[0] for i in np.flatnonzero(~ok)
                 if "not_pointing" in tags[i]]  # fmt: skip
        misses[kind] = dict(sorted(Counter(wrong).items()))
    keep = np.ones(len(items), dtype=bool)
    rates = {kind: _rates(tags, ok, keep, PHOTO_GROUPS) for kind, ok in right.items()}
    return {"cases": len(cases), "photos": photos, "misses": misses, "rates": rates}


def calibration_check(
    logit_scorer: Scorer, score_scorer: Scorer, items: HandItems, temperature: float
) -> dict[str, Any]:
    """Expected calibration error on ``items``: of the raw top score (what a controller had to
    threshold before), of the softmax at T = 1, and of the calibrated probabilities."""
    from app.inference.calibration import probabilities
    from model_export.calibrate import reliability, top_confidence

    labels = items.label_index()
    logits = logit_scorer(items)
    raw = top_confidence(score_scorer(items), labels)
    t1 = top_confidence([probabilities(z, 1.0) for z in logits], labels)
    cal = top_confidence([probabilities(z, temperature) for z in logits], labels)
    return {
        "temperature": temperature,
        "top_score": reliability(*raw).to_json(),
        "softmax_t1": reliability(*t1).to_json(),
        "calibrated": reliability(*cal).to_json(),
    }

"""Temperature scaling (Guo et al., "On Calibration of Modern Neural Networks", ICML 2017): one
temperature per model, fitted on the validation scenes, so that the service's probabilities
(``app/inference/calibration.py``: a softmax of each hand's token logits over the temperature) mean
what
they say.

- :func:`calibration_set`: the validation scenes' hands, each as it is and in
  ``VARIANTS_PER_HAND`` augmented variants (the paper's augmentation, seeded): the three scenes
  of a fold hold only about a hundred hands, too few for a steady fit on their own;
- :func:`fit_temperature`: the temperature that minimises the negative log-likelihood of the true
  token (the target, or the non-object token), over 1/T by golden-section search (the likelihood
  is convex in 1/T);
- :func:`reliability`: the expected calibration error (ECE) of the top token over equal-width
  confidence bins, and the bins themselves for a reliability diagram
  (:func:`draw_reliability`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from app.inference.calibration import probabilities
from model_export.dataset import HandItems

FloatArray = npt.NDArray[np.float64]
Logits = list[npt.NDArray[np.floating[Any]]]  # per hand: its objects' logits, then the non-object's

VARIANTS_PER_HAND = 16
BINS = 10
T_RANGE = (0.05, 20.0)


@dataclass(frozen=True)
class CalibrationSet:
    """Hands to fit a temperature on: each row's feature inputs and its true token."""

    items: HandItems  # rows repeated, one per variant
    variants: npt.NDArray[np.int64]  # augmentation variant of each row; -1: as it is
    seed: int


def calibration_set(
    items: HandItems, *, variants: int = VARIANTS_PER_HAND, seed: int = 0
) -> CalibrationSet:
    """Every hand of ``items`` as it is, then in ``variants`` random augmentation variants."""
    from model_export.augment import VARIANTS

    rng = np.random.default_rng([seed, 7])
    rows = np.repeat(np.arange(len(items)), variants + 1)
    var = rng.integers(0, VARIANTS, size=rows.shape)
    var[:: variants + 1] = -1  # the first copy of each hand is the base sample
    return CalibrationSet(items=items.take(rows), variants=var, seed=seed)


def set_features(cs: CalibrationSet, start: int, stop: int) -> Any:
    """The feature batch of rows [start, stop): augmented where a variant is set."""
    from model_export.augment import make_batch

    idx = np.arange(start, stop)
    var = cs.variants[idx]
    rng = np.random.default_rng([cs.seed, start])
    plain = make_batch(cs.items, idx, np.zeros_like(idx), None)
    if (var < 0).all():
        return plain.features
    augmented = make_batch(cs.items, idx, np.maximum(var, 0), rng)
    # rows without a variant keep their base features; a batch pads to its widest row either way
    f, a = plain.features, augmented.features
    keep = (var < 0)[:, None]
    return type(f)(
        pose=np.where(keep[..., None], f.pose, a.pose),
        objects=np.where(keep[..., None], f.objects, a.objects),
        relation=np.where(keep[..., None], f.relation, a.relation),
        mask=f.mask,
        hand=np.where(keep[..., None], f.hand, a.hand),
        angles=np.where(keep[..., None], f.angles, a.angles),
    )


def set_logits(cs: CalibrationSet, logits_of: Callable[[Any, FloatArray], FloatArray]) -> Logits:
    """Each row's real tokens' logits, from ``logits_of`` ((feature batch, image sizes (B, 2)) ->
    (B, T) logits)."""
    out: Logits = []
    for start in range(0, len(cs.items), 512):
        stop = min(start + 512, len(cs.items))
        logits = logits_of(set_features(cs, start, stop), cs.items.image_size[start:stop])
        for r, i in enumerate(range(start, stop)):
            out.append(np.asarray(logits[r, : cs.items.num_objects[i] + 1], dtype=np.float64))
    return out


def onnx_logits_of(kind: str, path: Path) -> Callable[[Any, FloatArray], FloatArray]:
    """What :func:`set_logits` takes, from a shipped ONNX file through the serving engines:
    MM-ITF's ``logits`` output, or the baseline's log scores (its line geometry in pixels, which
    the normalised features give back with the image sizes)."""
    from app.inference.engine import BaselineEngine, MMITFEngine

    if kind != "baseline":
        engine = MMITFEngine(path)

        def mmitf(features: Any, sizes: FloatArray) -> FloatArray:
            return engine.run(features)[1].astype(np.float64)

        return mmitf
    engine_b = BaselineEngine(path)
    return lambda features, sizes: baseline_feature_logits(features, sizes, engine_b.pointing)


def baseline_feature_logits(
    features: Any, sizes: FloatArray, pointing: Callable[[FloatArray], npt.ArrayLike]
) -> FloatArray:
    """(B, T) log scores of the baseline for a feature batch: ``pointing`` (its MLP, in PyTorch
    or ONNX Runtime) on the landmarks, and the line geometry in pixels, which the normalised
    features give back with the image sizes (B, 2); padded tokens stay 0."""
    from app.baseline import baseline_scores
    from app.inference.calibration import baseline_logits

    landmarks = features.pose.astype(np.float64) * sizes[:, None, :]
    p = np.asarray(pointing(landmarks), dtype=np.float64).reshape(-1)
    out = np.zeros(features.mask.shape)
    for b in range(len(landmarks)):
        n = int((~features.mask[b]).sum()) - 1
        centroids = features.objects[b, :n].astype(np.float64) * sizes[b]
        out[b, : n + 1] = baseline_logits(baseline_scores(landmarks[b], centroids, float(p[b])))
    return out


def nll(logits: Logits, labels: npt.ArrayLike, temperature: float) -> float:
    """Mean negative log-likelihood of the true tokens at ``temperature``."""
    total = 0.0
    for z, y in zip(logits, np.asarray(labels).tolist(), strict=True):
        p = probabilities(z, temperature)
        total -= math.log(max(float(p[int(y)]), 1e-300))
    return total / max(len(logits), 1)


def fit_temperature(logits: Logits, labels: npt.ArrayLike) -> float:
    """The temperature in ``T_RANGE`` that minimises :func:`nll` (golden section over 1/T)."""
    if not logits:
        raise ValueError("no hands to fit a temperature on")
    lo, hi = 1.0 / T_RANGE[1], 1.0 / T_RANGE[0]
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    fa, fb = nll(logits, labels, 1.0 / a), nll(logits, labels, 1.0 / b)
    for _ in range(60):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - ratio * (hi - lo)
            fa = nll(logits, labels, 1.0 / a)
        else:
            lo, a, fa = a, b, fb
            b = lo + ratio * (hi - lo)
            fb = nll(logits, labels, 1.0 / b)
    return float(1.0 / ((lo + hi) / 2.0))


@dataclass(frozen=True)
class Reliability:
    ece: float
    bins: list[dict[str, float]]  # per non-empty bin: lo, hi, confidence, accuracy, n

    def to_json(self) -> dict[str, Any]:
        return {"ece": round(self.ece, 4), "bins": self.bins}


def reliability(confidence: npt.ArrayLike, correct: npt.ArrayLike, bins: int = BINS) -> Reliability:
    """ECE = Σ_b n_b / N · |accuracy_b − confidence_b| over equal-width bins of the top token's
    confidence."""
    conf = np.asarray(confidence, dtype=np.float64)
    hit = np.asarray(correct, dtype=np.float64)
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(conf, edges[1:-1]), 0, bins - 1)
    ece, out = 0.0, []
    for b in range(bins):
        sel = which == b
        n = int(sel.sum())
        if n == 0:
            continue
        c, acc = float(conf[sel].mean()), float(hit[sel].mean())
        ece += n / len(conf) * abs(acc - c)
        out.append({"lo": float(edges[b]), "hi": float(edges[b + 1]), "confidence": round(c, 4),
                    "accuracy": round(acc, 4), "n": n})  # fmt: skip
    return Reliability(ece=float(ece), bins=out)


def top_confidence(
    values: Sequence[npt.NDArray[np.floating[Any]]], labels: npt.ArrayLike
) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """The top token's value per hand, and whether the top token is the true one."""
    truth = np.asarray(labels).tolist()
    conf = np.array([float(np.max(v)) for v in values])
    correct = np.array([int(np.argmax(v)) == int(y) for v, y in zip(values, truth, strict=True)])
    return conf, correct


def draw_reliability(panels: Sequence[tuple[str, Reliability, Reliability]], path: Path) -> None:
    """One panel per model: the bins' accuracy against their confidence before (the raw top
    score) and after calibration, the diagonal being perfect calibration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(3.3 * len(panels), 3.4), squeeze=False)
    for ax, (title, before, after) in zip(axes[0], panels, strict=True):
        ax.plot([0, 1], [0, 1], ":", color="#888888", lw=0.8)
        for rel, colour, name in ((before, "#d95f02", "top score"),
                                  (after, "#1b9e77", "calibrated")):  # fmt: skip
            xs = [b["confidence"] for b in rel.bins]
            ys = [b["accuracy"] for b in rel.bins]
            sizes = [8 + 60 * b["n"] / max(1, max(bb["n"] for bb in rel.bins)) for b in rel.bins]
            ax.plot(xs, ys, "-", color=colour, lw=1.0)
            ax.scatter(xs, ys, s=sizes, color=colour, label=f"{name}: ECE {rel.ece:.3f}",
                       zorder=3)  # fmt: skip
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_aspect("equal")
        ax.set_xlabel("confidence of the top token", fontsize=8)
        ax.set_ylabel("accuracy", fontsize=8)
        ax.set_title(title, fontsize=8)
        ax.legend(fontsize=6.5, loc="upper left")
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    plt.close(fig)

"""Drawings of base samples, so a person can judge the simulator's realism at a glance.

Each panel is one frame in pixel coordinates: the table's outline (simulated scenes), the objects'
boxes and centroids (dotted: a false detection), each hand's skeleton (orange: pointing, blue:
resting, labelled with its shape and where it is), the target's box in red with the pointing line
from the fingertip to its centroid (dashed) and the finger's own direction (TIP − DIP, solid,
thin); a resting hand whose finger line passes an object (``finger_on_object``) has that line
dotted.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Polygon, Rectangle

from app.features import INDEX_DIP, INDEX_TIP
from app.hands.topology import BONES
from model_export.dataset import Sample

POINTING = "#e66b00"
RESTING = "#1f6fb4"
TARGET = "#d0021b"


def draw_sample(
    ax: Any, sample: Sample, table_outline: Sequence[Sequence[float]] | None = None
) -> None:
    w, h = sample.width, sample.height
    ax.add_patch(Rectangle((0, 0), w, h, facecolor="#f4f4f4", edgecolor="#999999", lw=0.8))
    if table_outline is not None:
        ax.add_patch(Polygon(np.asarray(table_outline), closed=True, facecolor="#dbe6f3",
                             edgecolor="#9db3cc", lw=0.8))  # fmt: skip
    targets = {hand.target for hand in sample.hands if hand.target is not None}
    for i, obj in enumerate(sample.objects):
        x0, y0, x1, y1 = obj.box
        is_target = i in targets
        ax.add_patch(Rectangle(
            (x0, y0), x1 - x0, y1 - y0, fill=False, lw=2.0 if is_target else 0.8,
            edgecolor=TARGET if is_target else "#555555", ls=":" if obj.spurious else "-",
        ))  # fmt: skip
        ax.plot(*obj.centroid, "o", ms=2.5, color=TARGET if is_target else "#333333")
        ax.text(x0, y0 - 0.01 * h, obj.label, fontsize=4.5, color="#333333")
    for hand in sample.hands:
        lm = hand.landmarks
        colour = POINTING if hand.pointing else RESTING
        for a, b in BONES:
            ax.plot(lm[[a, b], 0], lm[[a, b], 1], "-", color=colour, lw=1.0)
        ax.plot(lm[:, 0], lm[:, 1], ".", color=colour, ms=1.5)
        tip = lm[INDEX_TIP]
        if hand.target is not None:
            c = np.asarray(sample.objects[hand.target].centroid)
            ax.plot([tip[0], c[0]], [tip[1], c[1]], "--", color=TARGET, lw=0.8)
            finger = tip - lm[INDEX_DIP]
            norm = np.linalg.norm(finger)
            if norm > 0:
                end = tip + finger / norm * np.linalg.norm(c - tip)
                ax.plot([tip[0], end[0]], [tip[1], end[1]], "-", color=POINTING, lw=0.6)
        else:
            # what a hand that points at nothing is doing, and (a hard negative's) finger line
            label = "rest" if hand.kind in ("unknown", "") else f"{hand.kind} {hand.placement}"
            ax.text(lm[0, 0], lm[0, 1] + 0.04 * h, label, fontsize=5, color=RESTING, ha="center")
            finger = tip - lm[INDEX_DIP]
            norm = np.linalg.norm(finger)
            if "finger_on_object" in hand.tags and norm > 0:
                end = tip + finger / norm * 0.5 * max(w, h)
                ax.plot([tip[0], end[0]], [tip[1], end[1]], ":", color=RESTING, lw=0.6)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    shown = [t for t in sample.tags if t not in ("two_hands",)]
    marked = ("hard_negative", "finger_on_object")
    hand_tags = sorted({t for hand in sample.hands for t in hand.tags
                        if t.startswith("aligned_") or t in marked})  # fmt: skip
    ax.set_title(f"{sample.id}  {w}x{h}\n{' '.join(shown + hand_tags)}", fontsize=5.5)


def draw_grid(
    samples: Sequence[Sample],
    path: Path,
    *,
    outlines: Mapping[int, Sequence[Sequence[float]]] | None = None,
    cols: int = 4,
    title: str | None = None,
) -> Path:
    """A grid of panels, written to ``path`` (PNG)."""
    rows = max(1, -(-len(samples) // cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.0 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, sample in zip(axes.flat, samples, strict=False):
        ax.axis("on")
        draw_sample(ax, sample, (outlines or {}).get(sample.scene))
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path


def pick_for_preview(samples: Sequence[Sample], n: int, seed: int = 0) -> list[Sample]:
    """``n`` frames from as many scenes as possible, covering the kinds of frame."""
    rng = np.random.default_rng(seed)
    by_scene: dict[int, list[Sample]] = {}
    for s in samples:
        by_scene.setdefault(s.scene, []).append(s)
    scenes = list(by_scene)
    rng.shuffle(scenes)
    chosen: list[Sample] = []
    wanted = ["bimanual", "hard_negative", "aligned", "finger_on_object", "resting", "one_object",
              "pointing"]  # fmt: skip
    for k, sid in enumerate(scenes[:n]):
        frames = by_scene[sid]
        tag = wanted[k % len(wanted)]
        matching = [s for s in frames if any(tag in h.tags for h in s.hands)] or frames
        chosen.append(matching[int(rng.integers(len(matching)))])
    return chosen

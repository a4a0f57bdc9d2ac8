"""The pinch and the C of "measure", seen from behind the hand: a family of not-pointing hands no
shared recorder shows (issue 38), drawn by the simulator's skeleton (``hand.sample_pose``) and
laid out as ``realchecks.shape_case`` lays out a real not-pointing row, for ``mmitf evaluate``.

The thumb and the index curl towards each other, their tips together (``pinch``) or a size held
between them (``measure``). They are seen from behind the hand, the camera on its back and
behind the wrist, as a wearable or a robot over the shoulder sees it, and from any side.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from app.features import WRIST
from model_export.dataset import Sample
from model_export.evaluate import _rates, answers_right
from model_export.realchecks import NOT_POINTING_LINES, shape_case

Array = npt.NDArray[np.float64]

PINCH_KINDS = ("pinch", "measure")
PINCH_VIEWS = ("behind", "any")
# the report's groups: every case, and each kind from each view
PINCH_GROUPS: dict[str, tuple[str, ...]] = {
    "all": ("resting",),
    **{f"{k}_{v}": (f"class:{k}+view_{v}",) for k in PINCH_KINDS for v in PINCH_VIEWS},
}


def behind(d: Array) -> bool:
    """Whether a camera looking along ``d`` (the hand's own frame: b distal, c palmar) sees the
    back of the hand from behind its wrist."""
    return bool(d[1] > 0.3 and d[2] > 0.3)


def pinch_cases(n: int = 300, seed: int = 0) -> list[Sample]:
    """``n`` cases of each of ``PINCH_KINDS`` seen from each of ``PINCH_VIEWS``, either hand, an
    object on one of the index finger's lines in turn (or none), as ``shape_case`` lays out a
    real not-pointing row; tagged ``class:KIND`` and ``view_VIEW``, recorder ``simulator``."""
    from model_export.hand import chiral, sample_pose, seen_from, skeleton

    out = []
    for kind in PINCH_KINDS:
        for view in PINCH_VIEWS:
            rng = np.random.default_rng([seed, PINCH_KINDS.index(kind), PINCH_VIEWS.index(view)])
            made = 0
            while made < n:
                side = "Right" if rng.random() < 0.5 else "Left"
                world = chiral(skeleton(sample_pose(kind, rng)), side)
                px, d = seen_from(world, rng)
                if view == "behind" and not behind(d):
                    continue
                row = px - px[WRIST]
                line = NOT_POINTING_LINES[made % len(NOT_POINTING_LINES)]
                tags = ["recorder:simulator", f"class:{kind}", f"view_{view}"]
                case = shape_case(f"pinch-{kind}-{view}-{made}", row / np.abs(row).max(), False,
                                  "pinch", line, rng, tags)  # fmt: skip
                if case is not None:
                    out.append(case)
                    made += 1
    return out


def pinch_check(scorers: Mapping[str, Any], n: int = 300, seed: int = 0) -> dict[str, Any]:
    """Every scorer on :func:`pinch_cases` -> "not pointing": the rate per kind and view."""
    cases = pinch_cases(n, seed)
    _, tags, right = answers_right(dict(scorers), cases)
    keep = np.ones(len(cases), dtype=bool)
    return {
        "cases": len(cases),
        "rates": {k: _rates(tags, ok, keep, PINCH_GROUPS) for k, ok in right.items()},
    }


def pinch_labels() -> Sequence[tuple[str, str]]:
    """The report's rows: (group, label)."""
    what = {"pinch": "pinch", "measure": "C of thumb and index"}
    where = {"behind": "seen from behind the hand", "any": "from any side"}
    return [(f"{k}_{v}", f"{what[k]}, {where[v]}") for k in PINCH_KINDS for v in PINCH_VIEWS]

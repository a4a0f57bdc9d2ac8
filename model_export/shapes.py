"""Real MediaPipe hand configurations (``shared/data/hand_shapes``), placed into simulated scenes.

Each row of ``keypoint.csv`` (kinivi's: ``label, x0, y0, ..., x20, y20``, labels 0 Open, 1 Close,
2 Pointer, 3 OK) and of the 30 files of ``recorders/`` (``label, orig_class, x0, ..., y20``) holds
landmarks from a mirrored webcam frame with the wrist subtracted and all values divided by their
largest magnitude, so orientation in the image is kept and position and scale are lost. Each row
has its recorder and its family of hand shape (``model_export/recorders.py``).

The rows are runs of consecutive frames, so neighbouring rows are near-duplicates. Each recorder's
rows are cut into contiguous blocks and whole blocks are assigned to one pool, ``train`` or
``test``; simulated scenes held out for testing draw only from the ``test`` pool. Leave-recorder-out
training and evaluation go further and leave whole recorders out (``recorders.py``).

A row replaces the projection of a simulated hand, after mirroring when its chirality in the image
differs. A resting shape is fitted onto the simulated palm by a 2D similarity (rotation, scale,
translation; Umeyama's least squares). A pointing shape keeps the gesture's geometry: it is turned
so that its index finger (MCP -> TIP) lies along the simulated one, scaled to the simulated hand's
size and moved so that the fingertips coincide. So the real configuration sits where the simulated
arm put the hand, at its size, and a pointing one still points where the simulated person aimed.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import numpy.typing as npt

from model_export.recorders import KINIVI, KINIVI_LABELS, family

Array = npt.NDArray[np.float64]

SOURCES = ("kinivi", "all")  # kinivi's keypoint.csv alone (generator 3), or all 31 recorders
BLOCK_ROWS = 40  # rows per contiguous block: a second or two of webcam frames
TEST_EVERY = 5  # every fifth block of a recorder goes to the test pool

PALM = np.array([0, 1, 5, 9, 13, 17])  # what a resting shape is fitted on
# A pointing row whose index tip lies no farther from the wrist than this times the middle tip
# does not show the shape its class names (index out, the others curled): a frame recorded on
# the way into or out of the gesture. The pointing classes' medians are 1.7 to 4.3 (INDEX.csv).
MIN_POINTING_REACH = 1.2
# The not-pointing families whose classes show a finger out beside the index: the middle finger
# (V, three, four, an open palm, the middle finger alone), or the little finger (horns). A row
# where that finger reaches no farther than the curled fingers shows the index alone, by the
# pointing classes' own measure (MIN_POINTING_REACH): a frame on the way into the gesture, or a
# finger MediaPipe lost (issue 38: AnisHerdev's "Scissor", Sajithrajan03's "I_love_You").
MIDDLE_OUT = ("v", "three", "four", "palm", "middle")
LITTLE_OUT = ("horns",)


def reach_ratio(rows: Array, finger_tip: int = 8) -> npt.NDArray[np.float64]:
    """|tip - wrist| / |middle tip - wrist| per row (..., 21, 2), of the index finger unless
    another ``finger_tip`` is named."""
    tip = np.linalg.norm(rows[..., finger_tip, :] - rows[..., 0, :], axis=-1)
    middle = np.linalg.norm(rows[..., 12, :] - rows[..., 0, :], axis=-1)
    out: npt.NDArray[np.float64] = tip / np.maximum(middle, 1e-9)
    return out


def _pools(classes: Sequence[str]) -> npt.NDArray[np.str_]:
    """``train`` / ``test`` per row of one recorder: blocks of BLOCK_ROWS rows within each run of
    one class, every TEST_EVERY-th block to the test pool."""
    pool = np.empty(len(classes), dtype="<U5")
    codes = np.unique(np.asarray(classes), return_inverse=True)[1]
    starts = np.flatnonzero(np.r_[True, np.diff(codes) != 0])
    ends = np.r_[starts[1:], len(codes)]
    block = 0
    for s, e in zip(starts, ends, strict=True):
        for b0 in range(s, e, BLOCK_ROWS):
            pool[b0 : min(b0 + BLOCK_ROWS, e)] = (
                "test" if block % TEST_EVERY == TEST_EVERY - 1 else "train"
            )
            block += 1
    return pool


@dataclass(frozen=True)
class HandShapes:
    """The real shapes of one or all recorders: per row its landmarks, whether it points, its
    family (``recorders.py``), its recorder and class, and its pool (whole blocks)."""

    rows: Array  # (R, 21, 2)
    pointing: npt.NDArray[np.bool_]  # (R,)
    family: npt.NDArray[np.str_]  # (R,)
    recorder: npt.NDArray[np.str_]  # (R,)
    orig_class: npt.NDArray[np.str_]  # (R,)
    pool: npt.NDArray[np.str_]  # (R,) "train" or "test"

    @cached_property
    def clean(self) -> npt.NDArray[np.bool_]:
        """The pointing rows whose index finger reaches out (MIN_POINTING_REACH), and every
        not-pointing row: the rows the generator draws, and heads before issue 38 learnt from."""
        out: npt.NDArray[np.bool_] = ~self.pointing | (reach_ratio(self.rows) >= MIN_POINTING_REACH)
        return out

    @cached_property
    def shows_class(self) -> npt.NDArray[np.bool_]:
        """Rows that show the shape their class names: the clean rows, less the not-pointing rows
        that show the index alone (those of MIDDLE_OUT whose middle finger is not out by the
        pointing rows' test, and those of LITTLE_OUT whose little finger is not out by it). What
        ``mmitf evaluate`` scores and the head learns from (``HeadConfig.shown_only``)."""
        index_out = reach_ratio(self.rows) >= MIN_POINTING_REACH
        little_out = reach_ratio(self.rows, 20) >= MIN_POINTING_REACH
        shown = np.where(np.isin(self.family, MIDDLE_OUT), ~index_out,
                         np.where(np.isin(self.family, LITTLE_OUT), little_out, True))  # fmt: skip
        out: npt.NDArray[np.bool_] = self.clean & (self.pointing | shown)
        return out

    @staticmethod
    def load(folder: Path, sources: str = "all") -> HandShapes:
        """``keypoint.csv`` of ``folder`` (rows 0 ... 4,786, as generator 3 numbered them), then,
        with ``sources="all"``, every recorder of ``folder/recorders`` in file-name order."""
        if sources not in SOURCES:
            raise ValueError(f"sources must be one of {SOURCES}, got {sources!r}")
        folder = Path(folder)
        path = folder / "keypoint.csv"
        if not path.is_file():
            raise FileNotFoundError(
                f"no real hand shapes at {path}; pass the folder of keypoint.csv "
                "(shared/data/hand_shapes) or turn real shapes off (--real-shapes 0)"
            )
        data = np.loadtxt(path, delimiter=",", dtype=np.float64)
        parts = [(KINIVI, [KINIVI_LABELS[int(v)] for v in data[:, 0]],
                  [int(v) == 2 for v in data[:, 0]], data[:, 1:])]  # fmt: skip
        if sources == "all":
            files = sorted((folder / "recorders").glob("*__*.csv"))
            if not files:
                raise FileNotFoundError(
                    f"no recorders' shapes in {folder / 'recorders'}; pass the folder of "
                    "shared/data/hand_shapes, or use kinivi's shapes alone (--shape-sources kinivi)"
                )
            for f in files:
                with f.open(newline="", encoding="utf-8") as fh:
                    table = list(csv.reader(fh))
                body = table[1:]
                parts.append((f.stem.replace("__", "/", 1), [r[1] for r in body],
                              [r[0] == "pointing" for r in body],
                              np.array([r[2:] for r in body], dtype=np.float64)))  # fmt: skip
        rows, pointing, fam, rec, cls, pool = [], [], [], [], [], []
        for name, classes, points, values in parts:
            rows.append(values.reshape(-1, 21, 2))
            pointing += points
            fam += [family(name, c) for c in classes]
            rec += [name] * len(classes)
            cls += classes
            pool.append(_pools(classes))
        return HandShapes(
            rows=np.concatenate(rows),
            pointing=np.array(pointing, dtype=bool),
            family=np.array(fam),
            recorder=np.array(rec),
            orig_class=np.array(cls),
            pool=np.concatenate(pool),
        )

    @property
    def recorders(self) -> list[str]:
        return sorted(set(self.recorder.tolist()))

    def draw(
        self,
        families: tuple[str, ...],
        pool: str,
        rng: np.random.Generator,
        recorders: Sequence[str] | None = None,
        *,
        clean: bool = True,
    ) -> tuple[int, Array]:
        """A random row of one of ``families`` from ``pool`` (of ``recorders`` only, if given;
        ``clean`` rows only, unless told otherwise as generator 3 drew): (row number, landmarks
        (21, 2))."""
        ok = np.isin(self.family, families) & (self.pool == pool)
        if clean:
            ok &= self.clean
        if recorders is not None:
            ok &= np.isin(self.recorder, list(recorders))
        candidates = np.flatnonzero(ok)
        if candidates.size == 0:
            raise ValueError(f"no real hand shape of {families} in pool {pool!r}")
        i = int(rng.choice(candidates))
        return i, self.rows[i]


def chirality(landmarks: Array) -> float:
    """Sign of (index MCP − wrist) × (little MCP − wrist): which way round the hand appears."""
    a = landmarks[5] - landmarks[0]
    b = landmarks[17] - landmarks[0]
    return float(np.sign(a[0] * b[1] - a[1] * b[0]))


def similarity_fit(
    source: Array, target: Array, weights: Array | None = None
) -> tuple[float, Array, Array]:
    """Weighted least-squares 2D similarity: (scale, rotation (2, 2), translation (2,)) with
    ``target ≈ scale * source @ rotation.T + translation`` (Umeyama 1991, no reflection)."""
    w = np.ones(len(source)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    mu_s = w @ source
    mu_t = w @ target
    s0 = source - mu_s
    t0 = target - mu_t
    cov = (t0 * w[:, None]).T @ s0
    u, sig, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    fix = np.diag([1.0, d])
    rotation = u @ fix @ vt
    var = float(w @ np.sum(s0**2, axis=1))
    scale = float(np.sum(sig * np.diag(fix)) / var) if var > 0 else 1.0
    translation = mu_t - scale * rotation @ mu_s
    return scale, rotation, translation


def place_shape(row: Array, simulated: Array, pointing: bool) -> Array:
    """A real shape (21, 2) moved onto a simulated hand's projected landmarks (21, 2), in pixels."""
    shape = np.array(row, dtype=np.float64)
    if chirality(shape) != chirality(simulated):
        shape[:, 0] = -shape[:, 0]
    if not pointing:
        scale, rotation, translation = similarity_fit(shape[PALM], simulated[PALM])
        placed: Array = scale * shape @ rotation.T + translation
        return placed
    a = shape[8] - shape[5]
    b = simulated[8] - simulated[5]
    angle = np.arctan2(b[1], b[0]) - np.arctan2(a[1], a[0])
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])

    def size(p: Array) -> float:
        return float(np.sqrt(np.mean(np.sum((p - p.mean(0)) ** 2, axis=1))))

    scale = size(simulated) / max(size(shape), 1e-12)
    turned = scale * shape @ rotation.T
    pointed: Array = turned + (simulated[8] - turned[8])
    return pointed

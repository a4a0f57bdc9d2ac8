"""Checks on real hands that the simulator did not make, as base samples for ``evaluate``.

Two sets, both built the same way every time (seeded) and never trained on:

- **held-out real shapes** (:func:`shape_cases`): every row of the ``test`` pool of
  ``shared/data/hand_shapes`` (whole blocks that no training scene draws from, ``shapes.py``),
  placed in a tabletop frame of the real frames' size (700 x 950) with 6 or 7 objects:

  - a non-pointing shape (Open, Close, OK) is held over the table with its hand axis turned
    towards the table, and one object lies on its index finger's DIP -> TIP line, the feature's
    own finger vector: the case that fools an angle. The answer wanted is "not pointing";
  - a pointing shape (Pointer) has its target on the line of the whole index finger (MCP -> TIP)
    and every other object at least 25° off it. The answer wanted is the target. The DIP -> TIP
    segment alone, two MediaPipe landmarks a few pixels apart, may point elsewhere: reading the
    finger is the model's job.

- **real photos** (:func:`photo_cases`): MediaPipe on the photos of ``shared/data/images/hands``
  (``labels.csv``: ``not_pointing`` fists and open hands, ``index_up`` fingers raised towards the
  camera), each hand with several object layouts: one object on its DIP -> TIP line, four at
  least 25° off it. ``not_pointing`` hands should answer "not pointing"; an ``index_up`` finger
  points at the camera, not at the table, so either answer can be argued and it is reported on its
  own.

The objects stand for detections: a centroid and a square box around it. The frames are not
drawn; only the keypoints path's inputs exist.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from app.features import INDEX_DIP, INDEX_MCP, INDEX_TIP, WRIST, relation_angles
from model_export.dataset import HandRecord, ObjectRecord, Sample
from model_export.shapes import LABELS, HandShapes

Array = npt.NDArray[np.float64]

FRAME = (700, 950)  # (width, height) of the real tabletop frames
OFF_LINE_DEG = 25.0  # every object but the one on the line lies at least this far off it
MIDDLE_MCP = 9


@dataclass(frozen=True)
class CaseGeometry:
    """Where the hand and the objects go in a frame of ``size`` (fractions of it)."""

    size: tuple[int, int] = FRAME
    palm: tuple[float, float] = (0.07, 0.14)  # wrist -> middle MCP, of the short side
    wrist_x: tuple[float, float] = (0.15, 0.85)
    wrist_y: tuple[float, float] = (0.08, 0.45)  # the person's side of the frame
    table_y: tuple[float, float] = (0.3, 0.97)  # where objects stand
    on_line: tuple[float, float] = (1.2, 4.0)  # distance of the object on the line, palms
    box: float = 0.09  # an object's box side, of the short side
    spacing: float = 0.08  # between object centres, of the short side


def _rotate(points: Array, angle: float, about: Array) -> Array:
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    out: Array = (points - about) @ rot.T + about
    return out


def _heading(v: Array) -> float:
    return float(np.arctan2(v[1], v[0]))


def line_angle(tip: Array, direction: Array, points: Array) -> Array:
    """Angle (degrees) at ``tip`` between ``direction`` and tip -> each point (N, 2)."""
    v = points - tip
    cross = direction[0] * v[:, 1] - direction[1] * v[:, 0]
    dot = v @ direction
    out: Array = np.degrees(np.arctan2(np.abs(cross), dot))
    return out


def _objects_around(
    rng: np.random.Generator,
    geo: CaseGeometry,
    hand: Array,
    first: Array,
    tip: Array,
    direction: Array,
    count: int,
) -> list[Array] | None:
    """``first`` and ``count - 1`` more object centres on the table, spaced, off the hand, each
    at least OFF_LINE_DEG from the line (tip, direction); None when they do not fit."""
    w, h = geo.size
    short = min(w, h)
    lo, hi = hand.min(0) - 0.03 * short, hand.max(0) + 0.03 * short
    placed = [first]
    for _ in range(400):
        if len(placed) == count:
            return placed
        c = np.array([rng.uniform(0.06, 0.94) * w, rng.uniform(*geo.table_y) * h])
        if ((c >= lo) & (c <= hi)).all():
            continue  # under the hand
        if min(np.linalg.norm(c - p) for p in placed) < geo.spacing * short:
            continue
        if line_angle(tip, direction, c[None])[0] < OFF_LINE_DEG:
            continue
        placed.append(c)
    return None


def _sample(
    case_id: str,
    landmarks: Array,
    centres: Sequence[Array],
    target: int | None,
    size: tuple[int, int],
    geo: CaseGeometry,
    kind: str,
    shape: str,
    tags: list[str],
    handedness: str = "Right",
) -> Sample:
    half = geo.box * min(size) / 2
    objects = [
        ObjectRecord(
            label=f"object {i}",
            centroid=(float(c[0]), float(c[1])),
            box=(float(c[0] - half), float(c[1] - half), float(c[0] + half), float(c[1] + half)),
        )
        for i, c in enumerate(centres)
    ]
    hand = HandRecord(handedness=handedness, landmarks=landmarks, target=target, kind=kind,
                      placement="check", shape=shape, tags=tags)  # fmt: skip
    return Sample(id=case_id, scene=-1, frame=0, width=size[0], height=size[1], objects=objects,
                  hands=[hand], tags=[])  # fmt: skip


def shape_case(
    row_id: int,
    row: Array,
    label: int,
    rng: np.random.Generator,
    geo: CaseGeometry = CaseGeometry(),
) -> Sample | None:
    """One real shape in a tabletop frame (module docstring); None if no placement was found."""
    w, h = geo.size
    short = min(w, h)
    pointing = LABELS[label] == "pointer"
    name = LABELS[label]
    for _ in range(200):
        shape = np.array(row, dtype=np.float64)
        if rng.random() < 0.5:  # either hand
            shape[:, 0] = -shape[:, 0]
        palm = float(np.linalg.norm(shape[MIDDLE_MCP] - shape[WRIST]))
        if palm < 1e-6:
            return None
        shape = shape * (rng.uniform(*geo.palm) * short / palm)
        down = np.pi / 2  # image y grows downwards, towards the robot
        if pointing:  # the whole index finger towards the table
            axis = shape[INDEX_TIP] - shape[INDEX_MCP]
            want = down + np.deg2rad(rng.uniform(-70, 70))
        else:  # the hand's own axis (wrist -> middle MCP) towards the table, as an arm holds it
            axis = shape[MIDDLE_MCP] - shape[WRIST]
            want = down + np.deg2rad(rng.uniform(-180, 180))
        shape = _rotate(shape, want - _heading(axis), shape[WRIST])
        wrist = np.array([rng.uniform(*geo.wrist_x) * w, rng.uniform(*geo.wrist_y) * h])
        lm = shape - shape[WRIST] + wrist
        if (lm.min(0) < 0.02 * short).any() or (lm[:, 0] > w - 0.02 * short).any():
            continue
        if (lm[:, 1] > h * 0.8).any():
            continue
        tip = lm[INDEX_TIP]
        base = INDEX_MCP if pointing else INDEX_DIP
        direction = tip - lm[base]
        norm = float(np.linalg.norm(direction))
        if norm < 1e-6:
            continue
        direction = direction / norm
        first = tip + direction * rng.uniform(*geo.on_line) * float(
            np.linalg.norm(lm[MIDDLE_MCP] - lm[WRIST])
        )
        if not (0.06 * w <= first[0] <= 0.94 * w and geo.table_y[0] * h <= first[1] <= h * 0.97):
            continue
        lo, hi = lm.min(0), lm.max(0)
        if ((first >= lo) & (first <= hi)).all():
            continue  # under the hand: a hand over an object hides it
        count = 7 if pointing else int(rng.integers(6, 8))
        centres = _objects_around(rng, geo, lm, first, tip, direction, count)
        if centres is None:
            continue
        order = rng.permutation(count)
        centres = [centres[k] for k in order]
        target = int(np.flatnonzero(order == 0)[0]) if pointing else None
        tags = ["real_shape_check", f"shape_{name}", "pointing" if pointing else "resting"]
        kind = "point" if pointing else {"open": "open", "close": "fist", "ok": "ok"}[name]
        return _sample(f"shape-{row_id}", lm, centres, target, geo.size, geo, kind,
                       f"real:{row_id}", tags)  # fmt: skip
    return None


def shape_cases(shapes: HandShapes, *, pool: str = "test", seed: int = 0) -> list[Sample]:
    """One case per row of ``pool`` (module docstring), in row order."""
    out = []
    for i in np.flatnonzero(shapes.pool == pool):
        rng = np.random.default_rng([seed, int(i)])
        case = shape_case(int(i), shapes.rows[i], int(shapes.labels[i]), rng)
        if case is not None:
            out.append(case)
    return out


# --------------------------------------------------------------------------- real photos


def read_photo_labels(folder: Path) -> dict[str, str]:
    """``labels.csv`` of a photo folder: file name -> shape (``not_pointing`` or ``index_up``)."""
    path = Path(folder) / "labels.csv"
    if not path.is_file():
        raise FileNotFoundError(f"no labels.csv beside the photos in {folder}")
    with path.open(newline="") as f:
        return {row["file"]: row["shape"] for row in csv.DictReader(f)}


def photo_layouts(
    case_id: str,
    landmarks: Array,
    size: tuple[int, int],
    shape: str,
    handedness: str | None,
    rng: np.random.Generator,
    layouts: int,
) -> list[Sample]:
    """``layouts`` object layouts around one detected hand: one object on its DIP -> TIP line,
    four at least OFF_LINE_DEG off it, all inside the photo."""
    w, h = size
    short = min(w, h)
    geo = CaseGeometry(size=size, table_y=(0.05, 0.95), box=0.08, spacing=0.09)
    tip = landmarks[INDEX_TIP]
    direction = tip - landmarks[INDEX_DIP]
    norm = float(np.linalg.norm(direction))
    if norm < 1e-6:
        return []
    direction = direction / norm
    # how far the line runs inside the photo beyond the tip
    limits = []
    for axis, top in ((0, w), (1, h)):
        if abs(direction[axis]) > 1e-9:
            for edge in (0.04 * short, top - 0.04 * short):
                t = (edge - tip[axis]) / direction[axis]
                if t > 0:
                    limits.append(t)
    reach = min(limits) if limits else 0.0
    palm = float(np.linalg.norm(landmarks[MIDDLE_MCP] - landmarks[WRIST]))
    lo, hi = landmarks.min(0), landmarks.max(0)
    out: list[Sample] = []
    for _ in range(layouts * 20):
        if len(out) == layouts:
            break
        t = rng.uniform(0.6, 3.0) * palm
        t = min(t, reach)
        first = tip + direction * t
        if t < 0.05 * short or ((first >= lo) & (first <= hi)).all():
            continue
        centres = _objects_around(rng, geo, landmarks, first, tip, direction, 5)
        if centres is None:
            continue
        order = rng.permutation(5)
        tags = ["photo_check", shape, "resting"]
        centred = [centres[j] for j in order]
        out.append(_sample(f"{case_id}-{len(out)}", landmarks, centred, None, size, geo,
                           "unknown", "real", tags, handedness or "Right"))  # fmt: skip
    return out


def photo_cases(
    folder: Path, detector: Any, *, layouts: int = 5, seed: int = 0
) -> tuple[list[Sample], list[dict[str, Any]]]:
    """Every hand MediaPipe finds on the labelled photos, with ``layouts`` object layouts each;
    and one line per photo (file, shape, hands found)."""
    from app.detectors.hands import read_rgb

    folder = Path(folder)
    labels = read_photo_labels(folder)
    samples: list[Sample] = []
    photos: list[dict[str, Any]] = []
    for n, (name, shape) in enumerate(sorted(labels.items())):
        rgb = read_rgb(str(folder / name))
        height, width = rgb.shape[:2]
        hands = detector.detect(rgb)
        photos.append({"file": name, "shape": shape, "hands": len(hands)})
        for j, hand in enumerate(hands):
            rng = np.random.default_rng([seed, n, j])
            samples += photo_layouts(f"{Path(name).stem}-h{j}", hand.landmarks, (width, height),
                                     shape, hand.handedness, rng, layouts)  # fmt: skip
    return samples, photos


def finger_on_object(landmarks: Array, centroids: Array, cone_deg: float = 10.0) -> bool:
    """Whether an object's centroid lies within ``cone_deg`` of the hand's finger vector (the
    feature's DIP -> TIP angle θ): what a rule reading that angle would call a target."""
    if len(centroids) == 0:
        return False
    theta = relation_angles(landmarks, centroids)
    return bool(np.degrees(theta.min()) <= cone_deg)

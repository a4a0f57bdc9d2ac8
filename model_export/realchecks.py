"""Checks on real hands that the simulator did not make, as base samples for ``evaluate``.

Two sets, both built the same way every time (seeded):

- **real shapes of 31 recorders** (:func:`shape_cases`): one case per row of
  ``shared/data/hand_shapes`` (kinivi's ``keypoint.csv`` and ``recorders/``), in a frame of one of
  ``FRAMES`` with 6 or 7 objects anywhere in it (a table, a shelf):

  - a pointing shape is turned so that its whole finger (MCP -> TIP) points down the image, to the
    left or to the right (``POINT_SPREAD_DEG``), its target on that line and every other object
    at least OFF_LINE_DEG off it. The answer wanted is the target. The DIP -> TIP segment alone,
    two MediaPipe landmarks a few pixels apart, may point elsewhere: reading the finger is the
    model's job;
  - a not-pointing shape is turned any way, with one object on one of the index finger's lines
    through its tip (``LINES``: from the DIP, the PIP, the MCP or the wrist), taken in turn by row
    number, or on none, so that no single line gives the case away. The answer wanted is "not
    pointing".

  Each case carries its recorder, class, family (``recorders.py``), line or direction as tags;
  ``evaluate`` scores each model only on recorders it did not learn from. Rows labelled pointing
  that show no pointing shape and not-pointing rows that show the index alone
  (``HandShapes.shows_class``) are left out, or tagged ``unclean``.

- **real photos** (:func:`photo_cases`): MediaPipe on the photos of ``shared/data/images/hands``
  (``labels.csv``: ``not_pointing`` fists and open hands, ``index_up`` fingers held up), each hand
  with several object layouts on each of its DIP -> TIP and MCP -> TIP lines: one object on the
  line, four at least 25° off it. ``not_pointing`` hands should answer "not pointing"; an
  ``index_up`` hand points, at the object on its line.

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

from app.features import INDEX_DIP, INDEX_MCP, INDEX_PIP, INDEX_TIP, WRIST, relation_angles
from model_export.dataset import HandRecord, ObjectRecord, Sample
from model_export.recorders import INDEX_WITH_OTHERS, TOWARDS_CAMERA
from model_export.shapes import HandShapes

Array = npt.NDArray[np.float64]

FRAME = (700, 950)  # (width, height) of the real tabletop frames
OFF_LINE_DEG = 25.0  # every object but the one on the line lies at least this far off it
MIDDLE_MCP = 9


@dataclass(frozen=True)
class CaseGeometry:
    """Where the hand and the objects go in a frame of ``size`` (fractions of it)."""

    size: tuple[int, int] = FRAME
    palm: tuple[float, float] = (0.07, 0.14)  # wrist -> middle MCP, of the short side
    table_y: tuple[float, float] = (0.05, 0.95)  # where objects stand: a table, a shelf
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
    direction: Array | None,
    count: int,
) -> list[Array] | None:
    """``first`` and ``count - 1`` more object centres, spaced, off the hand, each at least
    OFF_LINE_DEG from the line (tip, direction) unless ``direction`` is None; None when they do
    not fit."""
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
        if direction is not None and line_angle(tip, direction, c[None])[0] < OFF_LINE_DEG:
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


# the lines through the index tip that a not-pointing case puts an object on: from this landmark to
# the tip, or "off": no object on any line of the finger
LINES = {"dip": INDEX_DIP, "pip": INDEX_PIP, "mcp": INDEX_MCP, "wrist": WRIST, "off": None}
FRAMES = ((700, 950), (640, 480), (1280, 720))  # the real tabletop frames, a webcam, a robot eye
# a pointing case's finger heads this far either side of straight down the image: from the person
# across the table towards the robot, to the left and the right as a camera beside them sees it
POINT_SPREAD_DEG = 100.0


def direction_name(v: Array) -> str:
    """Where a vector heads in the image: right, down, left or up (image y grows downwards)."""
    deg = np.degrees(np.arctan2(v[1], v[0])) % 360
    return ("right", "down", "left", "up")[int(((deg + 45) % 360) // 90)]


def shape_case(
    case_id: str,
    row: Array,
    pointing: bool,
    family: str,
    line: str,
    rng: np.random.Generator,
    tags: Sequence[str] = (),
) -> Sample | None:
    """One real shape in a frame, turned any way and anywhere in it, with 6 or 7 objects anywhere
    in the frame (a table, a shelf); None if no placement was found.

    A pointing shape has its target on its whole finger's line (MCP -> TIP) and every other object
    at least OFF_LINE_DEG off it. A not-pointing shape has one object on its ``line`` (``LINES``:
    base -> TIP, or none for "off") and the others anywhere; the answer wanted is "not pointing".
    """
    size = FRAMES[int(rng.integers(len(FRAMES)))]
    geo = CaseGeometry(size=size)
    w, h = size
    short = min(w, h)
    base = INDEX_MCP if pointing else LINES[line]
    for _ in range(200):
        shape = np.array(row, dtype=np.float64)
        if rng.random() < 0.5:  # either hand
            shape[:, 0] = -shape[:, 0]
        palm = float(np.linalg.norm(shape[MIDDLE_MCP] - shape[WRIST]))
        if palm < 1e-6:
            return None
        shape = shape * (rng.uniform(*geo.palm) * short / palm)
        if pointing:  # the whole finger down, left or right (towards the robot, or aside)
            axis = shape[INDEX_TIP] - shape[INDEX_MCP]
            want = np.pi / 2 + np.deg2rad(rng.uniform(-POINT_SPREAD_DEG, POINT_SPREAD_DEG))
            shape = _rotate(shape, want - _heading(axis), shape[WRIST])
        else:  # a hand held any way round
            shape = _rotate(shape, rng.uniform(-np.pi, np.pi), shape[WRIST])
        wrist = np.array([rng.uniform(0.1, 0.9) * w, rng.uniform(0.1, 0.9) * h])
        lm = shape - shape[WRIST] + wrist
        if (lm.min(0) < 0.02 * short).any() or (lm > np.array(size) - 0.02 * short).any():
            continue
        tip = lm[INDEX_TIP]
        line_dir = tip - lm[INDEX_MCP if base is None else base]
        norm = float(np.linalg.norm(line_dir))
        if norm < 1e-6:
            continue
        line_dir = line_dir / norm
        hand_palm = float(np.linalg.norm(lm[MIDDLE_MCP] - lm[WRIST]))
        lo, hi = lm.min(0) - 0.03 * short, lm.max(0) + 0.03 * short
        count = 7 if pointing else int(rng.integers(6, 8))
        if base is None:  # nothing on the finger's lines: every object anywhere off the hand
            first = np.array([rng.uniform(0.06, 0.94) * w, rng.uniform(0.05, 0.95) * h])
        else:
            first = tip + line_dir * rng.uniform(*geo.on_line) * hand_palm
            if not (0.06 * w <= first[0] <= 0.94 * w and 0.05 * h <= first[1] <= 0.95 * h):
                continue
        if ((first >= lo) & (first <= hi)).all():
            continue  # under the hand, which would hide it
        # only a pointing case keeps the other objects off its line
        centres = _objects_around(rng, geo, lm, first, tip, line_dir if pointing else None, count)
        if centres is None:
            continue
        order = rng.permutation(count)
        centres = [centres[k] for k in order]
        target = int(np.flatnonzero(order == 0)[0]) if pointing else None
        finger = lm[INDEX_TIP] - lm[INDEX_MCP]
        all_tags = ["real_shape_check", f"family_{family}", *tags,
                    "pointing" if pointing else "resting",
                    f"points_{direction_name(finger)}" if pointing else f"line_{line}"]  # fmt: skip
        if pointing and np.linalg.norm(lm[INDEX_TIP] - lm[WRIST]) < FORESHORTENED * hand_palm:
            all_tags.append("foreshortened")
        kind = "point" if pointing else family
        return _sample(case_id, lm, centres, target, size, geo, kind, f"real:{case_id}",
                       all_tags)  # fmt: skip
    return None


NOT_POINTING_LINES = ("dip", "pip", "mcp", "wrist", "off")
# a pointing case is "foreshortened" when, on the image, its index tip lies nearer the wrist than
# this many palms (wrist to middle MCP): the finger points at or away from the camera
FORESHORTENED = 1.0


def shape_cases(
    shapes: HandShapes,
    *,
    recorders: Sequence[str] | None = None,
    pool: str | None = None,
    seed: int = 0,
    every: int = 1,
    unclean: bool = False,
) -> list[Sample]:
    """One case per row that shows its class (``HandShapes.shows_class``) of ``recorders`` (all
    when None; only the ``pool`` rows when given; only every ``every``-th row number, for a
    quick look), in row order. A not-pointing row's line is the row number's turn through
    ``NOT_POINTING_LINES``, so consecutive frames of one recording cover every line. Each case is
    tagged with its row's recorder (``recorder:NAME``) and class (``class:NAME``). With
    ``unclean``, the rows that do not show their class's shape come too, tagged ``unclean`` and
    each other tag but recorder and class prefixed ``unclean_`` (``unclean_pointing``,
    ``unclean_resting``, ...), so that they count in no group of the others."""
    ok = (shapes.shows_class | unclean) & (np.arange(len(shapes.rows)) % every == 0)
    if recorders is not None:
        ok &= np.isin(shapes.recorder, list(recorders))
    if pool is not None:
        ok &= shapes.pool == pool
    out = []
    for i in np.flatnonzero(ok):
        rng = np.random.default_rng([seed, int(i)])
        pointing = bool(shapes.pointing[i])
        line = "mcp" if pointing else NOT_POINTING_LINES[int(i) % len(NOT_POINTING_LINES)]
        fam = str(shapes.family[i])
        tags = [f"recorder:{shapes.recorder[i]}", f"class:{shapes.orig_class[i]}"]
        if fam in INDEX_WITH_OTHERS:
            tags.append("index_with_others")
        if pointing and shapes.orig_class[i] in TOWARDS_CAMERA:
            tags.append("towards_camera")
        case = shape_case(f"shape-{i}", shapes.rows[i], pointing, fam, line, rng, tags)
        if case is not None and not shapes.shows_class[i]:  # in no group of the others
            kept = ("recorder:", "class:", "real_shape_check")
            case.hands[0].tags = ["unclean", *(t if t.startswith(kept) else f"unclean_{t}"
                                               for t in case.hands[0].tags)]  # fmt: skip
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


PHOTO_LINES = ("dip", "mcp")  # the photos' layouts put their object on each line in turn


def photo_layouts(
    case_id: str,
    landmarks: Array,
    size: tuple[int, int],
    shape: str,
    handedness: str | None,
    rng: np.random.Generator,
    layouts: int,
    line: str = "dip",
) -> list[Sample]:
    """``layouts`` object layouts around one detected hand: one object on its ``line`` (base ->
    TIP: ``dip`` or ``mcp``), four at least OFF_LINE_DEG off it, all inside the photo. An
    ``index_up`` hand points: the object on its line is its target."""
    w, h = size
    short = min(w, h)
    geo = CaseGeometry(size=size, box=0.08, spacing=0.09)
    tip = landmarks[INDEX_TIP]
    direction = tip - landmarks[LINES[line]]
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
    pointing = shape == "index_up"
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
        target = int(np.flatnonzero(order == 0)[0]) if pointing else None
        tags = ["photo_check", shape, f"line_{line}", "pointing" if pointing else "resting"]
        centred = [centres[j] for j in order]
        out.append(_sample(f"{case_id}-{line}{len(out)}", landmarks, centred, target, size, geo,
                           "point" if pointing else "unknown", "real", tags,
                           handedness or "Right"))  # fmt: skip
    return out


def photo_cases(
    folder: Path, detector: Any, *, layouts: int = 5, seed: int = 0
) -> tuple[list[Sample], list[dict[str, Any]]]:
    """Every hand MediaPipe finds on the labelled photos, with ``layouts`` object layouts on each
    of ``PHOTO_LINES``; and one line per photo (file, shape, hands found)."""
    from app.hands.landmarker import read_rgb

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
            for k, line in enumerate(PHOTO_LINES):
                rng = np.random.default_rng([seed, n, j, k])
                samples += photo_layouts(f"{Path(name).stem}-h{j}", hand.landmarks,
                                         (width, height), shape, hand.handedness, rng, layouts,
                                         line)  # fmt: skip
    return samples, photos


def finger_on_object(landmarks: Array, centroids: Array, cone_deg: float = 10.0) -> bool:
    """Whether an object's centroid lies within ``cone_deg`` of the hand's finger vector (the
    feature's DIP -> TIP angle θ): what a rule reading that angle would call a target."""
    if len(centroids) == 0:
        return False
    theta = relation_angles(landmarks, centroids)
    return bool(np.degrees(theta.min()) <= cone_deg)

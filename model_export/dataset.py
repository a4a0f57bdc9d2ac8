"""Base samples: the record format, the scene split, reading and writing, and packing for training.

A base sample is one camera frame: its image size, the objects an object detector reported (in
pixels), and every hand MediaPipe would report, each with its 21 landmarks and its target (the index
of an object in ``objects``) or ``None`` when the hand points at nothing. A hand is one training
item.

On disk (``mmitf data OUT``), a folder:

- ``samples.jsonl``: one base sample per line::

    {"id": "s003-f012", "scene": 3, "frame": 12, "image": {"width": 800, "height": 600},
     "objects": [{"label": "mug", "centroid": [x, y], "box": [x0, y0, x1, y1], "spurious": false}],
     "hands": [{"handedness": "Right", "landmarks": [[x, y] x 21], "target": 4 | null,
                "kind": "point", "placement": "pointing", "shape": "sim", "tags": [...]}],
     "tags": [...]}

  ``spurious`` marks a false detection (never a target); ``kind`` is the hand shape the simulator
  posed (point, flat, relaxed, fist, open), ``placement`` where the hand is (pointing, table,
  hanging, body), ``shape`` whether the configuration is simulated or a real MediaPipe hand shape.
- ``scenes.jsonl``: one line per scene with the camera, table, person and 3D object layout.
- ``split.json``: ``{"test": [scene ids], "folds": [{"train": [...], "val": [...]}, ...],
  "extra_train": [scene ids]}``; the extra scenes (``mmitf data --extra-train-scenes N``) are
  simulated like the others but only ever trained on, in every fold.
- ``meta.json``: the generator's version, seed and configuration.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

FORMAT_VERSION = 1


@dataclass
class ObjectRecord:
    label: str
    centroid: tuple[float, float]
    box: tuple[float, float, float, float]
    spurious: bool = False


@dataclass
class HandRecord:
    handedness: str  # the person's own hand: "Right" or "Left"
    landmarks: npt.NDArray[np.float64]  # (21, 2) pixels
    target: int | None  # index into the frame's objects, None when not pointing
    kind: str = "point"
    placement: str = "pointing"
    shape: str = "sim"
    tags: list[str] = field(default_factory=list)

    @property
    def pointing(self) -> bool:
        return self.target is not None


@dataclass
class Sample:
    id: str
    scene: int
    frame: int
    width: int
    height: int
    objects: list[ObjectRecord]
    hands: list[HandRecord]
    tags: list[str] = field(default_factory=list)

    def centroids(self) -> npt.NDArray[np.float64]:
        return np.array([o.centroid for o in self.objects], dtype=np.float64).reshape(-1, 2)

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "scene": self.scene,
            "frame": self.frame,
            "image": {"width": self.width, "height": self.height},
            "objects": [
                {
                    "label": o.label,
                    "centroid": [round(float(v), 2) for v in o.centroid],
                    "box": [round(float(v), 2) for v in o.box],
                    "spurious": o.spurious,
                }
                for o in self.objects
            ],
            "hands": [
                {
                    "handedness": h.handedness,
                    "landmarks": np.round(h.landmarks, 2).tolist(),
                    "target": h.target,
                    "kind": h.kind,
                    "placement": h.placement,
                    "shape": h.shape,
                    "tags": list(h.tags),
                }
                for h in self.hands
            ],
            "tags": list(self.tags),
        }

    @staticmethod
    def from_json(d: dict[str, Any]) -> Sample:
        return Sample(
            id=d["id"],
            scene=int(d["scene"]),
            frame=int(d["frame"]),
            width=int(d["image"]["width"]),
            height=int(d["image"]["height"]),
            objects=[
                ObjectRecord(
                    label=o["label"],
                    centroid=(float(o["centroid"][0]), float(o["centroid"][1])),
                    box=(
                        float(o["box"][0]),
                        float(o["box"][1]),
                        float(o["box"][2]),
                        float(o["box"][3]),
                    ),
                    spurious=bool(o.get("spurious", False)),
                )
                for o in d["objects"]
            ],
            hands=[
                HandRecord(
                    handedness=h["handedness"],
                    landmarks=np.asarray(h["landmarks"], dtype=np.float64),
                    target=h["target"],
                    kind=h.get("kind", "point"),
                    placement=h.get("placement", "pointing"),
                    shape=h.get("shape", "sim"),
                    tags=list(h.get("tags", [])),
                )
                for h in d["hands"]
            ],
            tags=list(d.get("tags", [])),
        )


@dataclass(frozen=True)
class Split:
    """The paper's protocol: held-out test scenes, and k folds of train / validation scenes."""

    test: tuple[int, ...]
    folds: tuple[tuple[tuple[int, ...], tuple[int, ...]], ...]  # (train, val) per fold
    extra_train: tuple[int, ...] = ()  # scenes every fold may train on besides its own

    def train(self, fold: int, *, extra: bool = True) -> tuple[int, ...]:
        """The fold's training scenes, with the extra training scenes unless ``extra`` is off."""
        return self.folds[fold][0] + (self.extra_train if extra else ())

    def to_json(self) -> dict[str, Any]:
        return {
            "test": list(self.test),
            "folds": [{"train": list(tr), "val": list(va)} for tr, va in self.folds],
            "extra_train": list(self.extra_train),
        }

    @staticmethod
    def from_json(d: dict[str, Any]) -> Split:
        return Split(
            test=tuple(d["test"]),
            folds=tuple((tuple(f["train"]), tuple(f["val"])) for f in d["folds"]),
            extra_train=tuple(d.get("extra_train", ())),
        )


def make_split(
    scene_ids: Sequence[int], *, n_test: int = 6, n_folds: int = 8, seed: int = 0
) -> Split:
    """Shuffle the scenes; the first ``n_test`` are held out, the rest are cut into ``n_folds``
    validation groups; fold k trains on every other group. 30 scenes give 6 test scenes and 8 folds
    of 21 training and 3 validation scenes, as in the paper."""
    ids = list(scene_ids)
    if len(set(ids)) != len(ids):
        raise ValueError("scene ids must be unique")
    if n_test < 0 or n_folds < 1 or len(ids) < n_test + n_folds:
        raise ValueError(
            f"{len(ids)} scenes cannot give {n_test} test scenes and {n_folds} non-empty "
            "validation groups"
        )
    order = [ids[i] for i in np.random.default_rng(seed).permutation(len(ids))]
    test, rest = order[:n_test], order[n_test:]
    groups = [list(g) for g in np.array_split(np.array(rest, dtype=np.int64), n_folds)]
    folds = []
    for k, val in enumerate(groups):
        train = [s for j, g in enumerate(groups) if j != k for s in g]
        folds.append((tuple(sorted(int(s) for s in train)), tuple(sorted(int(s) for s in val))))
    return Split(test=tuple(sorted(int(s) for s in test)), folds=tuple(folds))


def write_jsonl(path: Path, rows: Iterable[dict[str, Any]]) -> None:
    with path.open("w", encoding="utf-8") as f:
        for row in rows:
            f.write(json.dumps(row, separators=(",", ":")) + "\n")


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    with path.open(encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]


def save_dataset(
    folder: Path,
    samples: Sequence[Sample],
    scenes: Sequence[dict[str, Any]],
    split: Split,
    meta: dict[str, Any],
) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    write_jsonl(folder / "samples.jsonl", (s.to_json() for s in samples))
    write_jsonl(folder / "scenes.jsonl", scenes)
    (folder / "split.json").write_text(json.dumps(split.to_json(), indent=1) + "\n")
    (folder / "meta.json").write_text(
        json.dumps({"format": FORMAT_VERSION, **meta}, indent=1) + "\n"
    )


@dataclass(frozen=True)
class Dataset:
    samples: list[Sample]
    split: Split
    meta: dict[str, Any]

    def scenes(self, ids: Iterable[int]) -> list[Sample]:
        wanted = set(ids)
        return [s for s in self.samples if s.scene in wanted]


def load_dataset(folder: Path) -> Dataset:
    folder = Path(folder)
    if not (folder / "samples.jsonl").is_file():
        raise FileNotFoundError(f"{folder} holds no samples.jsonl; write one with `mmitf data`")
    meta = json.loads((folder / "meta.json").read_text())
    if meta.get("format") != FORMAT_VERSION:
        raise ValueError(
            f"{folder}: dataset format {meta.get('format')}, expected {FORMAT_VERSION}"
        )
    samples = [Sample.from_json(d) for d in read_jsonl(folder / "samples.jsonl")]
    split = Split.from_json(json.loads((folder / "split.json").read_text()))
    return Dataset(samples=samples, split=split, meta=meta)


@dataclass(frozen=True)
class HandItems:
    """Base samples flattened to one row per hand, padded to the largest object count.

    landmarks (M, 21, 2), centroids (M, N, 2) pixels, num_objects (M,), image_size (M, 2) as
    (width, height), target (M,) the target's index or -1 when the hand points at nothing;
    sample (M,) the row's base sample index and hand (M,) its hand index there.
    """

    landmarks: npt.NDArray[np.float64]
    centroids: npt.NDArray[np.float64]
    num_objects: npt.NDArray[np.int64]
    image_size: npt.NDArray[np.float64]
    target: npt.NDArray[np.int64]
    sample: npt.NDArray[np.int64]
    hand: npt.NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.landmarks.shape[0])

    def take(self, idx: npt.ArrayLike) -> HandItems:
        """These rows (an index array: a subset, a reordering or repeats)."""
        rows = np.asarray(idx, dtype=np.int64)
        return HandItems(*(getattr(self, f.name)[rows] for f in fields(self)))

    def label_index(self) -> npt.NDArray[np.int64]:
        """The token that should score highest: the target, or the non-object token."""
        return np.where(self.target >= 0, self.target, self.num_objects)


def hand_items(samples: Sequence[Sample]) -> HandItems:
    rows = [(i, j) for i, s in enumerate(samples) for j in range(len(s.hands))]
    m = len(rows)
    n_max = max((len(s.objects) for s in samples), default=0)
    landmarks = np.zeros((m, 21, 2))
    centroids = np.zeros((m, n_max, 2))
    num_objects = np.zeros(m, dtype=np.int64)
    image_size = np.zeros((m, 2))
    target = np.full(m, -1, dtype=np.int64)
    for r, (i, j) in enumerate(rows):
        s, h = samples[i], samples[i].hands[j]
        landmarks[r] = h.landmarks
        n = len(s.objects)
        centroids[r, :n] = s.centroids()
        num_objects[r] = n
        image_size[r] = (s.width, s.height)
        if h.target is not None:
            target[r] = h.target
    idx = np.array(rows, dtype=np.int64).reshape(-1, 2)
    return HandItems(
        landmarks=landmarks,
        centroids=centroids,
        num_objects=num_objects,
        image_size=image_size,
        target=target,
        sample=idx[:, 0],
        hand=idx[:, 1],
    )

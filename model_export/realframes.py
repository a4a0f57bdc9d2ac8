"""Real tabletop frames as base samples: MediaPipe's hands on the photo, objects from annotations.

``shared/data/images/tabletop/annotations.json`` gives each frame's cubes (label, centroid, box),
whether a hand points and at which cube. Each hand MediaPipe finds becomes a hand of the sample;
in a pointing frame the target goes to the hand whose finger is best aligned with the annotated cube
(the frames show one pointing hand), and the other hands are resting.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from app.features import relation_angles
from app.hands.landmarker import HandLandmarker, read_rgb
from model_export.dataset import HandRecord, ObjectRecord, Sample
from model_export.synth import tag_sample


def load_annotations(folder: Path) -> dict[str, dict[str, object]]:
    path = Path(folder) / "annotations.json"
    if not path.is_file():
        raise FileNotFoundError(f"no annotations.json beside the frames in {folder}")
    data: dict[str, dict[str, object]] = json.loads(path.read_text())
    return data


def real_frame_paths(path: Path) -> list[Path]:
    """A frame, or every annotated frame of a folder."""
    path = Path(path)
    if path.is_dir():
        return sorted(path / name for name in load_annotations(path))
    return [path]


def real_sample(image: Path, detector: HandLandmarker) -> Sample:
    """One real frame as a base sample (scene -1)."""
    image = Path(image)
    notes = load_annotations(image.parent).get(image.name)
    if notes is None:
        raise KeyError(f"{image.name} is not in {image.parent / 'annotations.json'}")
    rgb = read_rgb(str(image))
    height, width = rgb.shape[:2]
    raw_objects = notes["objects"]
    assert isinstance(raw_objects, list)
    objects = [
        ObjectRecord(
            label=str(o["label"]),
            centroid=(float(o["centroid"][0]), float(o["centroid"][1])),
            box=tuple(float(v) for v in o["box"]),  # type: ignore[arg-type]
        )
        for o in raw_objects
    ]
    hands = [
        HandRecord(handedness=h.handedness or "Right", landmarks=h.landmarks, target=None,
                   kind="unknown", placement="unknown", shape="real")
        for h in detector.detect(rgb)
    ]  # fmt: skip
    if notes.get("pointing") and hands:
        labels = [o.label for o in objects]
        target = labels.index(str(notes["target"]))
        centroid = np.array([objects[target].centroid])
        angles = [float(relation_angles(h.landmarks, centroid)[0]) for h in hands]
        hands[int(np.argmin(angles))].target = target
    sample = Sample(
        id=image.stem, scene=-1, frame=0, width=width, height=height, objects=objects, hands=hands
    )
    return tag_sample(sample)

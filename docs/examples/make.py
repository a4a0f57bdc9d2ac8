"""Make the README tour's example frame, ``pointing.png``, and its ``objects.json``: the synthetic
hand of ``tests/data/hand_photos/demo_pointing.png`` (drawn from the simulator's skeleton by
``tests/data/hand_photos/make.py``), pointing down at a table with three cubes drawn on it, and the
cubes' boxes. Ours, synthetic: no photo from ../shared. Run from the repository root:
``python docs/examples/make.py``."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
HAND_PHOTOS = HERE.parents[1] / "tests" / "data" / "hand_photos" / "make.py"
# label, colour (BGR), box [x1, y1, x2, y2] in the 640 x 480 frame; the index finger's line
# (landmarks 5 -> 8, down and a little right) passes through the red cube
CUBES = (
    ("yellow", (40, 200, 235), (120, 380, 180, 440)),
    ("red", (50, 50, 205), (337, 375, 397, 435)),
    ("green", (70, 160, 60), (500, 360, 560, 420)),
)


def hand_frame() -> np.ndarray:
    """The demo frame, drawn exactly as ``tests/data/hand_photos/make.py`` draws it."""
    spec = importlib.util.spec_from_file_location("hand_photos_make", HAND_PHOTOS)
    assert spec is not None and spec.loader is not None
    make = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make)
    _, kind, seed, turn = make.DEMO_FRAME
    frame: np.ndarray = make.draw(kind, seed, turn, (640, 480), 70.0, (0.5, 0.35))
    return frame


def main() -> None:
    img = hand_frame()
    for _, colour, (x1, y1, x2, y2) in CUBES:
        top = int((y2 - y1) * 0.3)  # the lit top face above the front face
        cv2.rectangle(img, (x1, y1), (x2, y1 + top), tuple(min(255, c + 50) for c in colour), -1)
        cv2.rectangle(img, (x1, y1 + top), (x2, y2), colour, -1)
        cv2.rectangle(img, (x1, y1), (x2, y2), tuple(c // 2 for c in colour), 1, cv2.LINE_AA)
    cv2.imwrite(str(HERE / "pointing.png"), img)
    objects = [{"label": label, "box": list(box)} for label, _, box in CUBES]
    (HERE / "objects.json").write_text(json.dumps(objects) + "\n")


if __name__ == "__main__":
    main()

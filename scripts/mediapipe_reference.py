"""MediaPipe 0.10.21's own hands on the shared real photos, as the reference the service's hand
path is tested against (``tests/test_hand_tracking.py``): ``tests/data/mediapipe_landmarks.json``.

The service runs MediaPipe's two hand models on ONNX Runtime (``app/hands/``); this records what
``mediapipe.solutions.hands`` on TFLite finds, so the tests compare with MediaPipe without
installing it (it needs numpy 1 and protobuf 4, which the service's environment cannot share).
What it writes is MediaPipe's output, not the photos: each photo's path under
``../shared/data/images``, its size, and each hand's label (MediaPipe's own, for a mirrored
selfie) and 21 landmarks in pixels. Run it again only when the photos or the models change.

usage (from the repository's root, Python 3.11):
    python3.11 -m venv /tmp/mp && /tmp/mp/bin/pip install mediapipe==0.10.21 numpy==1.26.4 \\
        protobuf==4.25.9 jax==0.7.1 jaxlib==0.7.1 opencv-contrib-python==4.11.0.86 \\
        matplotlib==3.11.2
    /tmp/mp/bin/python scripts/mediapipe_reference.py
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import mediapipe as mp

ROOT = Path(__file__).resolve().parents[1]
IMAGES = ROOT.parent / "shared" / "data" / "images"
OUT = ROOT / "tests" / "data" / "mediapipe_landmarks.json"
TRACKED = "tabletop/frame15.jpg"  # two hands, followed over TRACKED_FRAMES frames in video mode
TRACKED_FRAMES = 4


def photos() -> list[Path]:
    hands, tabletop = IMAGES / "hands", IMAGES / "tabletop"
    return sorted(hands.glob("*.jpg")) + sorted(tabletop.glob("frame*.jpg"))


def hands_of(result, width: int, height: int) -> list[dict]:
    labels = [c.classification[0].label for c in result.multi_handedness or []]
    return [
        {
            "label": label,
            "landmarks": [[round(p.x * width, 4), round(p.y * height, 4)] for p in lm.landmark],
        }
        for lm, label in zip(result.multi_hand_landmarks or [], labels, strict=True)
    ]


def main() -> None:
    static = {}
    with mp.solutions.hands.Hands(
        static_image_mode=True, max_num_hands=2, min_detection_confidence=0.3
    ) as graph:
        for path in photos():
            rgb = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
            h, w = rgb.shape[:2]
            static[path.relative_to(IMAGES).as_posix()] = {
                "size": [w, h],
                "hands": hands_of(graph.process(rgb), w, h),
            }
    rgb = cv2.cvtColor(cv2.imread(str(IMAGES / TRACKED)), cv2.COLOR_BGR2RGB)
    h, w = rgb.shape[:2]
    with mp.solutions.hands.Hands(
        static_image_mode=False, max_num_hands=4, min_detection_confidence=0.3
    ) as graph:
        frames = [hands_of(graph.process(rgb), w, h) for _ in range(TRACKED_FRAMES)]
    doc = {
        "made_by": f"scripts/mediapipe_reference.py, mediapipe {mp.__version__}",
        "static": {
            "options": "static_image_mode, max_num_hands=2, min_detection_confidence=0.3",
            "photos": static,
        },
        "video": {
            "options": "video mode, max_num_hands=4, min_detection_confidence=0.3",
            "photo": TRACKED,
            "frames": frames,
        },
    }
    OUT.write_text(json.dumps(doc, indent=1) + "\n")
    print(
        f"{OUT.relative_to(ROOT)}: {len(static)} photos, "
        f"{sum(len(p['hands']) for p in static.values())} hands"
    )


if __name__ == "__main__":
    main()

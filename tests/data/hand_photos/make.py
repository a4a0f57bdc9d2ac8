"""Make the synthetic stand-in for ``shared/data/images/hands``: hands drawn from the simulator's
kinematic skeleton (``model_export/hand.py``), skin-coloured on a plain background, which
MediaPipe's real hand model finds as it finds a photographed hand. ``labels.csv`` has the real
folder's columns. Run from the repository root: ``python tests/data/hand_photos/make.py``."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np

from model_export.hand import sample_pose, skeleton

HERE = Path(__file__).resolve().parent
SIZE = (800, 600)  # the real photos' size
FINGERS = [(1, 2), (2, 3), (3, 4), (5, 6), (6, 7), (7, 8), (9, 10), (10, 11), (11, 12),
           (13, 14), (14, 15), (15, 16), (17, 18), (18, 19), (19, 20)]  # fmt: skip
PHOTOS = (  # file, shape drawn, seed, the label a person gives it
    ("open_palm.png", "open", 0, "not_pointing"),
    ("fist.png", "fist", 0, "not_pointing"),
    ("index_up.png", "point", 0, "index_up"),
)


def draw(
    kind: str,
    seed: int,
    turn_deg: float = 0.0,
    size: tuple[int, int] = SIZE,
    palm: float = 120.0,
    wrist: tuple[float, float] = (0.5, 0.72),
) -> np.ndarray:
    """A right hand's palm seen from the front, fingers up, a forearm below it; turned by
    ``turn_deg`` clockwise in the image about its wrist (at ``wrist``, a share of ``size``)."""
    local = skeleton(sample_pose(kind, np.random.default_rng(seed)))
    t = np.deg2rad(turn_deg)
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    pts = np.stack([local[:, 0], -local[:, 1]], 1) * palm @ rot.T
    pts += [size[0] * wrist[0], size[1] * wrist[1]]
    depth = local[:, 2]
    img = np.full((size[1], size[0], 3), (200, 205, 210), np.uint8)
    skin = np.array([120, 160, 215], dtype=np.float64)  # BGR
    # the forearm, to the image's edge (upright: the bottom edge, as the committed photos have it)
    reach = size[1] - pts[0, 1] if turn_deg == 0 else 2.0 * max(size)
    elbow = pts[0] + rot @ np.array([0.0, 1.0]) * reach
    cv2.line(img, tuple(pts[0].astype(int)), tuple(elbow.astype(int)), tuple(skin.tolist()),
             int(palm * 0.55), cv2.LINE_AA)  # fmt: skip
    hull = cv2.convexHull(pts[[0, 1, 2, 5, 9, 13, 17]].astype(np.int32))
    cv2.fillConvexPoly(img, hull, tuple(skin.tolist()), cv2.LINE_AA)
    width = int(palm * 0.2)
    for a, b in sorted(FINGERS, key=lambda ab: -(depth[ab[0]] + depth[ab[1]])):  # far ones first
        shade = tuple((skin * (0.85 + 0.15 * np.clip(1 - depth[b], 0, 1))).tolist())
        cv2.line(img, tuple(pts[a].astype(int)), tuple(pts[b].astype(int)), shade, width,
                 cv2.LINE_AA)  # fmt: skip
        cv2.circle(img, tuple(pts[b].astype(int)), width // 2, shade, -1, cv2.LINE_AA)
    return cv2.GaussianBlur(img, (5, 5), 1.5)


# The browser test's camera (tests/test_demo.py): a hand pointing down and a little left at the
# table in a 640 x 480 frame.
DEMO_FRAME = ("demo_pointing.png", "point", 0, 160.0)


def main() -> None:
    name, kind, seed, turn = DEMO_FRAME
    cv2.imwrite(str(HERE / name), draw(kind, seed, turn, (640, 480), 70.0, (0.5, 0.35)))
    rows = []
    for name, kind, seed, label in PHOTOS:
        cv2.imwrite(str(HERE / name), draw(kind, seed))
        rows.append({"file": name, "dataset_class": f"synthetic-{kind}", "shape": label})
    with (HERE / "labels.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["file", "dataset_class", "shape"])
        writer.writeheader()
        writer.writerows(rows)


if __name__ == "__main__":
    main()

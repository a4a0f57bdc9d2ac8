"""The geometry of MediaPipe's hand tracking, in numpy: what goes around its two models.

Written from the models' published behaviour (MediaPipe's hand tracking graphs, the model card's
inputs and outputs) and checked against mediapipe 0.10.21 on real photos and frames
(``tests/test_hand_tracking.py``):

- the palm detector sees the whole frame letterboxed into 192 × 192 (RGB in [0, 1], black bars);
  its 2016 outputs are offsets from SSD anchors (:func:`palm_anchors`), decoded to a box and seven
  keypoints each (:func:`decode_palms`), their scores a sigmoid; boxes that overlap (IoU > 0.3)
  are merged into their score-weighted mean (:func:`weighted_nms`);
- a palm gives the hand's region (:func:`palm_region`): a square around the palm box, 2.6 times
  its size, shifted half a size towards the fingers, rotated so that the wrist → middle finger
  line points up;
- the landmark model sees that region cropped and rotated to 224 × 224 (:func:`crop_matrix`); its
  21 landmarks, in the crop's pixels, are projected back into the frame (:func:`project`);
- in a video, the next frame's region comes from this frame's landmarks (:func:`landmarks_region`:
  the wrist and the fingers' lower joints, 2 times their rotated bounding box, shifted a tenth
  towards the fingers), and a palm whose region overlaps a tracked one (IoU > 0.5, the boxes
  without their rotation) gives way to it (:func:`associate`).

Rectangles are in the frame's pixels (MediaPipe keeps them normalised; the results are equal).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import numpy.typing as npt

PALM_SIZE, LANDMARK_SIZE = 192, 224
_PALM_NMS_IOU = 0.3
_TRACK_IOU = 0.5
# the landmarks a tracked region is made of: the wrist, the thumb's CMC, MCP and IP, and the other
# fingers' MCP and PIP joints (stable from frame to frame, unlike the tips)
_REGION_LANDMARKS = [0, 1, 2, 3, 5, 6, 9, 10, 13, 14, 17, 18]

FloatArray = npt.NDArray[np.float32]


@dataclass(frozen=True)
class Region:
    """A rotated rectangle in a frame: centre and size in pixels, rotation in radians (clockwise
    on the image, whose y axis points down)."""

    cx: float
    cy: float
    width: float
    height: float
    rotation: float = 0.0

    def transformed(self, scale: float, shift_y: float) -> Region:
        """MediaPipe's ``RectTransformationCalculator`` with ``square_long``: shifted by
        ``shift_y`` of its height along its own y axis, squared to its long side, scaled."""
        dx, dy = (
            -self.height * shift_y * math.sin(self.rotation),
            self.height * shift_y * math.cos(self.rotation),
        )
        side = max(self.width, self.height) * scale
        return Region(self.cx + dx, self.cy + dy, side, side, self.rotation)

    def iou(self, other: Region) -> float:
        """Intersection over union of the two boxes, their rotations left out."""
        ax0, ax1 = self.cx - self.width / 2, self.cx + self.width / 2
        ay0, ay1 = self.cy - self.height / 2, self.cy + self.height / 2
        bx0, bx1 = other.cx - other.width / 2, other.cx + other.width / 2
        by0, by1 = other.cy - other.height / 2, other.cy + other.height / 2
        w, h = min(ax1, bx1) - max(ax0, bx0), min(ay1, by1) - max(ay0, by0)
        if w <= 0 or h <= 0:
            return 0.0
        inter = w * h
        return inter / (self.width * self.height + other.width * other.height - inter)


def normalize_radians(angle: float) -> float:
    return angle - 2 * math.pi * math.floor((angle + math.pi) / (2 * math.pi))


def _rotation(start: npt.NDArray[np.float64], end: npt.NDArray[np.float64]) -> float:
    """The rotation that turns the ``start`` → ``end`` line (pixels) to point up."""
    return normalize_radians(math.pi / 2 - math.atan2(-(end[1] - start[1]), end[0] - start[0]))


# -- the palm detector


@lru_cache(maxsize=1)
def palm_anchors() -> FloatArray:
    """The detector's 2016 anchor centres in [0, 1] of its input, (2016, 2): MediaPipe's
    ``SsdAnchorsCalculator`` for this model (strides 8, 16, 16, 16; two anchors per layer and
    cell; a fixed anchor size of 1, so only the centres matter)."""
    centres = []
    for stride, per_cell in ((8, 2), (16, 6)):  # the three stride-16 layers share a grid
        cells = PALM_SIZE // stride
        ys, xs = np.meshgrid(np.arange(cells), np.arange(cells), indexing="ij")
        grid = np.stack([(xs + 0.5) / cells, (ys + 0.5) / cells], axis=-1).reshape(-1, 2)
        centres.append(np.repeat(grid, per_cell, axis=0))
    anchors: npt.NDArray[np.float32] = np.concatenate(centres).astype(np.float32)
    return anchors


@dataclass(frozen=True)
class Palm:
    """A palm in a frame: its box (x0, y0, x1, y1) and 7 keypoints (7, 2), pixels; its score."""

    box: npt.NDArray[np.float64]
    keypoints: npt.NDArray[np.float64]
    score: float


def letterbox_matrix(width: int, height: int) -> npt.NDArray[np.float64]:
    """The affine map from the detector's input pixels to the frame's: the frame scaled to fit
    192 × 192 and centred (what ``cv2.warpAffine`` with ``WARP_INVERSE_MAP`` takes)."""
    side = max(width, height)
    s = side / PALM_SIZE
    return np.array([[s, 0.0, (width - side) / 2], [0.0, s, (height - side) / 2]])


def decode_palms(
    boxes: FloatArray, scores: FloatArray, min_score: float, width: int, height: int
) -> list[Palm]:
    """One image's raw outputs ((2016, 18) and (2016, 1)) as palms in the frame, above
    ``min_score``, merged by :func:`weighted_nms`, best first."""
    logits = np.clip(scores[:, 0], -100.0, 100.0)
    prob = 1.0 / (1.0 + np.exp(-logits))
    keep = np.flatnonzero(prob >= min_score)
    if keep.size == 0:
        return []
    anchors = palm_anchors()[keep].astype(np.float64)
    raw = boxes[keep].astype(np.float64) / PALM_SIZE
    centre = raw[:, 0:2] + anchors
    half = raw[:, 2:4] / 2
    rects = np.concatenate([centre - half, centre + half], axis=1)  # in [0, 1] of the input
    points = raw[:, 4:18].reshape(-1, 7, 2) + anchors[:, None, :]
    merged = weighted_nms(rects, points, prob[keep].astype(np.float64))
    side = max(width, height)
    offset = np.array([(width - side) / 2, (height - side) / 2])
    return [
        Palm(r.reshape(2, 2) * side + offset, k * side + offset, s) for r, k, s in merged
    ]  # [0, 1] of the letterboxed square -> frame pixels


def weighted_nms(
    rects: npt.NDArray[np.float64], points: npt.NDArray[np.float64], scores: npt.NDArray[np.float64]
) -> list[tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], float]]:
    """MediaPipe's weighted non-maximum suppression: the best remaining box takes every box
    that overlaps it by IoU > 0.3 (itself included) and becomes their score-weighted mean (box
    and keypoints), keeping its own score."""
    order = np.argsort(-scores, kind="stable")
    area = (rects[:, 2] - rects[:, 0]) * (rects[:, 3] - rects[:, 1])
    out = []
    while order.size:
        top = order[0]
        x0 = np.maximum(rects[top, 0], rects[order, 0])
        y0 = np.maximum(rects[top, 1], rects[order, 1])
        x1 = np.minimum(rects[top, 2], rects[order, 2])
        y1 = np.minimum(rects[top, 3], rects[order, 3])
        inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
        union = area[top] + area[order] - inter
        iou = np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)
        group = order[iou > _PALM_NMS_IOU]
        if group.size == 0:  # a degenerate box: it stands alone
            group = order[:1]
        w = scores[group] / scores[group].sum()
        out.append(
            (
                (rects[group] * w[:, None]).sum(axis=0),
                (points[group] * w[:, None, None]).sum(axis=0),
                float(scores[top]),
            )
        )
        order = order[~np.isin(order, group)]
    return out


def palm_region(palm: Palm) -> Region:
    """The hand's region from its palm: MediaPipe's ``PalmDetectionDetectionToRoi`` (rotation
    from keypoint 0, the wrist, to 2, the middle finger's base; 2.6 times the box, shifted
    half of it towards the fingers, square)."""
    (x0, y0), (x1, y1) = palm.box
    rotation = _rotation(palm.keypoints[0], palm.keypoints[2])
    box = Region((x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0, rotation)
    return box.transformed(scale=2.6, shift_y=-0.5)


# -- the landmark model


def crop_matrix(region: Region, size: int = LANDMARK_SIZE) -> npt.NDArray[np.float64]:
    """The affine map from the landmark model's input pixels to the frame's, for ``region``
    (its corners land on the input's corners, as MediaPipe's crop places them)."""
    c, s = math.cos(region.rotation), math.sin(region.rotation)
    rot = np.array([[c, -s], [s, c]])
    linear = rot @ np.diag([region.width / size, region.height / size])
    origin = np.array([region.cx, region.cy]) - rot @ np.array([region.width, region.height]) / 2
    return np.concatenate([linear, origin[:, None]], axis=1)


def project(points: npt.NDArray[np.float64], region: Region) -> npt.NDArray[np.float64]:
    """Landmarks in the crop's pixels (21, 2) back into the frame's (MediaPipe's
    ``LandmarkProjectionCalculator``)."""
    m = crop_matrix(region)
    return np.asarray(points @ m[:, :2].T + m[:, 2], dtype=np.float64)


def landmarks_region(landmarks: npt.NDArray[np.float64]) -> Region:
    """The next frame's region of a hand from its landmarks (pixels): MediaPipe's
    ``HandLandmarksToRectCalculator`` on the stable joints, then 2 times, shifted a tenth
    towards the fingers, square."""
    pts = landmarks[_REGION_LANDMARKS]
    # from the wrist to the mean of the middle finger's MCP and the mean of index and ring MCPs
    across = (pts[4] + pts[8]) / 2
    rotation = _rotation(pts[0], (across + pts[6]) / 2)
    centre = (pts.max(axis=0) + pts.min(axis=0)) / 2
    c, s = math.cos(-rotation), math.sin(-rotation)
    local = (pts - centre) @ np.array([[c, s], [-s, c]])  # rotated by -rotation
    lo, hi = local.min(axis=0), local.max(axis=0)
    mid = (lo + hi) / 2
    c, s = math.cos(rotation), math.sin(rotation)
    cx = mid[0] * c - mid[1] * s + centre[0]
    cy = mid[0] * s + mid[1] * c + centre[1]
    box = Region(float(cx), float(cy), float(hi[0] - lo[0]), float(hi[1] - lo[1]), rotation)
    return box.transformed(scale=2.0, shift_y=-0.1)


def associate(palms: list[Region], tracked: list[Region]) -> list[Region]:
    """MediaPipe's ``AssociationNormRectCalculator``: the palms' regions, less any that overlaps
    a tracked hand's region by IoU > 0.5, then the tracked ones (they win: a hand keeps the
    region its landmarks gave it)."""
    kept = list(palms)
    for region in tracked:
        kept = [r for r in kept if r.iou(region) <= _TRACK_IOU]
        kept.append(region)
    return kept

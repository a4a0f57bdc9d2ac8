"""MediaPipe's two hand models on ONNX Runtime (``weights/hands/``, made by ``mmitf hands export``),
with the preprocessing and decoding around each: a list of frames (or of crops) in, one result
each out. These are the functions the service's batching queues run (:mod:`app.hands.batched`)
and the command line's landmarker calls (:mod:`app.hands.landmarker`).

Handedness: MediaPipe labels hands as if the image were a mirrored selfie. A robot's camera frame
is not mirrored, so the label is swapped: we report the hand the way the person in the image would
name their own (checked on ``shared/data/images/tabletop/frame1.jpg``: the person faces the
camera and points with their right hand, on the image's left; MediaPipe calls it "Left").
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from app.hands.geometry import (
    LANDMARK_SIZE,
    PALM_SIZE,
    Palm,
    Region,
    crop_matrix,
    decode_palms,
    letterbox_matrix,
    project,
)
from app.inference.engine import CPU, check_files, make_session, resolve_providers

SETS = {1: "full", 0: "lite"}  # MMITF_HAND_MODEL_COMPLEXITY -> the models exported as that set
Image = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class DetectedHand:
    landmarks: npt.NDArray[np.float64]  # (21, 2) pixels
    handedness: str | None  # the person's own hand, "Left" or "Right"
    score: float  # the handedness confidence
    # the hand's metric shape (21, 3): MediaPipe's world landmarks, metres, origin at the hand's
    # centre, x right and y down on the image, z away from the camera as the crop sees it
    shape: npt.NDArray[np.float64] | None = None


@dataclass(frozen=True)
class Reading:
    """The landmark model on one region: landmarks in the frame's pixels (21, 2), the hand's
    presence score, MediaPipe's score for its label "Left" (a mirrored image's left), and the
    hand's metric shape (21, 3), turned as the region is (:func:`world_shape`)."""

    landmarks: npt.NDArray[np.float64]
    presence: float
    left: float
    shape: npt.NDArray[np.float64] | None = None

    def hand(self) -> DetectedHand:
        mirrored_left = self.left >= 0.5
        return DetectedHand(
            self.landmarks,
            "Right" if mirrored_left else "Left",  # the person's own hand (module docstring)
            self.left if mirrored_left else 1.0 - self.left,
            self.shape,
        )


def world_shape(world: npt.NDArray[np.float64], region: Region) -> npt.NDArray[np.float64]:
    """The landmark model's world landmarks (21, 3) with x and y turned by the region's rotation,
    as the crop was (MediaPipe's ``WorldLandmarkProjectionCalculator``): the shape's x and y
    then run along the frame's."""
    c, s = math.cos(region.rotation), math.sin(region.rotation)
    out = world.copy()
    out[:, 0] = c * world[:, 0] - s * world[:, 1]
    out[:, 1] = s * world[:, 0] + c * world[:, 1]
    return out


class HandModelsError(RuntimeError):
    """``weights/hands/`` cannot be served; the message says what to do."""


_REMEDY = (
    "re-export them with `mmitf hands export` (the hands-export extra) or restore weights/hands/ "
    "from the release"
)


class HandModels:
    """The two ONNX Runtime sessions, and the preprocessing and decoding around each: the
    functions the batching queues run (a list of frames or crops in, one result each out)."""

    def __init__(
        self,
        folder: Path,
        *,
        complexity: int = 1,
        min_score: float = 0.3,
        threads: int = 1,
        optimize: bool = True,
        providers: Sequence[str] = (CPU,),
    ) -> None:
        manifest_path = Path(folder) / "manifest.json"
        try:
            manifest = json.loads(manifest_path.read_text())
            files = {
                name: entry
                for name, entry in manifest["files"].items()
                if entry["set"] == SETS[complexity]
            }
            by_role = {entry["role"]: name for name, entry in files.items()}
            palm, landmark = by_role["palm"], by_role["landmark"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise HandModelsError(
                f"{manifest_path} does not list the {SETS[complexity]} hand models "
                f"(MMITF_HAND_MODEL_COMPLEXITY={complexity}): {exc}; {_REMEDY}"
            ) from exc
        check_files(Path(folder), files, HandModelsError, str(manifest_path), _REMEDY)
        options: dict[str, Any] = {
            "threads": threads,
            "optimize": optimize,
            "providers": resolve_providers(providers),  # MMITF_EXECUTION_PROVIDERS, as the models'
        }
        self.palm = make_session(Path(folder) / palm, **options)
        self.landmark = make_session(Path(folder) / landmark, **options)
        self.min_score = min_score
        self.files = [palm, landmark]
        self.providers: list[str] = list(self.palm.get_providers())

    def palms(self, frames: Sequence[Image]) -> list[list[Palm]]:
        """Each frame's palms, best first."""
        import cv2

        inputs = np.empty((len(frames), PALM_SIZE, PALM_SIZE, 3), dtype=np.float32)
        for i, rgb in enumerate(frames):
            h, w = rgb.shape[:2]
            square = cv2.warpAffine(
                rgb,
                letterbox_matrix(w, h),
                (PALM_SIZE, PALM_SIZE),
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=(0, 0, 0),
            )
            np.multiply(square, np.float32(1 / 255), out=inputs[i])
        boxes, scores = self.palm.run(None, {self.palm.get_inputs()[0].name: inputs})
        return [
            decode_palms(boxes[i], scores[i], self.min_score, rgb.shape[1], rgb.shape[0])
            for i, rgb in enumerate(frames)
        ]

    def landmarks(self, crops: Sequence[tuple[Image, Region]]) -> list[Reading]:
        """The landmark model on each (frame, region)."""
        import cv2

        inputs = np.empty((len(crops), LANDMARK_SIZE, LANDMARK_SIZE, 3), dtype=np.float32)
        for i, (rgb, region) in enumerate(crops):
            crop = cv2.warpAffine(
                rgb,
                crop_matrix(region),
                (LANDMARK_SIZE, LANDMARK_SIZE),
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_REPLICATE,
            )
            np.multiply(crop, np.float32(1 / 255), out=inputs[i])
        landmarks, presence, left, world = self.landmark.run(
            None, {self.landmark.get_inputs()[0].name: inputs}
        )
        points = landmarks.reshape(len(crops), 21, 3)[:, :, :2].astype(np.float64)
        shapes = world.reshape(len(crops), 21, 3).astype(np.float64)
        return [
            Reading(
                project(points[i], region),
                float(presence[i, 0]),
                float(left[i, 0]),
                world_shape(shapes[i], region),
            )
            for i, (_rgb, region) in enumerate(crops)
        ]

"""Hands in frames on ONNX Runtime: MediaPipe's palm detector and hand landmark model, exported to
``weights/hands/`` (``mmitf hands export``, :mod:`model_export.hand_models`), with the tracking
MediaPipe's hand graph does around them (:mod:`app.vision.hand_geometry`).

A photo runs the palm detector, then the landmark model on each palm's region. A stream keeps a
:class:`Track`: each frame's landmarks give the next frame's regions, so a tracked hand costs one
landmark run a frame, and the palm detector looks for more hands only while fewer than
``max_hands`` are tracked, on every ``palm_every``-th frame (every frame with none tracked, so a
first hand is found on the frame it appears in; 1 is MediaPipe's own way). A frame on which a
tracked hand is lost while the palm detector did not look is looked at again with it, so no hand
MediaPipe's way would find on that frame is missed. A hand is kept when the landmark model's
presence score is at least ``min_presence`` (MediaPipe's ``min_tracking_confidence``, 0.5).

How the models run is the caller's (:class:`ModelRunner`): one request at a time in the calling
thread (:class:`DirectRunner`, the command line and training), or through the service's batching
queues, where every stream's and request's crops that are ready together form one batch
(:class:`app.vision.hand_batches.BatchedRunner`).

Handedness: MediaPipe labels hands as if the image were a mirrored selfie. A robot's camera frame
is not mirrored, so the label is swapped: we report the hand the way the person in the image would
name their own (checked on ``shared/data/images/tabletop/frame1.jpg``: the person faces the
camera and points with their right hand, on the image's left; MediaPipe calls it "Left").
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from app.inference.engine import CPU, check_files, make_session, resolve_providers
from app.vision.hand_geometry import (
    LANDMARK_SIZE,
    PALM_SIZE,
    Palm,
    Region,
    associate,
    crop_matrix,
    decode_palms,
    landmarks_region,
    letterbox_matrix,
    palm_region,
    project,
)

MIN_PRESENCE = 0.5  # MediaPipe's default min_tracking_confidence, which the service keeps
SETS = {1: "full", 0: "lite"}  # MMITF_HAND_MODEL_COMPLEXITY -> the models exported as that set
Image = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class DetectedHand:
    landmarks: npt.NDArray[np.float64]  # (21, 2) pixels
    handedness: str | None  # the person's own hand, "Left" or "Right"
    score: float  # the handedness confidence


@dataclass(frozen=True)
class Reading:
    """The landmark model on one region: landmarks in the frame's pixels (21, 2), the hand's
    presence score, and MediaPipe's score for its label "Left" (a mirrored image's left)."""

    landmarks: npt.NDArray[np.float64]
    presence: float
    left: float

    def hand(self) -> DetectedHand:
        mirrored_left = self.left >= 0.5
        return DetectedHand(
            self.landmarks,
            "Right" if mirrored_left else "Left",  # the person's own hand (module docstring)
            self.left if mirrored_left else 1.0 - self.left,
        )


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
        landmarks, presence, left, _world = self.landmark.run(
            None, {self.landmark.get_inputs()[0].name: inputs}
        )
        points = landmarks.reshape(len(crops), 21, 3)[:, :, :2].astype(np.float64)
        return [
            Reading(project(points[i], region), float(presence[i, 0]), float(left[i, 0]))
            for i, (_rgb, region) in enumerate(crops)
        ]


class ModelRunner(Protocol):
    """How :func:`find_hands` runs the models: one frame's palms, one region's reading."""

    async def palms(self, rgb: Image, deadline: float | None) -> list[Palm]: ...
    async def landmarks(self, rgb: Image, region: Region, deadline: float | None) -> Reading: ...


class DirectRunner:
    """The models in the calling thread, one input at a time."""

    def __init__(self, models: HandModels) -> None:
        self.models = models

    async def palms(self, rgb: Image, deadline: float | None) -> list[Palm]:
        return self.models.palms([rgb])[0]

    async def landmarks(self, rgb: Image, region: Region, deadline: float | None) -> Reading:
        return self.models.landmarks([(rgb, region)])[0]


@dataclass
class Track:
    """What :func:`find_hands` keeps from frame to frame: a stream's hands (module docstring);
    with ``follows=False``, only its settings and counts (every frame is a new photo)."""

    max_hands: int
    palm_every: int = 1
    regions: list[Region] = field(default_factory=list)  # from the last frame's landmarks
    without_palm: int = 0  # frames since the palm detector was last let look
    frames: int = 0
    palm_frames: int = 0  # frames on which the palm detector ran and found a palm
    follows: bool = True  # False: every frame is a new photo (MMITF_STREAM_TRACKING off)

    def __post_init__(self) -> None:
        if self.palm_every < 1:
            raise ValueError(f"palm_every must be at least 1, got {self.palm_every}")


async def find_hands(
    runner: ModelRunner,
    rgb: Image,
    track: Track,
    deadline: float | None = None,
    min_presence: float = MIN_PRESENCE,
) -> list[DetectedHand]:
    """The hands in an RGB frame (H, W, 3), uint8: a stream's next frame (``track`` follows its
    hands and is updated), or a photo's (a ``Track`` with ``follows=False``)."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected an RGB uint8 image (H, W, 3), got {rgb.dtype} {rgb.shape}")
    max_hands, tracked = track.max_hands, track.regions
    allowed = not tracked or track.without_palm + 1 >= track.palm_every
    looks = allowed and len(tracked) < max_hands  # MediaPipe's own gate: enough hands tracked
    palms = await _palm_regions(runner, rgb, max_hands, deadline) if looks else []
    found_palm = bool(palms)
    regions = associate(palms, tracked)
    readings = dict(zip(regions, await _read(runner, rgb, regions, deadline), strict=True))
    kept = [r for r in regions if readings[r].presence >= min_presence]
    looked_again = False
    if not allowed and len(kept) < len(tracked) and len(tracked) < max_hands:
        # a tracked hand was lost (it moved fast, or the view changed) on a frame where the
        # palm detector did not look: look again, as MediaPipe would have; the tracked regions'
        # readings stay (the same crops give the same answers)
        palms = await _palm_regions(runner, rgb, max_hands, deadline)
        found_palm, looked_again = bool(palms), True
        regions = associate(palms, tracked)
        new = [r for r in regions if r not in readings]
        readings.update(zip(new, await _read(runner, rgb, new, deadline), strict=True))
        kept = [r for r in regions if readings[r].presence >= min_presence]
    hands = [readings[r].hand() for r in kept]
    track.without_palm = 0 if allowed or looked_again else track.without_palm + 1
    track.frames += 1
    track.palm_frames += found_palm
    if track.follows:
        track.regions = [landmarks_region(h.landmarks) for h in hands]
    return hands


async def _palm_regions(
    runner: ModelRunner, rgb: Image, max_hands: int, deadline: float | None
) -> list[Region]:
    return [palm_region(p) for p in (await runner.palms(rgb, deadline))[:max_hands]]


async def _read(
    runner: ModelRunner, rgb: Image, regions: list[Region], deadline: float | None
) -> list[Reading]:
    if len(regions) == 1:
        return [await runner.landmarks(rgb, regions[0], deadline)]
    return list(await asyncio.gather(*(runner.landmarks(rgb, r, deadline) for r in regions)))

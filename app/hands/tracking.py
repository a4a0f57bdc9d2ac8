"""The hands in a frame, found as MediaPipe's hand graph finds them: its palm detector and hand
landmark model (:mod:`app.hands.models`) and the tracking around them (:mod:`app.hands.geometry`).

A photo runs the palm detector, then the landmark model on each palm's region. A stream keeps a
:class:`HandTrack`: each frame's landmarks give the next frame's regions, so a tracked hand costs
one landmark run a frame, and the palm detector looks for more hands only while fewer than
``max_hands`` are tracked, on every ``palm_every``-th frame (every frame with none tracked, so a
first hand is found on the frame it appears in; 1 is MediaPipe's own way). A frame on which a
tracked hand is lost while the palm detector did not look is looked at again with it, so no hand
MediaPipe's way would find on that frame is missed. A hand is kept when the landmark model's
presence score is at least ``min_presence`` (MediaPipe's ``min_tracking_confidence``, 0.5).

How the models run is the caller's (:class:`ModelRunner`): one frame at a time in the calling
thread (:class:`app.hands.landmarker.HandLandmarker`, the command line and training), or through
the service's batching queues, where every stream's and request's crops that are ready together
form one batch (:class:`app.hands.batched.Hands`).
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from app.hands.geometry import Palm, Region, associate, landmarks_region, palm_region
from app.hands.models import DetectedHand, Image, Reading

MIN_PRESENCE = 0.5  # MediaPipe's default min_tracking_confidence, which the service keeps


class ModelRunner(Protocol):
    """How :func:`find_hands` runs the models: one frame's palms, one region's reading."""

    async def palms(self, rgb: Image, deadline: float | None) -> list[Palm]: ...
    async def landmarks(self, rgb: Image, region: Region, deadline: float | None) -> Reading: ...


@dataclass
class HandTrack:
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
    track: HandTrack,
    deadline: float | None = None,
    min_presence: float = MIN_PRESENCE,
) -> list[DetectedHand]:
    """The hands in an RGB frame (H, W, 3), uint8: a stream's next frame (``track`` follows its
    hands and is updated), or a photo's (a ``HandTrack`` with ``follows=False``)."""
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

"""Hands in frames one at a time, in the calling thread: :class:`HandLandmarker`, for the command
line, training and the benchmarks. The service runs the same tracking (:mod:`app.hands.tracking`)
through its batching queues (:mod:`app.hands.batched`) instead."""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

from app.hands.geometry import Palm, Region
from app.hands.models import DetectedHand, HandModels, Image, Reading
from app.hands.tracking import HandTrack, find_hands
from app.inference.engine import CPU

__all__ = ["DetectedHand", "HandLandmarker", "read_rgb"]


class HandLandmarker:
    """MediaPipe's hand models on ONNX Runtime (``weights/hands/``). ``tracking=False`` treats
    every frame as a new photo; ``tracking=True`` follows hands from frame to frame (one instance
    per video), and while it tracks a hand looks for more on every ``palm_every``-th frame."""

    def __init__(
        self,
        folder: Path | None = None,
        *,
        max_hands: int = 2,
        min_detection_confidence: float = 0.3,
        model_complexity: int = 1,
        tracking: bool = False,
        palm_every: int = 1,
        providers: Sequence[str] = (CPU,),
    ) -> None:
        from app.settings.inference import DEFAULT_WEIGHTS

        self.models = HandModels(
            folder or DEFAULT_WEIGHTS / "hands",
            complexity=model_complexity,
            min_score=min_detection_confidence,
            providers=providers,
        )
        self.track = HandTrack(max_hands, palm_every if tracking else 1, follows=tracking)

    @property
    def palm_every(self) -> int:
        return self.track.palm_every

    @property
    def frames(self) -> int:
        return self.track.frames

    @property
    def palm_frames(self) -> int:
        """Frames on which the palm detector ran and found a palm."""
        return self.track.palm_frames

    # how find_hands runs the models here (app.hands.tracking.ModelRunner): one input at a time
    async def palms(self, rgb: Image, deadline: float | None) -> list[Palm]:
        return self.models.palms([rgb])[0]

    async def landmarks(self, rgb: Image, region: Region, deadline: float | None) -> Reading:
        return self.models.landmarks([(rgb, region)])[0]

    def detect(self, rgb: npt.NDArray[np.uint8]) -> list[DetectedHand]:
        """Hands in an RGB image (H, W, 3), uint8."""
        return asyncio.run(find_hands(self, rgb, self.track))

    def close(self) -> None:
        """Nothing to give back (the sessions go with the object); here for ``with``."""

    def __enter__(self) -> HandLandmarker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_rgb(path: str) -> npt.NDArray[np.uint8]:
    """An image file as RGB uint8."""
    import cv2

    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"cannot read an image from {path}")
    return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)

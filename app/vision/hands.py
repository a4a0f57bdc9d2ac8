"""Hands in frames one at a time, in the calling thread: :class:`HandDetector`, for the command
line, training and the benchmarks. The service runs the same tracker (:mod:`app.vision.tracker`)
through its batching queues (:mod:`app.vision.hand_batches`) instead."""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

from app.inference.engine import CPU
from app.vision.tracker import DetectedHand, DirectRunner, HandModels, Track, find_hands

__all__ = ["DetectedHand", "HandDetector", "detector_for", "read_rgb"]


class HandDetector:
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
        from app.settings import DEFAULT_WEIGHTS

        self.models = HandModels(
            folder or DEFAULT_WEIGHTS / "hands",
            complexity=model_complexity,
            min_score=min_detection_confidence,
            providers=providers,
        )
        self._runner = DirectRunner(self.models)
        self.track = Track(max_hands, palm_every if tracking else 1, follows=tracking)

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

    def detect(self, rgb: npt.NDArray[np.uint8]) -> list[DetectedHand]:
        """Hands in an RGB image (H, W, 3), uint8."""
        return asyncio.run(find_hands(self._runner, rgb, self.track))

    def close(self) -> None:
        """Nothing to give back (the sessions go with the object); here for ``with``."""

    def __enter__(self) -> HandDetector:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def detector_for(hands: str | None = None, **options: object) -> HandDetector:
    """A :class:`HandDetector` on what ``hands`` names (``MMITF_HANDS`` when ``None``): ``onnx``,
    or ``mediapipe``, the old path's :class:`app.vision.mediapipe_hands.MediaPipeHandDetector`
    (the same constructor and ``detect``), so that ``MMITF_HANDS=mediapipe mmitf evaluate``
    scores the real photos on MediaPipe's own runtime for comparison."""
    if hands is None:
        from app.settings import Settings

        hands = Settings().hands
    if hands == "mediapipe":
        from app.vision.mediapipe_hands import MediaPipeHandDetector

        return MediaPipeHandDetector(**options)  # type: ignore[arg-type,return-value]
    return HandDetector(**options)  # type: ignore[arg-type]


def read_rgb(path: str) -> npt.NDArray[np.uint8]:
    """An image file as RGB uint8."""
    import cv2

    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"cannot read an image from {path}")
    return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)

"""The old image path, kept one release behind ``MMITF_HANDS=mediapipe`` for comparison: hand
landmarks from MediaPipe 0.10.21's own runtime (the ``mediapipe`` extra, Python 3.11 and 3.12
only). The service's path is :mod:`app.vision.tracker`, the same models on ONNX Runtime.

mediapipe 0.10.21 ships the palm detector and the landmark model inside its wheel, so this runs
with no download (``shared/FACTS.md``).

Handedness: MediaPipe labels hands as if the image were a mirrored selfie. A robot's camera frame is
not mirrored, so the label is swapped here: we report the hand the way the person in the image would
name their own hand. Checked on a real frame (``shared/data/images/tabletop/frame1.jpg``: the person
faces the camera and points with their right hand, on the image's left; legacy ``solutions.hands``
calls it "Left"; we report "Right").

It runs MediaPipe's own way, through the library's public API (``solutions.hands.Hands``): in
tracking mode its palm detector runs on every frame on which it tracks fewer hands than
``max_hands`` (``MMITF_STREAM_PALM_EVERY`` is the ONNX tracker's, :mod:`app.vision.tracker`).
"""

from __future__ import annotations

import asyncio
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from app.vision.tracker import DetectedHand, Track

if TYPE_CHECKING:
    from app.settings import Settings

_SWAP = {"Left": "Right", "Right": "Left"}


class MediaPipeHandDetector:
    """MediaPipe Hands (``solutions.hands.Hands``). ``tracking=False`` treats every frame as a
    new photo; ``tracking=True`` follows hands from frame to frame (one instance per stream)."""

    def __init__(
        self,
        *,
        max_hands: int = 2,
        min_detection_confidence: float = 0.3,
        min_tracking_confidence: float = 0.5,
        model_complexity: int = 1,
        tracking: bool = False,
    ) -> None:
        from mediapipe.python.solutions import hands as mp_hands

        self._hands: Any = mp_hands.Hands(
            static_image_mode=not tracking,
            max_num_hands=max_hands,
            model_complexity=model_complexity,
            min_detection_confidence=min_detection_confidence,
            min_tracking_confidence=min_tracking_confidence,
        )

    def detect(self, rgb: npt.NDArray[np.uint8]) -> list[DetectedHand]:
        """Hands in an RGB image (H, W, 3), uint8."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"expected an RGB uint8 image (H, W, 3), got {rgb.dtype} {rgb.shape}")
        height, width = rgb.shape[:2]
        result = self._hands.process(np.ascontiguousarray(rgb))
        labels = result.multi_handedness or []
        hands = []
        for i, lm in enumerate(result.multi_hand_landmarks or []):
            pts = np.array([[p.x * width, p.y * height] for p in lm.landmark], dtype=np.float64)
            label, score = None, 0.0
            if i < len(labels):
                cls = labels[i].classification[0]
                label, score = _SWAP.get(cls.label), float(cls.score)
            hands.append(DetectedHand(landmarks=pts, handedness=label, score=score))
        return hands

    def close(self) -> None:
        self._hands.close()
        _return_freed_memory()

    def __enter__(self) -> MediaPipeHandDetector:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@lru_cache(maxsize=1)
def _malloc_trim() -> Any:
    """glibc's ``malloc_trim``, or ``None`` elsewhere (musl, macOS)."""
    import ctypes

    try:
        return ctypes.CDLL("libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None


def _return_freed_memory() -> None:
    """Give the memory a closed MediaPipe graph freed (≈50–75 MB) back to the OS. glibc keeps
    freed memory in its arenas for reuse, so a server whose streams come and go, each with its
    own graph, levelled off near 1 GB instead of half that (``bench/stream_churn.py``). It takes
    a few ms, once per closed graph."""
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


@dataclass
class MediaPipeTrack(Track):
    """A stream's own MediaPipe graph (made on its first frame, on the engine's threads)."""

    detector: MediaPipeHandDetector | None = None
    ended: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)  # one thread in its graph


class MediaPipeHands:
    """The hands of ``MMITF_HANDS=mediapipe``: one static-mode graph for every request's photo,
    used by one thread at a time (a graph is not re-entrant), and a graph of its own for each
    stream (a stream's frames come one at a time), run on a small pool of threads."""

    name = "mediapipe"

    def __init__(self, settings: Settings) -> None:
        self.providers: list[str] = []  # MediaPipe's own runtime, not ONNX Runtime
        self.settings = settings
        self._photos = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mediapipe")
        self._streams = ThreadPoolExecutor(
            max_workers=settings.decode_threads, thread_name_prefix="mediapipe-streams"
        )
        self._photo: MediaPipeHandDetector | None = None

    def _new(self, max_hands: int, tracking: bool) -> MediaPipeHandDetector:
        s = self.settings
        return MediaPipeHandDetector(
            max_hands=max_hands,
            min_detection_confidence=s.hand_min_confidence,
            model_complexity=s.hand_model_complexity,
            tracking=tracking,
        )

    def _detect_photo(self, rgb: npt.NDArray[np.uint8]) -> list[DetectedHand]:
        if self._photo is None:
            self._photo = self._new(self.settings.max_hands, tracking=False)
        return self._photo.detect(rgb)

    def warm_up(self) -> None:
        self._detect_photo(np.zeros((64, 64, 3), dtype=np.uint8))

    async def start(self) -> None:
        pass

    async def stop(self, drain_s: float) -> None:
        pass

    def new_track(self, max_hands: int, stream: bool) -> Track:
        """A stream's own graph (made on its first frame); a photo's plain track, for the
        shared photo graph."""
        if not stream:
            return Track(max_hands, follows=False)
        return MediaPipeTrack(max_hands, follows=self.settings.stream_tracking)

    def end_track(self, track: Track) -> None:
        """A stream's graph is closed on the pool, after any frame of it still running there."""
        if isinstance(track, MediaPipeTrack):
            self._streams.submit(self._end, track)

    @staticmethod
    def _end(track: MediaPipeTrack) -> None:
        with track.lock:
            track.ended = True
            if track.detector is not None:
                track.detector.close()
                track.detector = None

    async def find(
        self, rgb: npt.NDArray[np.uint8], track: Track, deadline: float | None
    ) -> list[DetectedHand]:
        """A stream's frame on its own graph (:meth:`new_track`), a photo on the shared one."""
        loop = asyncio.get_running_loop()
        if isinstance(track, MediaPipeTrack):
            return await loop.run_in_executor(self._streams, self._stream_frame, track, rgb)
        return await loop.run_in_executor(self._photos, self._detect_photo, rgb)

    def _stream_frame(
        self, track: MediaPipeTrack, rgb: npt.NDArray[np.uint8]
    ) -> list[DetectedHand]:
        with track.lock:
            if track.ended:  # the stream has gone meanwhile
                return []
            if track.detector is None:
                track.detector = self._new(track.max_hands, tracking=track.follows)
            return track.detector.detect(rgb)

    def close(self) -> None:
        self._photos.shutdown(wait=False, cancel_futures=True)
        self._streams.shutdown(wait=False, cancel_futures=True)
        if self._photo is not None:
            self._photo.close()

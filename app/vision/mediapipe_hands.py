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

Palm detector: in tracking mode MediaPipe's graph runs its palm detector (about half of a
frame's cost, ``docs/benchmarks.md``) on every frame on which it tracks fewer hands than
``max_hands``, to look for more. Its graph is loaded here with one more gate in front of the
palm detector, fed a flag per frame: while at least one hand is tracked the detector looks for
more on every ``palm_every``-th frame only, and with none tracked on every frame, so a first hand
is found on the frame it appears in and a further one within ``palm_every - 1`` frames. A frame
on which a tracked hand is lost while the palm detector did not look is run again with it (the
hand moved too fast to follow, or the view changed), so no hand MediaPipe's own way would have
found on that frame is missed. The landmarks of a tracked hand come from its previous frame's
landmarks either way (MediaPipe keeps the tracked box over a palm detection of the same hand).
``palm_every=1`` is MediaPipe's own behaviour, and photos (``tracking=False``) run the palm
detector on every image.
"""

from __future__ import annotations

import asyncio
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from app.vision.tracker import DetectedHand, Track

if TYPE_CHECKING:
    from app.settings import Settings

_SWAP = {"Left": "Right", "Right": "Left"}


_PALM_GATE = "palm_allowed"  # the graph input added in front of the palm detector


@lru_cache(maxsize=1)
def _gated_graph() -> Any:
    """MediaPipe's hand tracking graph (the one ``solutions.hands.Hands`` loads) with a second
    gate after the one that skips the palm detector while enough hands are tracked: it passes
    the frame to the palm detector only when the ``palm_allowed`` input is true."""
    import mediapipe
    from mediapipe.framework import calculator_pb2
    from mediapipe.python.solutions import hands as mp_hands

    path = Path(mp_hands._BINARYPB_FILE_PATH)
    if not path.is_absolute():  # relative to the folder above the mediapipe package
        path = Path(mediapipe.__file__).parents[1] / path
    config = calculator_pb2.CalculatorGraphConfig()
    config.ParseFromString(path.read_bytes())
    gates = [
        n
        for n in config.node
        if n.calculator == "GateCalculator" and list(n.output_stream) == ["palm_detection_image"]
    ]
    if len(gates) != 1:  # another MediaPipe version laid the graph out differently
        raise RuntimeError(
            f"{path} has no single gate in front of the palm detector; this code knows the graph "
            "of mediapipe 0.10.21 (pyproject.toml pins it)"
        )
    gates[0].output_stream[0] = "palm_detection_image_ungated"
    gate = config.node.add()
    gate.calculator = "GateCalculator"
    gate.input_stream.extend(["palm_detection_image_ungated", f"ALLOW:{_PALM_GATE}"])
    gate.output_stream.append("palm_detection_image")
    config.input_stream.append(f"PALM_ALLOWED:{_PALM_GATE}")
    return config


def _hands_graph(**kwargs: Any) -> Any:
    """MediaPipe's ``SolutionBase`` on the gated graph, with a ``run`` that returns the outputs
    as a dict: ``SolutionBase.process`` makes a new namedtuple class on every call (≈30 µs,
    0.3–0.4 ms on a core whose caches MediaPipe has just filled, and garbage with cycles)."""
    from mediapipe.python.solution_base import SolutionBase

    class HandsGraph(SolutionBase):  # type: ignore[misc]
        def run(self, inputs: dict[str, Any]) -> dict[str, Any]:
            """``process`` (mediapipe 0.10.21) less the namedtuple: the outputs that came
            (``None`` for an empty packet)."""
            self._graph_outputs.clear()
            self._simulated_timestamp += 33333  # as process does: 30 frames/s
            for name, data in inputs.items():
                packet = self._make_packet(self._input_stream_type_info[name], data)
                self._graph.add_packet_to_input_stream(
                    stream=name, packet=packet.at(self._simulated_timestamp)
                )
            self._graph.wait_until_idle()
            return {
                name: self._get_packet_content(kind, self._graph_outputs[name])
                for name, kind in self._output_stream_type_info.items()
                if name in self._graph_outputs
            }

    return HandsGraph(**kwargs)


class MediaPipeHandDetector:
    """MediaPipe Hands. ``tracking=False`` treats every frame as a new photo; ``tracking=True``
    follows hands from frame to frame (one instance per video stream), and while it tracks a
    hand looks for more on every ``palm_every``-th frame (module docstring)."""

    def __init__(
        self,
        *,
        max_hands: int = 2,
        min_detection_confidence: float = 0.3,
        min_tracking_confidence: float = 0.5,
        model_complexity: int = 1,
        tracking: bool = False,
        palm_every: int = 1,
    ) -> None:
        from mediapipe.python.solution_base import PacketDataType

        if palm_every < 1:
            raise ValueError(f"palm_every must be at least 1, got {palm_every}")
        # what solutions.hands.Hands passes, on the graph with the palm detector's extra gate
        self._hands: Any = _hands_graph(
            graph_config=_gated_graph(),
            side_inputs={
                "model_complexity": model_complexity,
                "num_hands": max_hands,
                "use_prev_landmarks": tracking,
            },
            calculator_params={
                "palmdetectioncpu__TensorsToDetectionsCalculator.min_score_thresh": (
                    min_detection_confidence
                ),
                "handlandmarkcpu__ThresholdingCalculator.threshold": min_tracking_confidence,
            },
            outputs=["multi_hand_landmarks", "multi_handedness", "palm_detections"],
            stream_type_hints={_PALM_GATE: PacketDataType.BOOL},
        )
        self.palm_every = palm_every if tracking else 1
        self._tracked = 0  # hands found on the previous frame, which MediaPipe now tracks
        self._without_palm = 0  # frames since the palm detector was last let run
        self.frames = 0
        self.palm_frames = 0  # frames on which the palm detector ran and found a palm

    def detect(self, rgb: npt.NDArray[np.uint8]) -> list[DetectedHand]:
        """Hands in an RGB image (H, W, 3), uint8."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"expected an RGB uint8 image (H, W, 3), got {rgb.dtype} {rgb.shape}")
        height, width = rgb.shape[:2]
        image = np.ascontiguousarray(rgb)
        palm = self._tracked == 0 or self._without_palm + 1 >= self.palm_every
        self._without_palm = 0 if palm else self._without_palm + 1
        result = self._hands.run({"image": image, _PALM_GATE: palm})
        found = result.get("multi_hand_landmarks") or []
        if not palm and len(found) < self._tracked:
            # a tracked hand was lost (it moved fast, or the view changed) on a frame where the
            # palm detector did not look: the same frame again, with it, as MediaPipe would have
            self._without_palm = 0
            result = self._hands.run({"image": image, _PALM_GATE: True})
            found = result.get("multi_hand_landmarks") or []
        self.frames += 1
        self.palm_frames += result.get("palm_detections") is not None
        self._tracked = len(found)
        labels = result.get("multi_handedness") or []
        hands = []
        for i, lm in enumerate(found):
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
            palm_every=s.stream_palm_every,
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

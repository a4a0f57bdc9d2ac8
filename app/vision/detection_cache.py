"""Detections cached per scene, refreshed in the background.

The object detector takes seconds a frame on a CPU, while a table's objects rarely move; so a
scene (a websocket stream, or the ``scene`` id of ``POST /predict``) keeps its latest detections
and frames use them without waiting. A re-detection starts in the background:

- on the scene's first frame;
- when ``detector_refresh_s`` has passed since the last one (0: never by time);
- when the image *outside the hands* has changed since the frame of the last detection: more
  than ``detector_change_threshold`` of the pixels that no hand covers in either frame differ by
  more than ``CHANGE_LEVEL`` grey levels (64 x 48 thumbnails). A moved cube changes a few percent
  of them, a moving hand none, camera noise almost none.

One detection runs per scene at a time. When it completes, each new object is matched to the
previous detection by box overlap (greedy by IoU, at least ``MATCH_IOU``, same label) and keeps
that object's index; new objects get indices never used before in the scene, so a client can
follow one object over time.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:  # the pipeline owns a SceneCache; only these types are needed here
    from app.observation import FloatArray, ObservedObject
    from app.vision.object_finder import ObjectFinder

THUMB = (64, 48)  # width, height of the change-detection thumbnail
MATCH_IOU = 0.3
CHANGE_LEVEL = 24.0  # grey levels (0-255) a thumbnail pixel must change by to count
HAND_MARGIN = 0.25  # a hand's box grows by this share of its size on each side


def thumbnail(rgb: npt.NDArray[np.uint8]) -> npt.NDArray[np.float32]:
    import cv2

    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    return cv2.resize(grey, THUMB, interpolation=cv2.INTER_AREA).astype(np.float32)


def hand_mask(hands: Sequence[FloatArray], width: int, height: int) -> npt.NDArray[np.bool_]:
    """Thumbnail pixels covered by a hand (its landmarks' box, grown by ``HAND_MARGIN``)."""
    mask = np.zeros((THUMB[1], THUMB[0]), dtype=bool)
    sx, sy = THUMB[0] / width, THUMB[1] / height
    for lm in hands:
        x0, y0 = lm.min(axis=0)
        x1, y1 = lm.max(axis=0)
        mx, my = (x1 - x0) * HAND_MARGIN + 4, (y1 - y0) * HAND_MARGIN + 4
        c0, c1 = int(max(0, (x0 - mx) * sx)), int(min(THUMB[0], np.ceil((x1 + mx) * sx)))
        r0, r1 = int(max(0, (y0 - my) * sy)), int(min(THUMB[1], np.ceil((y1 + my) * sy)))
        mask[r0:r1, c0:c1] = True
    return mask


def change(
    a: npt.NDArray[np.float32],
    a_mask: npt.NDArray[np.bool_],
    b: npt.NDArray[np.float32],
    b_mask: npt.NDArray[np.bool_],
) -> float:
    """The share of the pixels no hand covers in either frame that changed by more than
    ``CHANGE_LEVEL``."""
    free = ~(a_mask | b_mask)
    if a.shape != b.shape or free.sum() < 0.1 * free.size:
        return 1.0  # another frame size, or hands everywhere: count it as changed
    return float((np.abs(a - b)[free] > CHANGE_LEVEL).mean())


def iou(a: Sequence[float], b: Sequence[float]) -> float:
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def match(
    previous: Sequence[ObservedObject], found: Sequence[ObservedObject], next_index: int
) -> tuple[list[ObservedObject], int]:
    """``found`` with stable indices: a match in ``previous`` (same label, IoU ≥ ``MATCH_IOU``,
    best pairs first) keeps its index, the rest get fresh ones. Sorted by index."""
    pairs = sorted(
        (
            (iou(p.box, f.box), pi, fi)
            for pi, p in enumerate(previous)
            for fi, f in enumerate(found)
            if p.box is not None and f.box is not None and p.label == f.label
        ),
        reverse=True,
    )
    index: dict[int, int] = {}
    used: set[int] = set()
    for overlap, pi, fi in pairs:
        if overlap < MATCH_IOU:
            break
        if fi in index or pi in used:
            continue
        index[fi] = previous[pi].index
        used.add(pi)
    out = []
    for fi, f in enumerate(found):
        if fi not in index:
            index[fi] = next_index
            next_index += 1
        out.append(dataclasses.replace(f, index=index[fi]))
    return sorted(out, key=lambda o: o.index), next_index


@dataclass
class SceneDetections:
    """One scene's detections and the background re-detection."""

    finder: ObjectFinder
    refresh_s: float
    change_threshold: float
    queries: tuple[str, ...] | None = None
    objects: list[ObservedObject] | None = None  # None until the first detection completes
    detected_at: float = 0.0
    detections: int = 0
    next_index: int = 0
    error: str | None = None  # the last detection's failure, if it failed
    _reference: tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]] | None = None
    _task: asyncio.Task[None] | None = None
    _started: float = 0.0
    _done: asyncio.Event = field(default_factory=asyncio.Event)

    @property
    def running(self) -> bool:
        return self._task is not None and not self._task.done()

    def observe(
        self,
        rgb: npt.NDArray[np.uint8],
        hands: Sequence[FloatArray],
        queries: Sequence[str] | None = None,
    ) -> list[ObservedObject] | None:
        """The scene's current objects for this frame (``None``: the first detection has not
        finished); starts a background re-detection when one is due. Never waits."""
        wanted = tuple(queries) if queries else None
        if not self.running and self._due(rgb, hands, wanted):
            self._start(rgb, hands, wanted)
        return self.objects

    async def wait(self, timeout: float | None = None) -> list[ObservedObject] | None:
        """The objects once the running (or first) detection has finished."""
        if self.running:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(asyncio.shield(self._done.wait()), timeout)
        return self.objects

    def _due(
        self,
        rgb: npt.NDArray[np.uint8],
        hands: Sequence[FloatArray],
        queries: tuple[str, ...] | None,
    ) -> bool:
        if self._reference is None or queries != self.queries:
            return True
        now = time.monotonic()
        if self.refresh_s > 0 and now - self._started >= self.refresh_s:
            return True
        if self.change_threshold <= 0:
            return False
        h, w = rgb.shape[:2]
        ref, ref_mask = self._reference
        return change(thumbnail(rgb), hand_mask(hands, w, h), ref, ref_mask) > self.change_threshold

    def _start(
        self,
        rgb: npt.NDArray[np.uint8],
        hands: Sequence[FloatArray],
        queries: tuple[str, ...] | None,
    ) -> None:
        h, w = rgb.shape[:2]
        self._reference = (thumbnail(rgb), hand_mask(hands, w, h))
        self.queries = queries
        self._started = time.monotonic()
        self._done.clear()
        self._task = asyncio.get_running_loop().create_task(self._detect(rgb.copy(), queries))

    async def _detect(self, rgb: npt.NDArray[np.uint8], queries: tuple[str, ...] | None) -> None:
        try:
            found = await self.finder.detect(rgb, queries)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # kept for the next answer; the scene keeps its old objects
            self.error = f"{type(exc).__name__}: {exc}"
        else:
            self.objects, self.next_index = match(self.objects or [], found, self.next_index)
            self.detected_at = time.monotonic()
            self.detections += 1
            self.error = None
        finally:
            self._done.set()

    def status(self) -> dict[str, Any]:
        """What a stream's answer says about the detections it used."""
        return {
            "ready": self.objects is not None,
            "running": self.running,
            "detections": self.detections,
            "age_ms": round((time.monotonic() - self.detected_at) * 1e3, 1)
            if self.objects is not None
            else None,
            "error": self.error,
        }

    def close(self) -> None:
        if self._task is not None:
            self._task.cancel()


class SceneCache:
    """The ``scene`` ids of ``POST /predict``: the most recently used ``capacity`` scenes."""

    def __init__(
        self, finder: ObjectFinder, refresh_s: float, change_threshold: float, capacity: int = 64
    ) -> None:
        self.finder = finder
        self.refresh_s, self.change_threshold = refresh_s, change_threshold
        self.capacity = capacity
        self._scenes: OrderedDict[str, SceneDetections] = OrderedDict()

    def new(self) -> SceneDetections:
        return SceneDetections(self.finder, self.refresh_s, self.change_threshold)

    def get(self, key: str) -> SceneDetections:
        scene = self._scenes.get(key)
        if scene is None:
            scene = self._scenes[key] = self.new()
            while len(self._scenes) > self.capacity:
                _, old = self._scenes.popitem(last=False)
                old.close()
        self._scenes.move_to_end(key)
        return scene

    def close(self) -> None:
        for scene in self._scenes.values():
            scene.close()
        self._scenes.clear()

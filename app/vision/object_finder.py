"""The object detector on requests' and streams' images, on a thread of its own behind an
:class:`~app.vision.lines.ImageLine` (a detection can take seconds on a CPU; it must not hold up
the hands or the event loop): :class:`ObjectFinder`."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt

from app.errors import ClientGone, InvalidInput, ServiceError, Unavailable
from app.gone import Gone
from app.observation import ObservedObject
from app.vision.lines import ImageLine
from app.vision.objects import OnnxObjectDetector


class ObjectFinder:
    """The object detector on request images, in its own thread (a detection can take seconds
    on a CPU; it must not hold up the hands or the event loop). ``detector`` is ``None`` when
    none is installed, and ``status`` says so and what to do."""

    def __init__(
        self,
        detector: OnnxObjectDetector | None,
        status: str,
        on_detect: Callable[[float], None] | None = None,
        *,
        max_waiting: int,  # MMITF_MAX_IMAGE_QUEUE
    ) -> None:
        self.detector = detector
        self.status = status
        self._on_detect = on_detect  # every detection's seconds (requests and streams)
        self.line = ImageLine("the object detector", "objects", max_waiting)

    @property
    def available(self) -> bool:
        return self.detector is not None

    def warm_up(self) -> None:
        if self.detector is not None:
            self.detector.detect(np.zeros((64, 64, 3), dtype=np.uint8))

    async def detect(
        self,
        rgb: npt.NDArray[np.uint8],
        queries: Sequence[str] | None,
        deadline: float | None = None,
        gone: Gone | None = None,
    ) -> list[ObservedObject]:
        """The detector's objects in ``rgb``, on its thread; a request's ``deadline`` bounds
        the wait (:class:`ImageLine`), the background detections of streams and scenes
        (:mod:`app.vision.detection_cache`) come without one."""
        detector = self.detector
        if detector is None:
            raise InvalidInput(
                f"this image came without `objects`, and {self.status}", code="objects_required"
            )
        t = time.perf_counter()
        try:
            found = await self.line.run(lambda: detector.detect(rgb, queries), deadline, gone)
        except (ServiceError, ClientGone):  # the line's own 503 or 504; a client gone
            raise
        except Exception as exc:  # the detector's own failure: the service stays up
            raise Unavailable(
                f"the object detector failed: {type(exc).__name__}: {exc}",
                code="detector_failed",
            ) from exc
        if self._on_detect is not None:
            self._on_detect(time.perf_counter() - t)
        return [
            ObservedObject(i, o.label, o.centroid, o.box, o.score, "detector")
            for i, o in enumerate(found)
        ]

    def close(self) -> None:
        self.line.close()

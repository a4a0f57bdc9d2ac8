"""A depth image aligned with the colour frame, and what can be read from it robustly.

Real depth has holes (0: no reading, on dark, shiny or far surfaces and in the shadow beside an
occluding edge), flying pixels (values between a finger and the table behind it, at the finger's
edge) and noise that grows with the square of the distance. A point's depth is therefore never a
single pixel: it is the nearest cluster of readings in a window around it that has the support
of a share of the window (:meth:`DepthMap.at`), so that a fingertip in front of the table reads
as the finger and not as the table, and a lone flying pixel reads as nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.errors import InvalidInput

MIN_M, MAX_M = 0.1, 10.0  # readings outside this range are no reading
MM = 0.001  # a 16-bit depth PNG's unit, as RealSense and Azure Kinect write them


def noise_m(z: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """A structured-light or stereo camera's depth noise (1 σ, metres) at depth ``z``: 1.5 mm at
    1 m, growing with z² (RealSense D400's datasheet order), never under 1 mm."""
    zz = np.asarray(z, dtype=np.float64)
    return np.asarray(np.maximum(0.001, 0.0015 * zz * zz))


@dataclass(frozen=True)
class DepthMap:
    """Depth in metres, (height, width) float32; 0 where there is no reading."""

    metres: npt.NDArray[np.float32]

    @property
    def width(self) -> int:
        return int(self.metres.shape[1])

    @property
    def height(self) -> int:
        return int(self.metres.shape[0])

    @staticmethod
    def from_png(data: bytes, width: int, height: int, scale: float = MM) -> DepthMap:
        """A 16-bit single-channel PNG (``scale`` metres a unit: millimetres by default) of the
        colour frame's size, or a 422 (``invalid_depth``) saying what is wrong with it."""
        import cv2

        if not data.startswith(b"\x89PNG\r\n\x1a\n"):
            raise InvalidInput("depth must be a 16-bit PNG", code="invalid_depth")
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InvalidInput("depth: the PNG could not be decoded", code="invalid_depth")
        if img.dtype != np.uint16 or img.ndim != 2:
            channels = 1 if img.ndim == 2 else img.shape[2]
            raise InvalidInput(
                f"depth must be a 16-bit single-channel PNG (this one is {img.dtype.itemsize * 8}"
                f"-bit with {channels} channel(s))",
                code="invalid_depth",
            )
        return DepthMap.from_array(img.astype(np.float32) * np.float32(scale), width, height)

    @staticmethod
    def from_array(metres: npt.ArrayLike, width: int, height: int) -> DepthMap:
        """Depth in metres, (height, width) (NaN, 0 and readings outside 0.1–10 m are no
        reading), or a 422 (``invalid_depth``)."""
        a = np.asarray(metres)
        if a.dtype.kind not in "fiu":
            raise InvalidInput("depth must be numbers (metres)", code="invalid_depth")
        a = a.astype(np.float32, copy=True)
        if a.ndim == 3 and a.shape[0] == 1:
            a = a[0]
        if a.shape != (height, width):
            raise InvalidInput(
                f"depth is {a.shape[-1] if a.ndim else 0} x {a.shape[0] if a.ndim else 0}, "
                f"the colour frame {width} x {height}: it must be aligned to the colour frame, "
                "pixel for pixel",
                code="invalid_depth",
            )
        bad = ~np.isfinite(a) | (a < MIN_M) | (a > MAX_M)
        a[bad] = 0.0
        if not (a > 0).any():
            raise InvalidInput(
                f"depth holds no reading between {MIN_M:g} and {MAX_M:g} m (all zeros, or in "
                "the wrong unit: a PNG in millimetres, a tensor in metres)",
                code="invalid_depth",
            )
        return DepthMap(a)

    def at(
        self, px: npt.ArrayLike, radius: int, support: float = 0.2
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
        """The depth at each pixel (N, 2), and whether there was one: the nearest cluster of
        readings that holds at least ``support`` of them (and 3), its median, first in the
        window of radius ``radius // 3`` around the pixel (the surface under it: on a finger
        inclined away from the camera the wider window's nearest cluster is the finger's nearer
        part), else in the (2r + 1)² window (a pixel in a hole, or at the finger's end). A
        cluster is readings within 3 σ of the noise (:func:`noise_m`), and 1 cm, of its
        nearest."""
        p = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        out = np.full(len(p), np.nan)
        r = max(0, int(radius))
        for i, (u, v) in enumerate(p):
            if not (np.isfinite(u) and np.isfinite(v)):
                continue
            for rr in (max(1, r // 3), r) if r > 1 else (r,):
                z = self._nearest_cluster(round(u), round(v), rr, support)
                if z is not None:
                    out[i] = z
                    break
        return out, np.isfinite(out)

    def _nearest_cluster(self, u: int, v: int, r: int, support: float) -> float | None:
        h, w = self.metres.shape
        x0, x1 = max(0, u - r), min(w, u + r + 1)
        y0, y1 = max(0, v - r), min(h, v + r + 1)
        if x0 >= x1 or y0 >= y1:
            return None
        window = self.metres[y0:y1, x0:x1]
        values = np.sort(window[window > 0].astype(np.float64))
        need = max(3, int(np.ceil(support * values.size)))
        if values.size < need:
            return None
        width = np.maximum(0.01, 3 * noise_m(values))
        ends = np.searchsorted(values, values + width, side="right")
        counts = ends - np.arange(values.size)
        first = np.flatnonzero(counts >= need)
        if not first.size:
            return None
        j = int(first[0])
        return float(np.median(values[j : ends[j]]))

"""The pointing ray of a hand in metres: an origin and a unit direction, and which line it is.

The lines a hand offers (``LINES``), each measured against the simulator's true finger line on
held-out RGB-D scenes (``mmitf evaluate --depth``, ``docs/depth.md``):

- ``index_line``: the line fitted through the index finger's four landmarks (MCP, PIP, DIP, tip),
  origin the fingertip: four points average out a single landmark's error and a bent last joint;
- ``index_mcp_tip``: from the index MCP through the tip, the classic two-point ray;
- ``index_pip_tip``: from the PIP through the tip, the finger's outer half.

People aim along the line from their eye to the fingertip, not along the finger, so a ray along
the finger misses the target by a few degrees (``model_export/synth.py``'s ``_finger_direction``):
the target's 2D ranking stays MM-ITF's, which learnt that offset, and the ray is what a robot
uses for where on the table a hand points.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
import numpy.typing as npt

from app.depth.hand import Hand3D

Array = npt.NDArray[np.float64]
Line = Literal["index_line", "index_mcp_tip", "index_pip_tip"]
LINES: tuple[Line, ...] = get_args(Line)
DEFAULT_LINE: Line = "index_line"
INDEX = (5, 6, 7, 8)


@dataclass(frozen=True)
class Ray:
    origin: Array  # (3,)
    direction: Array  # (3,), unit
    line: str

    def angle_to(self, point: npt.ArrayLike) -> float:
        """Degrees between the ray and the line from its origin to ``point``."""
        v = np.asarray(point, dtype=np.float64) - self.origin
        n = float(np.linalg.norm(v))
        if n < 1e-9:
            return 0.0
        cos = float(np.clip(v @ self.direction / n, -1.0, 1.0))
        return float(np.degrees(np.arccos(cos)))


def ray(hand: Hand3D, line: str = DEFAULT_LINE) -> Ray | None:
    """The hand's ray along ``line``; None when the hand lacks the landmarks it needs."""
    p = hand.points
    if line == "index_line":
        if not hand.has(*INDEX):
            return None
        pts = p[list(INDEX)]
        centre = pts.mean(axis=0)
        _, _, vt = np.linalg.svd(pts - centre)
        d = vt[0]
        if d @ (pts[-1] - pts[0]) < 0:
            d = -d
        return Ray(p[8].copy(), d / np.linalg.norm(d), line)
    start = {"index_mcp_tip": 5, "index_pip_tip": 6}.get(line)
    if start is None:
        raise ValueError(f"unknown line {line!r}: one of {LINES}")
    if not hand.has(start, 8):
        return None
    d = p[8] - p[start]
    n = float(np.linalg.norm(d))
    if n < 1e-6:
        return None
    return Ray(p[8].copy(), d / n, line)

"""The objects in metres: each one's 3D centre, from the depth inside its box (or the client's),
and its angle off a hand's ray.

The depth inside a box is the object's visible surface and, beside it, the table or what stands
behind: the nearest supported cluster of readings in the box's inner half
(:meth:`app.depth.depthmap.DepthMap.at` over a window that size) is the object's own surface,
and its centre lies behind that by half the object's size across the view (a box seen as wide
as it is deep), along the ray through the box's centre. Where the table is known the centre is
kept at least halfway up from the table to that surface: an object flatter than it is wide (a
marker, a plate) seen from above would otherwise be put below the table.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from app.depth.camera import Intrinsics
from app.depth.depthmap import DepthMap
from app.depth.table import Plane

Array = npt.NDArray[np.float64]
Box = tuple[float, float, float, float]
INNER = 0.5  # the share of the box's width and height the surface is read in


def positions(
    boxes: Sequence[Box | None],
    centroids: npt.ArrayLike,
    intrinsics: Intrinsics,
    depth: DepthMap,
    table: Plane | None = None,
) -> list[Array | None]:
    """Each object's centre in the camera frame, or None where its box has no reading (a dark
    or shiny object, a hole). Objects without a box are read around their centroid in a window
    of 2 % of the frame's side."""
    c = np.asarray(centroids, dtype=np.float64).reshape(-1, 2)
    out: list[Array | None] = []
    side = min(depth.width, depth.height)
    for box, centre in zip(boxes, c, strict=True):
        if box is None:
            radius = max(2, round(0.02 * side))
            width_px = 2.0 * radius
        else:
            x0, y0, x1, y1 = box
            width_px = float(min(x1 - x0, y1 - y0))
            radius = max(1, round(INNER * width_px / 2))
        z, ok = depth.at(centre[None], radius, support=0.3)
        if not ok[0]:
            out.append(None)
            continue
        surface = float(z[0])
        across = width_px * surface / intrinsics.fx  # the object's size across the view, m
        point = intrinsics.unproject(centre[None], [surface + across / 2])[0]
        if table is not None:  # no lower than halfway up to the surface seen
            seen = intrinsics.unproject(centre[None], [surface])[0]
            low = 0.5 * float(table.normal @ seen + table.offset)
            height = float(table.normal @ point + table.offset)
            if height < low:
                point = point + (low - height) * table.normal
        out.append(point)
    return out

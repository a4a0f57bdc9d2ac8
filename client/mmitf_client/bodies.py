"""What a request to the service sends: the keypoints body of ``POST /predict``, which a stream
sends as its text messages too."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


def keypoints_body(
    width: int,
    height: int,
    hands: Sequence[Any],
    objects: Sequence[dict[str, Any]],
    top_k: int | None = None,
    camera: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The JSON body: ``hands`` as lists of 21 (x, y) pixel points, or dicts with
    ``landmarks``, ``handedness`` and ``world_landmarks``; ``objects`` as ``{"label",
    "centroid" | "box" | "position"}``; ``camera`` for answers in metres."""
    out_hands = [h if isinstance(h, dict) else {"landmarks": [list(p) for p in h]} for h in hands]
    body: dict[str, Any] = {
        "image": {"width": width, "height": height},
        "hands": out_hands,
        "objects": list(objects),
    }
    if top_k is not None:
        body["top_k"] = top_k
    if camera is not None:
        body["camera"] = camera
    return body

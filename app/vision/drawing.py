"""The frame with the answer drawn on it (``POST /predict?annotate=true``, ``Accept: image/jpeg``,
``mmitf predict IMAGE --out annotated.jpg``).

Drawn: every object's box (or a ring at its centroid when it came without a box) with its index
and label; each hand's skeleton, green when it points and grey when not, with its handedness;
for a pointing hand the line from the index fingertip to the target, and the target's box
highlighted with its score. OpenCV only, so the serving side needs nothing more.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from app.hands.topology import BONES

POINTING = (40, 200, 60)  # RGB
RESTING = (170, 170, 170)
OBJECT = (60, 140, 255)
TARGET = (255, 60, 60)


def _px(v: float) -> int:
    return round(float(v))


def _text(
    img: npt.NDArray[np.uint8], text: str, at: tuple[int, int], colour: Any, s: float
) -> None:
    import cv2

    x, y = at
    y = max(y, int(14 * s))
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45 * s, (0, 0, 0),
                max(2, int(3 * s)), cv2.LINE_AA)  # fmt: skip
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45 * s, colour,
                max(1, int(1 * s)), cv2.LINE_AA)  # fmt: skip


def draw(rgb: npt.NDArray[np.uint8], result: dict[str, Any]) -> npt.NDArray[np.uint8]:
    """A copy of the frame with ``result`` (a ``POST /predict`` response) drawn on it."""
    import cv2

    img = np.ascontiguousarray(rgb.copy())
    h, w = img.shape[:2]
    s = max(1.0, max(h, w) / 800)  # line widths and text grow with the frame
    lw = max(1, round(2 * s))
    targets = {
        hand["target"]["index"]: hand["target"]["score"]
        for hand in result["hands"]
        if hand["pointing"] and hand["target"] is not None
    }
    for o in result["objects"]:
        colour = TARGET if o["index"] in targets else OBJECT
        cx, cy = (_px(v) for v in o["centroid"])
        if o.get("box"):
            x0, y0, x1, y1 = (_px(v) for v in o["box"])
            cv2.rectangle(img, (x0, y0), (x1, y1), colour, lw * (2 if o["index"] in targets else 1))
            anchor = (x0, y0 - 4)
        else:
            cv2.circle(img, (cx, cy), int(10 * s), colour, lw)
            anchor = (cx + int(12 * s), cy)
        label = f"{o['index']} {o['label'] or ''}".strip()
        if o["index"] in targets:
            label += f" {targets[o['index']]:.2f}"
        _text(img, label, anchor, colour, s)
    by_index = {o["index"]: o for o in result["objects"]}
    for hand in result["hands"]:
        lm = np.asarray(hand["landmarks"], dtype=np.float64)
        pts = [(_px(x), _px(y)) for x, y in lm]
        colour = POINTING if hand["pointing"] else RESTING
        for a, b in BONES:
            cv2.line(img, pts[a], pts[b], colour, lw, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, lw + 1, colour, -1, cv2.LINE_AA)
        target = hand.get("target")
        if hand["pointing"] and target is not None and target["index"] in by_index:
            end = tuple(_px(v) for v in by_index[target["index"]]["centroid"])
            cv2.line(img, pts[8], end, TARGET, lw, cv2.LINE_AA)
        caption = f"{hand.get('handedness') or 'hand'}: " + (
            f"-> {target['index']} {target['label'] or ''}".rstrip()
            if hand["pointing"] and target is not None
            else "not pointing"
        )
        x0, y0 = lm.min(axis=0)
        _text(img, caption, (int(x0), int(y0) - 6), colour, s)
    return img


def encode_jpeg(rgb: npt.NDArray[np.uint8], quality: int = 90) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])  # fmt: skip
    if not ok:
        raise RuntimeError("OpenCV could not encode the annotated frame")
    return bytes(buf.tobytes())

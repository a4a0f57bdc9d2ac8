"""Objects on the table from a camera frame: OWLv2 (or OWL-ViT), an open-vocabulary detector.

The robot names what it cares about ("a mug", "a banana", ...) and gets boxes. Two backends share
the preprocessing and the post-processing here:

- :class:`OnnxObjectDetector` serves: ONNX Runtime on the graphs ``mmitf detector export`` (or
  ``fetch``) writes to a folder (``model_export/detector.py``), no torch. The default queries'
  text embeddings are computed once at export; other query lists are embedded once each by the
  exported text tower and cached.
- ``model_export.detector.TransformersObjectDetector`` runs the checkpoint itself through
  transformers (torch, the training side's dependencies): the reference the ONNX graphs are
  checked against.

Preprocessing is OWLv2's: scale to [0, 1], pad bottom and right to a square with 0, resize to the
model's input size (area interpolation, OpenCV, where transformers uses scipy's anti-aliased
zoom), normalise with CLIP's mean and std. Boxes come back relative to the padded square and are
scaled by the longer side. Post-processing: per box the best query and its sigmoid score, boxes
above ``threshold``, class-aware non-maximum suppression, the largest ``max_objects`` kept,
boxes clipped to the image; each object's centroid is its box centre.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from app.inference.engine import check_files

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
log = logging.getLogger("mmitf")
MANIFEST = "detector.json"
INT8_FILE = "detector_image.int8.onnx"  # the image graph quantised (`mmitf detector export --int8`)
# what a robot's table holds: the YCB objects (Calli et al.) that such benchmarks use
DEFAULT_QUERIES = (
    "mug",
    "banana",
    "apple",
    "bowl",
    "pitcher",
    "mustard bottle",
    "cracker box",
    "sugar box",
    "soup can",
    "scissors",
)


class DetectorError(RuntimeError):
    """The detector cannot be loaded or run; the message says what to do."""


@dataclass(frozen=True)
class DetectedObject:
    label: str
    box: tuple[float, float, float, float]  # x0, y0, x1, y1 in pixels
    score: float

    @property
    def centroid(self) -> tuple[float, float]:
        x0, y0, x1, y1 = self.box
        return ((x0 + x1) / 2, (y0 + y1) / 2)


def prompt(query: str) -> str:
    """The text the detector embeds for a query (OWL's own prompt template)."""
    return f"a photo of a {query}"


def preprocess(rgb: npt.NDArray[np.uint8], size: int) -> tuple[npt.NDArray[np.float32], float]:
    """(1, 3, size, size) pixel values and the scale from the padded square to pixels."""
    import cv2

    h, w = rgb.shape[:2]
    side = max(h, w)
    square = np.zeros((side, side, 3), dtype=np.float32)
    square[:h, :w] = rgb.astype(np.float32) / 255.0
    interp = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
    resized = cv2.resize(square, (size, size), interpolation=interp)
    x = (resized - np.asarray(CLIP_MEAN, np.float32)) / np.asarray(CLIP_STD, np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None], dtype=np.float32), float(side)


def nms(
    boxes: npt.NDArray[np.float64],
    scores: npt.NDArray[np.float64],
    classes: npt.NDArray[np.int64],
    iou: float,
) -> list[int]:
    """Class-aware non-maximum suppression: indices kept, best first. A box suppresses a lower
    scored box of the same class that overlaps it by more than ``iou``."""
    order = np.argsort(-scores, kind="stable")
    area = np.clip(boxes[:, 2] - boxes[:, 0], 0, None) * np.clip(boxes[:, 3] - boxes[:, 1], 0, None)
    keep: list[int] = []
    suppressed = np.zeros(len(boxes), dtype=bool)
    for i in order:
        if suppressed[i]:
            continue
        keep.append(int(i))
        same = (classes == classes[i]) & ~suppressed
        x0 = np.maximum(boxes[i, 0], boxes[:, 0])
        y0 = np.maximum(boxes[i, 1], boxes[:, 1])
        x1 = np.minimum(boxes[i, 2], boxes[:, 2])
        y1 = np.minimum(boxes[i, 3], boxes[:, 3])
        inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
        union = area[i] + area - inter
        overlap = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
        suppressed |= same & (overlap > iou)
        suppressed[i] = True
    return keep


def sigmoid(x: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The logistic, as tanh: no overflow warnings for a background patch's large negative
    logits."""
    return np.asarray(0.5 * (1.0 + np.tanh(0.5 * np.asarray(x, dtype=np.float64))))


def postprocess(
    logits: npt.NDArray[np.floating[Any]],
    boxes: npt.NDArray[np.floating[Any]],
    scale: float,
    width: int,
    height: int,
    labels: Sequence[str],
    *,
    threshold: float,
    iou: float,
    max_objects: int,
) -> list[DetectedObject]:
    """Objects from one image's class logits (P, Q) and boxes (P, 4; relative cx, cy, w, h)."""
    logits = np.asarray(logits, dtype=np.float64)
    rel = np.asarray(boxes, dtype=np.float64)
    best = logits.argmax(axis=1)
    scores = sigmoid(logits[np.arange(len(logits)), best])
    corners = (
        np.stack(
            [
                rel[:, 0] - rel[:, 2] / 2,
                rel[:, 1] - rel[:, 3] / 2,
                rel[:, 0] + rel[:, 2] / 2,
                rel[:, 1] + rel[:, 3] / 2,
            ],
            axis=1,
        )
        * scale
    )
    corners[:, [0, 2]] = corners[:, [0, 2]].clip(0, width)
    corners[:, [1, 3]] = corners[:, [1, 3]].clip(0, height)
    ok = (scores > threshold) & (corners[:, 2] > corners[:, 0]) & (corners[:, 3] > corners[:, 1])
    idx = np.flatnonzero(ok)
    kept = nms(corners[idx], scores[idx], best[idx], iou)[:max_objects]
    return [
        DetectedObject(
            label=labels[int(best[idx[k]])],
            box=tuple(round(float(v), 2) for v in corners[idx[k]]),  # type: ignore[arg-type]
            score=round(float(scores[idx[k]]), 4),
        )
        for k in kept
    ]


def tokenize(
    tokenizer: Any, texts: Sequence[str], *, pad_id: int, max_length: int
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """``input_ids`` and ``attention_mask`` (Q, max_length) from a ``tokenizers.Tokenizer``."""
    ids = np.full((len(texts), max_length), pad_id, dtype=np.int64)
    mask = np.zeros((len(texts), max_length), dtype=np.int64)
    for i, enc in enumerate(tokenizer.encode_batch(list(texts))):
        row = enc.ids[:max_length]
        if len(enc.ids) > max_length:
            row[-1] = enc.ids[-1]  # keep the end-of-text token: CLIP pools there
        ids[i, : len(row)] = row
        mask[i, : len(row)] = 1
    return ids, mask


def _check_queries(queries: Sequence[str]) -> tuple[str, ...]:
    out = tuple(q.strip() for q in queries)
    if not out or any(not q for q in out):
        raise ValueError("detector queries must be non-empty strings")
    return out


def verify(folder: Path) -> dict[str, Any]:
    """The exported detector's manifest, once every file it lists is there with its sha256;
    :class:`DetectorError` saying what to do otherwise."""
    folder = Path(folder)
    manifest_path = folder / MANIFEST
    if not manifest_path.is_file():
        raise DetectorError(
            f"no {MANIFEST} in {folder}: export a detector there with `mmitf detector export` "
            "(a local checkpoint) or `mmitf detector fetch` (downloads one, on a machine with "
            "internet)"
        )
    try:
        manifest: dict[str, Any] = json.loads(manifest_path.read_text())
        files = dict(manifest["files"])
    except (ValueError, KeyError, AttributeError, TypeError) as exc:
        raise DetectorError(
            f"{manifest_path} cannot be read ({exc}); export the detector again"
        ) from exc
    check_files(folder, files, DetectorError, MANIFEST, "export the detector again")
    return manifest


class OnnxObjectDetector:
    """The exported detector in ONNX Runtime (thread-safe; sessions are shared)."""

    def __init__(
        self,
        folder: Path,
        *,
        queries: Sequence[str] | None = None,
        threshold: float = 0.1,
        iou: float = 0.3,
        max_objects: int = 32,
        threads: int = 1,
        int8: bool = False,
    ) -> None:
        import onnxruntime as ort
        from tokenizers import Tokenizer

        self.folder = Path(folder)
        self.manifest = verify(self.folder)
        try:
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = threads
            opts.inter_op_num_threads = 1
            cpu = ["CPUExecutionProvider"]
            image = "detector_image.onnx"
            if int8:
                if INT8_FILE not in self.manifest["files"]:
                    raise DetectorError(
                        f"no int8 detector in {self.folder}: export with `mmitf detector export "
                        "--int8`, or leave MMITF_DETECTOR_INT8 off"
                    )
                image = INT8_FILE
            self._image = ort.InferenceSession(str(self.folder / image), opts, providers=cpu)
            self.int8 = int8
            self._text = ort.InferenceSession(
                str(self.folder / "detector_text.onnx"), opts, providers=cpu
            )
            self._tokenizer = Tokenizer.from_file(str(self.folder / "tokenizer.json"))
            self.size = int(self.manifest["image_size"])
            self._text_args = dict(self.manifest["text"])
            exported = tuple(json.loads((self.folder / "queries.json").read_text()))
            embeds = np.load(self.folder / "query_embeds.npy")
        except DetectorError:
            raise
        except Exception as exc:  # a broken folder: say which, and what to do
            raise DetectorError(
                f"the detector in {self.folder} cannot be loaded ({type(exc).__name__}: {exc}); "
                "export it again with `mmitf detector export`"
            ) from exc
        self._embeds: dict[tuple[str, ...], npt.NDArray[np.float32]] = {exported: embeds}
        self._lock = threading.Lock()
        self.queries = _check_queries(queries) if queries else exported
        self.threshold, self.iou, self.max_objects = threshold, iou, max_objects
        # what GET /info shows: a local checkpoint folder by its last part only
        self.name = _checkpoint(str(self.manifest.get("checkpoint", self.folder.name)))

    def embed(self, queries: Sequence[str]) -> npt.NDArray[np.float32]:
        """(Q, D) text embeddings of a query list, computed once per list."""
        key = _check_queries(queries)
        with self._lock:
            cached = self._embeds.get(key)
        if cached is not None:
            return cached
        ids, mask = tokenize(self._tokenizer, [prompt(q) for q in key], **self._text_args)
        (embeds,) = self._text.run(["text_embeds"], {"input_ids": ids, "attention_mask": mask})
        out = np.asarray(embeds, dtype=np.float32)
        with self._lock:
            if len(self._embeds) > 256:  # bounded: request-chosen lists must not grow memory
                self._embeds.pop(next(k for k in self._embeds if k != self.queries))
            self._embeds[key] = out
        return out

    def detect(
        self, rgb: npt.NDArray[np.uint8], queries: Sequence[str] | None = None
    ) -> list[DetectedObject]:
        labels = _check_queries(queries) if queries else self.queries
        embeds = self.embed(labels)
        pixels, scale = preprocess(rgb, self.size)
        logits, boxes = self._image.run(
            ["logits", "boxes"], {"pixel_values": pixels, "query_embeds": embeds[None]}
        )
        h, w = rgb.shape[:2]
        return postprocess(
            logits[0], boxes[0], scale, w, h, labels,
            threshold=self.threshold, iou=self.iou, max_objects=self.max_objects,
        )  # fmt: skip


def load_detector(folder: Path, **options: Any) -> tuple[OnnxObjectDetector | None, str]:
    """The served detector and a line on its state. A folder that does not exist means no
    detector is installed (``None``); one that exists but cannot be loaded raises
    :class:`DetectorError`, so the service refuses to start rather than serve without it.
    The line reaches clients (``GET /info``, the 422 ``objects_required``): it names the
    setting, ``MMITF_DETECTOR_DIR``, never the folder, which only the log shows."""
    folder = Path(folder)
    if not folder.exists():
        log.info("no object detector at %s (MMITF_DETECTOR_DIR)", folder)
        return None, (
            "no object detector installed (nothing in MMITF_DETECTOR_DIR): send `objects` with "
            "every image, or install one with `mmitf detector fetch` on a machine with internet "
            "(or `mmitf detector export` from a local checkpoint)"
        )
    detector = OnnxObjectDetector(folder, **options)  # the options of OnnxObjectDetector
    kind = "int8" if detector.int8 else "fp32"
    log.info("object detector %s (%s) from %s", detector.name, kind, folder)
    return detector, f"{detector.name}, exported to ONNX ({kind}), from MMITF_DETECTOR_DIR"


def _checkpoint(name: str) -> str:
    """The checkpoint's name as a client may see it: a hub id (``google/owlv2-...``) as it is,
    a local checkpoint folder (``mmitf detector export`` from one) by its last part only."""
    if name.startswith(("/", ".", "~")) or name.count("/") > 1 or "\\" in name:
        return Path(name).name or name
    return name

"""OWLv2 / OWL-ViT to ONNX for serving (the torch side; ``app/vision/objects.py`` serves it).

Two graphs, so that text queries are embedded once per query list and the per-frame graph never
runs the text tower:

- ``detector_image.onnx``: ``pixel_values`` (1, 3, S, S) and ``query_embeds`` (1, Q, D) in, the
  class ``logits`` (1, P, Q) and ``boxes`` (1, P, 4; centre x, centre y, width, height relative to
  the padded square) out: the vision tower, the class head and the box head, with dynamic Q;
- ``detector_text.onnx``: ``input_ids`` and ``attention_mask`` (Q, L) in, ``text_embeds`` (Q, D)
  out, for queries that arrive with a request;

plus ``tokenizer.json`` (the checkpoint's tokenizer, for the ``tokenizers`` library),
``queries.json`` with ``query_embeds.npy`` (the default queries, embedded once), and
``detector.json`` (files and sha256, the checkpoint's name and config, the preprocessing, and the
parity figures against transformers on the same input).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from app.inference.engine import sha256
from app.vision.objects import (
    DEFAULT_QUERIES,
    INT8_FILE,
    MANIFEST,
    DetectedObject,
    DetectorError,
    _check_queries,
    postprocess,
    preprocess,
    prompt,
    sigmoid,
    tokenize,
)

# ONNX Runtime against transformers on the same pixel_values: the box scores (sigmoid of the
# class logits) within SCORE_ATOL, the boxes within BOX_ATOL of the padded square's side (about
# 3 px at a 960 input). Measured (bench/results/detector.json): the base architecture at 960
# with random weights (logits up to ~4,000, far beyond a trained model's) 1.2e-4 on scores and
# 9e-4 on boxes; the tiny test model ~1e-5.
SCORE_ATOL, BOX_ATOL = 2e-3, 3e-3


def load_checkpoint(model: str | Path) -> tuple[Any, Any]:
    """The transformers model and tokenizer of a local folder, or of a model id already in the
    local Hugging Face cache. Never downloads: see :func:`fetch`."""
    return load_transformers(model)


def load_transformers(model: str | Path) -> tuple[Any, Any]:
    """An OWLv2 / OWL-ViT checkpoint and its tokenizer from a local folder or the local Hugging
    Face cache (``local_files_only``: nothing is downloaded)."""
    try:
        from transformers import (
            AutoConfig,
            AutoTokenizer,
            Owlv2ForObjectDetection,
            OwlViTForObjectDetection,
        )
    except ImportError as exc:
        raise DetectorError(
            "transformers and torch are needed to load a checkpoint: pip install -e '.[train]'"
        ) from exc
    try:
        config = AutoConfig.from_pretrained(str(model), local_files_only=True)
        classes: dict[str, Any] = {
            "owlv2": Owlv2ForObjectDetection,
            "owlvit": OwlViTForObjectDetection,
        }
        if config.model_type not in classes:
            raise DetectorError(f"{model} is a {config.model_type!r} model, not OWLv2 or OWL-ViT")
        net = classes[config.model_type].from_pretrained(str(model), local_files_only=True)
        tokenizer = AutoTokenizer.from_pretrained(str(model), local_files_only=True)
    except DetectorError:
        raise
    except OSError as exc:
        raise DetectorError(
            f"no OWLv2 checkpoint at {model} (a folder, or a model id in the local Hugging Face "
            f"cache): {exc}. On a machine with internet run `mmitf detector fetch {model}`"
        ) from exc
    return net.eval(), tokenizer


class TransformersObjectDetector:
    """The checkpoint run by transformers (torch): the reference for the ONNX graphs."""

    def __init__(
        self,
        model: str | Path,
        *,
        queries: Sequence[str] = DEFAULT_QUERIES,
        threshold: float = 0.1,
        iou: float = 0.3,
        max_objects: int = 32,
    ) -> None:
        self.model, self.tokenizer = load_transformers(model)
        self.size = int(self.model.config.vision_config.image_size)
        self.queries = _check_queries(queries)
        self.threshold, self.iou, self.max_objects = threshold, iou, max_objects

    def raw(
        self, pixels: npt.NDArray[np.float32], queries: Sequence[str]
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Class logits (P, Q) and boxes (P, 4) for preprocessed pixels."""
        import torch

        text = self.tokenizer(
            [prompt(q) for q in queries], padding="max_length", truncation=True,
            max_length=int(self.model.config.text_config.max_position_embeddings),
            return_tensors="pt",
        )  # fmt: skip
        with torch.no_grad():
            out = self.model(
                input_ids=text["input_ids"],
                attention_mask=text["attention_mask"],
                pixel_values=torch.from_numpy(pixels),
            )
        return out.logits[0].numpy(), out.pred_boxes[0].numpy()

    def detect(
        self, rgb: npt.NDArray[np.uint8], queries: Sequence[str] | None = None
    ) -> list[DetectedObject]:
        labels = _check_queries(queries) if queries else self.queries
        pixels, scale = preprocess(rgb, self.size)
        logits, boxes = self.raw(pixels, labels)
        h, w = rgb.shape[:2]
        return postprocess(
            logits, boxes, scale, w, h, labels,
            threshold=self.threshold, iou=self.iou, max_objects=self.max_objects,
        )  # fmt: skip


def _modules(model: Any) -> tuple[Any, Any]:
    import torch

    class ImageHeads(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.m = model

        def forward(self, pixel_values: torch.Tensor, query_embeds: torch.Tensor) -> Any:
            feature_map = self.m.image_embedder(pixel_values=pixel_values)[0]
            b, h, w, d = feature_map.shape
            image_feats = feature_map.reshape(b, h * w, d)
            logits = self.m.class_predictor(image_feats, query_embeds, None)[0]
            boxes = self.m.box_predictor(image_feats, feature_map)
            return logits, boxes

    class TextTower(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.m = model

        def forward(self, input_ids: torch.Tensor, attention_mask: torch.Tensor) -> Any:
            base = getattr(self.m, "owlv2", None) or self.m.owlvit
            out = base.get_text_features(input_ids=input_ids, attention_mask=attention_mask)
            return getattr(out, "pooler_output", out)

    return ImageHeads().eval(), TextTower().eval()


def export(
    model_name: str | Path,
    out: Path,
    *,
    queries: Sequence[str] = DEFAULT_QUERIES,
    seed: int = 0,
    int8: bool = False,
    check_images: Sequence[Path] = (),
    strict: bool = True,
) -> dict[str, Any]:
    """Export the checkpoint to ``out`` and check ONNX Runtime against transformers (``strict``:
    raise when they differ beyond the tolerance); with
    ``int8``, also the image graph with its MatMul weights quantised to int8 (ONNX Runtime's
    dynamic quantisation), and its error against the fp32 graph: on the parity input, and as
    detections on ``check_images`` (real photos of the scenes it will serve, where given)."""
    import torch

    model, tokenizer = load_checkpoint(model_name)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = model.config
    size = int(cfg.vision_config.image_size)
    max_len = int(cfg.text_config.max_position_embeddings)
    image_heads, text_tower = _modules(model)

    tokenizer.backend_tokenizer.save(str(out / "tokenizer.json"))
    special = {"pad_id": int(tokenizer.pad_token_id or 0), "max_length": max_len}
    texts = [prompt(q) for q in queries]
    ids, mask = tokenize(_tokenizer_file(out), texts, **special)

    g = torch.Generator().manual_seed(seed)
    pixels = torch.randn(1, 3, size, size, generator=g)
    with torch.no_grad():
        text_embeds = text_tower(torch.from_numpy(ids), torch.from_numpy(mask))
        ref = model(
            input_ids=torch.from_numpy(ids),
            attention_mask=torch.from_numpy(mask),
            pixel_values=pixels,
        )
    opset = 23
    from torch.export import Dim

    # the image graph with the dynamo exporter at opset 23: transformers' scaled-dot-product
    # attention becomes ONNX's fused Attention operator (the TorchScript exporter spells it out
    # as MatMul / Softmax, which materialises a 3,600 x 3,600 score matrix per head at 960 px
    # and ran slower than torch); the query count Q is dynamic
    queries_dim = Dim("Q", min=1, max=1024)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", FutureWarning)
        torch.onnx.export(
            image_heads,
            (pixels, text_embeds[None]),
            str(out / "detector_image.onnx"),
            input_names=["pixel_values", "query_embeds"],
            output_names=["logits", "boxes"],
            dynamic_shapes={"pixel_values": None, "query_embeds": {1: queries_dim}},
            opset_version=opset,
            dynamo=True,
            verbose=False,
            external_data=False,  # one file, listed with its sha256 (the base model is ~600 MB)
        )
        # the text graph once per query list, off the frame path: the TorchScript exporter
        # traces CLIP's causal mask and end-of-text pooling with a dynamic Q
        warnings.simplefilter("ignore", torch.jit.TracerWarning)  # type: ignore[attr-defined]
        # CLIP's pooling indexes with arange and argmax: never negative, so the warned case is out
        warnings.filterwarnings(
            "ignore", message="Exporting aten::index operator", category=UserWarning
        )
        torch.onnx.export(
            text_tower,
            (torch.from_numpy(ids), torch.from_numpy(mask)),
            str(out / "detector_text.onnx"),
            input_names=["input_ids", "attention_mask"],
            output_names=["text_embeds"],
            dynamic_axes={
                "input_ids": {0: "Q"},
                "attention_mask": {0: "Q"},
                "text_embeds": {0: "Q"},
            },
            opset_version=18,
            dynamo=False,
        )
    np.save(out / "query_embeds.npy", text_embeds.numpy().astype(np.float32))
    (out / "queries.json").write_text(json.dumps(list(queries), indent=1) + "\n")

    parity = _parity(out, pixels.numpy(), ids, mask, ref)
    files = ["detector_image.onnx", "detector_text.onnx", "tokenizer.json", "query_embeds.npy",
             "queries.json"]  # fmt: skip
    quantised = None
    if int8:
        quantised = _quantise(out, pixels.numpy(), text_embeds.numpy(), queries, check_images)
        files.append(INT8_FILE)
    if strict and not parity["within_tolerance"]:
        raise DetectorError(f"the ONNX detector differs from transformers: {parity}")
    manifest = {
        "checkpoint": str(model_name),
        "model_type": cfg.model_type,
        "image_size": size,
        "patch_size": int(cfg.vision_config.patch_size),
        "query_dim": int(text_embeds.shape[-1]),
        "text": special,
        "preprocess": {
            "pad": "bottom and right to a square, value 0 after scaling to [0, 1]",
            "resize": f"{size} x {size}, area interpolation",
            "mean": list(_clip_stats()[0]),
            "std": list(_clip_stats()[1]),
        },
        "parity": {**parity, "score_atol": SCORE_ATOL, "box_atol": BOX_ATOL},
        "int8": quantised,
        "files": {name: {"sha256": sha256(out / name)} for name in files},
        "opset": {"image": opset, "text": 18},
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def _tokenizer_file(out: Path) -> Any:
    from tokenizers import Tokenizer

    return Tokenizer.from_file(str(out / "tokenizer.json"))


def _clip_stats() -> tuple[tuple[float, ...], tuple[float, ...]]:
    from app.vision.objects import CLIP_MEAN, CLIP_STD

    return CLIP_MEAN, CLIP_STD


def _parity(
    out: Path, pixels: npt.NDArray[Any], ids: npt.NDArray[Any], mask: npt.NDArray[Any], ref: Any
) -> dict[str, float]:
    import onnxruntime as ort

    image = ort.InferenceSession(
        str(out / "detector_image.onnx"), providers=["CPUExecutionProvider"]
    )
    text = ort.InferenceSession(str(out / "detector_text.onnx"), providers=["CPUExecutionProvider"])
    (embeds,) = text.run(["text_embeds"], {"input_ids": ids, "attention_mask": mask})
    logits, boxes = image.run(
        ["logits", "boxes"], {"pixel_values": pixels, "query_embeds": embeds[None]}
    )
    score_err = float(np.abs(sigmoid(logits) - sigmoid(ref.logits.numpy())).max())
    box_err = float(np.abs(boxes - ref.pred_boxes.numpy()).max())
    return {
        "scores_max_abs": score_err,
        "boxes_max_abs": box_err,
        "within_tolerance": score_err <= SCORE_ATOL and box_err <= BOX_ATOL,
        "logits_max_abs": float(np.abs(logits - ref.logits.numpy()).max()),
        "logits_max_ref": float(np.abs(ref.logits.numpy()).max()),
        # transformers reports the normalised text embeddings; the class head normalises anyway
        "text_embeds_max_abs": float(
            np.abs(_unit(embeds) - _unit(ref.text_embeds.numpy().reshape(embeds.shape))).max()
        ),
    }


def vision_tower_matmuls(path: Path) -> list[str] | None:
    """The MatMul nodes of the vision tower in an image graph the dynamo exporter wrote (its nodes
    carry their module's name scope), or None where the graph does not say."""
    import onnx

    graph = onnx.load(str(path), load_external_data=False).graph
    names, scoped = [], False
    for node in graph.node:
        scopes = next((p.value for p in node.metadata_props
                       if p.key == "pkg.torch.onnx.name_scopes"), None)  # fmt: skip
        scoped = scoped or scopes is not None
        if node.op_type == "MatMul" and scopes is not None and ".encoder.layers." in scopes:
            names.append(node.name)
    return names if scoped and names else None


def _quantise(
    out: Path,
    pixels: npt.NDArray[Any],
    embeds: npt.NDArray[Any],
    queries: Sequence[str],
    check_images: Sequence[Path] = (),
) -> dict[str, Any]:
    """The int8 image graph, and how far it is from the fp32 one: raw outputs on the parity
    input, and detections (threshold 0.1, NMS) on ``check_images``.

    Only the vision tower's MatMul weights are quantised (per output channel: ONNX Runtime's
    dynamic quantisation); the class and box heads stay fp32: they are under 1 % of the work,
    and the class head's logit scale and shift amplify any rounding straight into the scores
    (on the base architecture at 480 px, quantising them too doubled the logit error for no
    measurable speed)."""
    import onnxruntime as ort
    from onnxruntime.quantization import QuantType, quantize_dynamic

    fp32_path = out / "detector_image.onnx"
    nodes = vision_tower_matmuls(fp32_path)
    quantize_dynamic(str(fp32_path), str(out / INT8_FILE), weight_type=QuantType.QInt8,
                     op_types_to_quantize=["MatMul"], per_channel=True,
                     nodes_to_quantize=nodes or [])  # fmt: skip
    cpu = ["CPUExecutionProvider"]
    fp32 = ort.InferenceSession(str(fp32_path), providers=cpu)
    int8 = ort.InferenceSession(str(out / INT8_FILE), providers=cpu)
    feeds = {"pixel_values": pixels, "query_embeds": embeds[None].astype(np.float32)}
    logits, boxes = fp32.run(None, feeds)
    q_logits, q_boxes = int8.run(None, feeds)
    k = min(10, logits.shape[1])
    top = set(np.argsort(-logits[0].max(axis=1))[:k].tolist())
    q_top = set(np.argsort(-q_logits[0].max(axis=1))[:k].tolist())
    return {
        "file": INT8_FILE,
        "quantised": "vision tower MatMul weights, per channel" if nodes else "every MatMul",
        "against": "the fp32 ONNX graph on the parity input",
        "scores_max_abs": float(np.abs(sigmoid(q_logits) - sigmoid(logits)).max()),
        "logits_max_abs": float(np.abs(q_logits - logits).max()),
        "boxes_max_abs": float(np.abs(q_boxes - boxes).max()),
        f"top{k}_boxes_shared": len(top & q_top),
        "detections": compare_detections(fp32, int8, embeds, queries, check_images),
    }


def compare_detections(
    fp32: Any,
    int8: Any,
    embeds: npt.NDArray[Any],
    queries: Sequence[str],
    images: Sequence[Path],
    *,
    threshold: float = 0.1,
    match_iou: float = 0.5,
) -> dict[str, Any] | None:
    """The int8 graph's detections against fp32's on real images (what a user would see): how
    many of fp32's objects int8 finds (same label, IoU ≥ ``match_iou``), how many it adds, and
    how far the matched scores and boxes move. None without images."""
    import cv2

    from app.vision.detection_cache import iou
    from app.vision.objects import postprocess, preprocess

    if not images:
        return None
    size = int(fp32.get_inputs()[0].shape[-1])
    found = {"fp32": 0, "int8": 0, "matched": 0}
    score_d: list[float] = []
    ious: list[float] = []
    for path in images:
        bgr = cv2.imread(str(path))
        if bgr is None:
            raise DetectorError(f"{path} is not an image OpenCV can read")
        rgb = np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)
        pixels, scale = preprocess(rgb, size)
        feeds = {"pixel_values": pixels, "query_embeds": embeds[None].astype(np.float32)}
        h, w = rgb.shape[:2]
        sets = []
        for session in (fp32, int8):
            logits, boxes = session.run(["logits", "boxes"], feeds)
            sets.append(postprocess(logits[0], boxes[0], scale, w, h, list(queries),
                                    threshold=threshold, iou=0.3, max_objects=32))  # fmt: skip
        ref, got = sets
        found["fp32"] += len(ref)
        found["int8"] += len(got)
        pairs = sorted(((iou(a.box, b.box), i, j) for i, a in enumerate(ref)
                        for j, b in enumerate(got) if a.label == b.label),
                       reverse=True)  # fmt: skip
        used_i: set[int] = set()
        used_j: set[int] = set()
        for overlap, i, j in pairs:
            if overlap < match_iou or i in used_i or j in used_j:
                continue
            used_i.add(i)
            used_j.add(j)
            score_d.append(abs(ref[i].score - got[j].score))
            ious.append(overlap)
        found["matched"] += len(used_i)
    return {
        "images": len(images),
        "threshold": threshold,
        "fp32_objects": found["fp32"],
        "int8_objects": found["int8"],
        "fp32_found_by_int8": found["matched"] / found["fp32"] if found["fp32"] else None,
        "int8_not_in_fp32": found["int8"] - found["matched"],
        "matched_score_max_abs": max(score_d, default=None),
        "matched_iou_min": min(ious, default=None),
    }


def _unit(x: npt.NDArray[Any]) -> npt.NDArray[Any]:
    return np.asarray(x / (np.linalg.norm(x, axis=-1, keepdims=True) + 1e-6))


def fetch(
    model_id: str,
    out: Path,
    *,
    queries: Sequence[str] = DEFAULT_QUERIES,
    int8: bool = False,
    check_images: Sequence[Path] = (),
    cache_dir: Path | None = None,
) -> dict[str, Any]:
    """Download ``model_id`` from the Hugging Face hub (a machine with internet) and export it."""
    from huggingface_hub import snapshot_download

    local = snapshot_download(model_id, cache_dir=cache_dir)
    manifest = export(local, out, queries=queries, int8=int8, check_images=check_images)
    manifest["checkpoint"] = model_id
    (Path(out) / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def _bytes_to_unicode() -> dict[int, str]:
    """CLIP's byte-level alphabet (the printable bytes map to themselves)."""
    bs = [*range(ord("!"), ord("~") + 1), *range(ord("¡"), ord("¬") + 1)]
    bs += list(range(ord("®"), ord("ÿ") + 1))
    cs = list(bs)
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, map(chr, cs), strict=True))


def build_tiny_checkpoint(folder: Path, *, model_type: str = "owlv2", seed: int = 0) -> Path:
    """A tiny randomly initialised OWLv2 (or OWL-ViT) with a small CLIP tokenizer, saved as a
    transformers checkpoint folder: the real code path, offline, for tests and benchmarks of
    the plumbing (its detections are random)."""
    import torch
    from transformers import (
        CLIPTokenizer,
        Owlv2Config,
        Owlv2ForObjectDetection,
        OwlViTConfig,
        OwlViTForObjectDetection,
    )

    alphabet = list(_bytes_to_unicode().values())
    merges = [("p", "h"), ("ph", "o"), ("pho", "t"), ("phot", "o</w>")]
    words = ["ph", "pho", "phot", "photo</w>"]
    tokens = alphabet + [c + "</w>" for c in alphabet] + words
    tokens += [
        "<|startoftext|>",
        "<|endoftext|>",
    ]  # end-of-text has the highest id (CLIP pools there)
    vocab = {t: i for i, t in enumerate(dict.fromkeys(tokens))}
    tokenizer = CLIPTokenizer(vocab=vocab, merges=merges, pad_token="!")  # type: ignore[arg-type]
    text = dict(
        hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
        vocab_size=len(vocab), max_position_embeddings=16,
        bos_token_id=vocab["<|startoftext|>"], eos_token_id=vocab["<|endoftext|>"], pad_token_id=0,
    )  # fmt: skip
    vision = dict(
        hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
        image_size=128, patch_size=16,
    )  # fmt: skip
    torch.manual_seed(seed)
    model: Any
    if model_type == "owlv2":
        config: Any = Owlv2Config(text_config=text, vision_config=vision, projection_dim=32)
        model = Owlv2ForObjectDetection(config)
    else:
        config = OwlViTConfig(text_config=text, vision_config=vision, projection_dim=32)
        model = OwlViTForObjectDetection(config)
    # random weights saturate the box head; zero its last layer so that each patch predicts
    # OWL's own prior box (its grid cell, via the box bias): well-formed boxes to test with
    with torch.no_grad():
        model.box_head.dense2.weight.zero_()
        model.box_head.dense2.bias.zero_()
    model.eval()
    folder = Path(folder)
    model.save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    return folder

"""Object detector speed: ONNX Runtime against transformers, int8, and a stream while it runs.

    python -m bench detector [--sizes 960 480] [--repeats 3] [--out bench/results/detector.json]

The base OWLv2 configuration (ViT-B/16, as google/owlv2-base-patch16-ensemble) with random
weights, since the checkpoint cannot be downloaded here (timing does not depend on the weights);
at each input size, interleaved rounds of: transformers (torch, eager, no grad) and the exported
ONNX graph in ONNX Runtime, both on the same preprocessed frame with ten text queries, both with
2 threads; and the ONNX graph with its vision tower quantised to int8 (``quantize_dynamic``,
per-channel MatMul weights) with its error against fp32, raw and as detections on the real
tabletop photos (with random weights these say only that the comparison runs). Then a
websocket stream of a 640 x 480 frame through the service, with the client's objects (hands
only) and with the detector's (a re-detection always running in the background), comparing
per-frame latency.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import write_results  # noqa: E402

TABLETOP = ROOT.parent / "shared" / "data" / "images" / "tabletop"
QUERIES = ["red cube", "green cube", "yellow cube", "mug", "banana", "apple", "bowl", "pitcher",
           "scissors", "soup can"]  # fmt: skip


def base_checkpoint(folder: Path, size: int) -> Path:
    """The base OWLv2 architecture at input ``size``, random weights, with a CLIP-sized vocab."""
    import torch
    from transformers import Owlv2Config, Owlv2ForObjectDetection

    from model_export.detector import build_tiny_checkpoint

    build_tiny_checkpoint(folder)  # for its tokenizer (the small CLIP BPE)
    from transformers import AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(str(folder), local_files_only=True)
    vocab = len(tokenizer)
    config = Owlv2Config(
        text_config={"vocab_size": vocab, "bos_token_id": vocab - 2, "eos_token_id": vocab - 1,
                     "pad_token_id": 0},
        vision_config={"image_size": size},
    )  # fmt: skip
    torch.manual_seed(0)
    model = Owlv2ForObjectDetection(config).eval()
    model.save_pretrained(folder)
    return folder


def frame() -> np.ndarray:
    import cv2

    path = TABLETOP / "frame1.jpg"
    if path.exists():
        return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    rng = np.random.default_rng(0)
    return rng.integers(0, 255, (950, 700, 3), dtype=np.uint8)


def _mb(path: Path) -> int:
    """A graph's size with any external weights beside it."""
    return round(sum(p.stat().st_size for p in path.parent.glob(path.name + "*")) / 2**20)


def _found(d: dict[str, Any] | None) -> str:
    if not d or not d["fp32_objects"]:
        return "-"
    found = round(d["fp32_objects"] * d["fp32_found_by_int8"])
    return f"{found}/{d['fp32_objects']} (+{d['int8_not_in_fp32']})"


def median_ms(fn: Any, repeats: int) -> float:
    fn()  # warm
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return round(statistics.median(times) * 1e3, 1)


def bench_size(size: int, repeats: int, rounds: int, work: Path) -> dict[str, Any]:
    import torch

    from app.vision.objects import (
        INT8_FILE,
        OnnxObjectDetector,
        TransformersObjectDetector,
        preprocess,
    )
    from model_export.detector import export

    torch.set_num_threads(2)
    ckpt = base_checkpoint(work / f"base{size}", size)
    t = time.perf_counter()
    photos = sorted(TABLETOP.glob("*.jpg"))  # int8 against fp32 as detections on real photos
    manifest = export(ckpt, work / f"onnx{size}", queries=QUERIES, int8=True,
                      check_images=photos, strict=False)  # fmt: skip
    export_s = time.perf_counter() - t
    ref = TransformersObjectDetector(ckpt, queries=QUERIES)
    onnx = OnnxObjectDetector(work / f"onnx{size}", threads=2)
    int8 = OnnxObjectDetector(work / f"onnx{size}", threads=2, int8=True)._image
    pixels, _ = preprocess(frame(), size)
    embeds = onnx.embed(QUERIES)[None]
    feeds = {"pixel_values": pixels, "query_embeds": embeds}
    runs: dict[str, list[float]] = {"transformers": [], "onnx": [], "onnx_int8": []}
    for _ in range(rounds):
        runs["transformers"].append(median_ms(lambda: ref.raw(pixels, QUERIES), repeats))
        runs["onnx"].append(median_ms(lambda: onnx._image.run(None, feeds), repeats))
        runs["onnx_int8"].append(median_ms(lambda: int8.run(None, feeds), repeats))
        print(f"  {size}: " + ", ".join(f"{k} {v[-1]:.0f} ms" for k, v in runs.items()), flush=True)
    med = {k: statistics.median(v) for k, v in runs.items()}
    return {
        "input": size,
        "export_s": round(export_s, 1),
        "median_ms": med,
        "rounds": runs,
        "onnx_speedup": round(med["transformers"] / med["onnx"], 2),
        "int8_speedup_over_onnx": round(med["onnx"] / med["onnx_int8"], 2),
        "parity": manifest["parity"],
        "int8_error": manifest["int8"],
        "onnx_mb": _mb(work / f"onnx{size}" / "detector_image.onnx"),
        "int8_mb": _mb(work / f"onnx{size}" / INT8_FILE),
    }


async def stream_latency(port: int, jpeg: bytes, objects: list[dict[str, Any]] | None,
                         frames: int) -> dict[str, Any]:  # fmt: skip
    import websockets

    totals, detection = [], None
    async with websockets.connect(f"ws://127.0.0.1:{port}/stream", max_size=None) as ws:
        if objects is not None:
            await ws.send(json.dumps({"type": "objects", "objects": objects}))
        for _ in range(frames):  # one at a time: per-frame latency, no dropping
            t = time.perf_counter()
            await ws.send(jpeg)
            answer = json.loads(await ws.recv())
            totals.append(time.perf_counter() - t)
            detection = answer.get("detection", detection)
    return {"p50_ms": round(statistics.median(totals[5:]) * 1e3, 1),
            "p95_ms": round(float(np.quantile(totals[5:], 0.95)) * 1e3, 1),
            "detection": detection}  # fmt: skip


def bench_stream(detector_dir: Path, frames: int) -> dict[str, Any]:
    import cv2

    from bench.load import Server

    img = frame()  # the tabletop frame, fitted into 640 x 480
    h, w = img.shape[:2]
    scale = min(640 / w, 480 / h)
    small = cv2.resize(img, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
    canvas = np.zeros((480, 640, 3), dtype=np.uint8)
    canvas[: small.shape[0], : small.shape[1]] = small
    _, buf = cv2.imencode(".jpg", cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR))
    jpeg = buf.tobytes()
    objects = [{"label": "cube", "centroid": [100.0, 300.0]},
               {"label": "cup", "box": [300, 300, 340, 340]}]  # fmt: skip
    env = {"MMITF_DETECTOR_DIR": str(detector_dir), "MMITF_DETECTOR_REFRESH_S": "0.001",
           "MMITF_DETECTOR_THREADS": "1", "MMITF_INTRA_OP_THREADS": "1"}  # fmt: skip
    server = Server(env, pin=False)
    try:
        runs: dict[str, list[dict[str, Any]]] = {"hands only (client objects)": [],
                                                  "detector, re-detecting": []}  # fmt: skip
        for _ in range(2):  # interleaved
            runs["hands only (client objects)"].append(
                asyncio.run(stream_latency(server.port, jpeg, objects, frames))
            )
            runs["detector, re-detecting"].append(
                asyncio.run(stream_latency(server.port, jpeg, None, frames))
            )
    finally:
        server.stop()
    med = {k: statistics.median(r["p50_ms"] for r in v) for k, v in runs.items()}
    return {
        "runs": runs,
        "p50_ms": med,
        "ratio": round(med["detector, re-detecting"] / med["hands only (client objects)"], 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[960, 480])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/detector.json")
    args = parser.parse_args()
    result: dict[str, Any] = {"machine": {"cpus": os.cpu_count()}, "queries": len(QUERIES)}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        result["sizes"] = [bench_size(s, args.repeats, args.rounds, work) for s in args.sizes]
        smallest = min(args.sizes)
        result["stream"] = bench_stream(work / f"onnx{smallest}", args.frames)
    print(f"\n{'input':>6} {'transformers':>13} {'ONNX':>8} {'int8':>8} {'ONNX speed-up':>14}"
          f" {'int8 score err':>15} {'top-10 shared':>14}"
          f" {'fp32 objects int8 finds':>24}")  # fmt: skip
    for r in result["sizes"]:
        m, err = r["median_ms"], r["int8_error"]
        print(f"{r['input']:>6} {m['transformers']:>10.0f} ms {m['onnx']:>5.0f} ms "
              f"{m['onnx_int8']:>5.0f} ms {r['onnx_speedup']:>13.2f}x "
              f"{err['scores_max_abs']:>15.3f} {err['top10_boxes_shared']:>11}/10 "
              f"{_found(err.get('detections')):>24}")  # fmt: skip
    s = result["stream"]
    print(f"\nstream of 640x480 frames, per-frame p50: {s['p50_ms']} -> ratio {s['ratio']}")
    write_results(args.out, result)


if __name__ == "__main__":
    main()

"""The Open Inference Protocol's cost beside ``POST /predict``, JSON and binary tensors.

    python -m bench v2 [--seconds 4] [--rounds 3] [--out bench/results/v2.json]

Whether the protocol's binary tensor extension pays: one scene (21 landmarks, 10 objects,
1280 x 720) sent as

- ``/predict``, keypoints JSON (the service's own API);
- ``/v2/models/{default}-keypoints/infer``, its tensors as JSON, the outputs as JSON;
- the same with the tensors and the outputs raw (``Inference-Header-Content-Length``), as
  ``tritonclient`` sends them by default;
- ``/v2/models/{default}/infer``, the graph's own feature tensors (``app/features/``), JSON and
  raw;

closed loop at 1 and 32 connections, every variant in each round (interleaved), the server
pinned to core 0 and this load to core 1 (``bench/load.py``).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import write_results  # noqa: E402
from bench.load import CLIENT_CORE, Server, closed_loop, http_request  # noqa: E402
from bench.peers import body_1280x720  # noqa: E402


def v2_request(path: str, tensors: dict[str, tuple[str, np.ndarray[Any, Any]]],
               binary: bool, outputs: list[str]) -> bytes:  # fmt: skip
    """An infer request as ``tritonclient`` builds one: JSON, or JSON then the raw tensors."""
    inputs, raw = [], []
    for name, (dtype, a) in tensors.items():
        item: dict[str, Any] = {"name": name, "shape": list(a.shape), "datatype": dtype}
        if binary:
            data = np.ascontiguousarray(a).tobytes()
            item["parameters"] = {"binary_data_size": len(data)}
            raw.append(data)
        else:
            item["data"] = a.reshape(-1).tolist()
        inputs.append(item)
    asked = [{"name": n, "parameters": {"binary_data": binary}} for n in outputs]
    doc = {"inputs": inputs, "outputs": asked}
    head = json.dumps(doc).encode()
    if not binary:
        return http_request(path, head, "application/json")
    request = http_request(path, head + b"".join(raw), "application/octet-stream")
    extra = f"\r\nInference-Header-Content-Length: {len(head)}\r\n\r\n".encode()
    return request.replace(b"\r\n\r\n", extra, 1)


Tensors = dict[str, tuple[str, np.ndarray[Any, Any]]]


def scene_tensors() -> tuple[bytes, Tensors, Tensors]:
    """The scene as ``/predict``'s body, as the keypoints model's tensors and as the graph's."""
    from app.features import encode_batch

    body = body_1280x720()
    scene = json.loads(body)
    lm = np.array([h["landmarks"] for h in scene["hands"]], dtype=np.float32)
    cents = np.array([o["centroid"] for o in scene["objects"]], dtype=np.float32)
    size = np.array([scene["image"]["width"], scene["image"]["height"]], dtype=np.int32)
    kp = {"landmarks": ("FP32", lm), "centroids": ("FP32", cents), "image_size": ("INT32", size)}
    batch = encode_batch(
        lm.astype(np.float64),
        cents[None].astype(np.float64),
        np.array([len(cents)]),
        size[None].astype(np.float64),
    )
    graph: Tensors = {}
    for k, v in batch.as_inputs().items():
        graph[k] = ("BOOL", v.astype(bool)) if v.dtype == bool else ("FP32", v.astype(np.float32))
    return body, kp, graph


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "v2.json")
    args = parser.parse_args()
    os.sched_setaffinity(0, {CLIENT_CORE})
    server = Server({})
    try:
        import httpx

        base = f"http://127.0.0.1:{server.port}"
        model = httpx.get(f"{base}/info", timeout=10).json()["default_model"]
        inputs = [t["name"] for t in httpx.get(f"{base}/v2/models/{model}").json()["inputs"]]
        body, kp, all_graph = scene_tensors()
        graph = {k: v for k, v in all_graph.items() if k in inputs}
        kp_path, graph_path = f"/v2/models/{model}-keypoints/infer", f"/v2/models/{model}/infer"
        outputs = ["scores", "probabilities"]
        variants = {
            "/predict (keypoints JSON)": http_request("/predict", body, "application/json"),
            "v2 keypoints, JSON": v2_request(kp_path, kp, False, outputs),
            "v2 keypoints, binary": v2_request(kp_path, kp, True, outputs),
            "v2 graph tensors, JSON": v2_request(graph_path, graph, False, ["scores"]),
            "v2 graph tensors, binary": v2_request(graph_path, graph, True, ["scores"]),
        }
        sizes = {name: len(r) for name, r in variants.items()}
        figures: dict[str, dict[str, list[float]]] = {n: {"c1_p50_ms": [], "c32_rps": []}
                                                      for n in variants}  # fmt: skip
        for name, request in variants.items():  # each must be answered 200 first
            got = asyncio.run(closed_loop(server.port, request, 1, 0.5))
            assert got["errors"] == 0, (name, got)
        for _ in range(args.rounds):
            for name, request in variants.items():
                one = asyncio.run(closed_loop(server.port, request, 1, args.seconds))
                many = asyncio.run(closed_loop(server.port, request, 32, args.seconds))
                figures[name]["c1_p50_ms"].append(one["p50_ms"])
                figures[name]["c32_rps"].append(many["rps"])
    finally:
        server.stop()
    ref = figures["/predict (keypoints JSON)"]
    print(
        f"\n{'request':28} {'bytes':>6} {'p50 at 1, ms':>22} {'req/s at 32':>22} {'/ predict':>10}"
    )
    for name, f in figures.items():
        ratio = statistics.median(r / p for r, p in zip(f["c32_rps"], ref["c32_rps"], strict=True))
        p50, rps = f["c1_p50_ms"], f["c32_rps"]
        print(f"{name:28} {sizes[name]:6d} {statistics.median(p50):8.3f} "
              f"({min(p50):.3f}..{max(p50):.3f}) {statistics.median(rps):8.0f} "
              f"({min(rps):.0f}..{max(rps):.0f}) {ratio:9.2f}x")  # fmt: skip
    write_results(args.out, {"model": model, "bytes": sizes, "rounds": figures})


if __name__ == "__main__":
    main()

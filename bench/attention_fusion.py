"""Whether ONNX Runtime's fused attention kernel would pay in the served graph: one attention
block of the served model's size, as the export writes it (split of the keys' and values'
projection, reshapes and transposes to heads, scores, mask bias, softmax, weighted sum, back to
the model's width) against ``com.microsoft`` MultiHeadAttention on the same inputs, each in an
ONNX Runtime session with the service's options (one intra-op thread), pinned to one core.

    python bench/attention_fusion.py [--rounds 3] [--out bench/results/attention_fusion.json]

The sizes are the default model's (``weights/manifest.json``: ``d_model``, ``heads``): 21
queries (the hand's landmarks) over 11 keys (ten objects and the non-object token), at batch 1
and 32. The two outputs are compared before timing. Medians of 3,000 runs, the two interleaved
round by round.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.inference.engine import manifest_default  # noqa: E402

QUERIES, KEYS = 21, 11


def graphs(width: int, heads: int) -> dict[str, bytes]:
    """The unfused block and the fused one, serialised."""
    f = TensorProto.FLOAT
    q = helper.make_tensor_value_info("q", f, ["B", QUERIES, width])
    kv = helper.make_tensor_value_info("kv", f, ["B", KEYS, 2 * width])
    out = [helper.make_tensor_value_info("o", f, ["B", QUERIES, width])]
    split = numpy_helper.from_array(np.array([width, width], np.int64), "split")
    heads_shape = numpy_helper.from_array(np.array([0, -1, heads, width // heads], np.int64), "hs")
    flat = numpy_helper.from_array(np.array([0, -1, width], np.int64), "flat")
    n = helper.make_node
    unfused = [
        n("Split", ["kv", "split"], ["k", "v"], axis=2),
        n("Reshape", ["q", "hs"], ["q4"]), n("Transpose", ["q4"], ["qt"], perm=[0, 2, 1, 3]),
        n("Reshape", ["k", "hs"], ["k4"]), n("Transpose", ["k4"], ["kt"], perm=[0, 2, 3, 1]),
        n("Reshape", ["v", "hs"], ["v4"]), n("Transpose", ["v4"], ["vt"], perm=[0, 2, 1, 3]),
        n("MatMul", ["qt", "kt"], ["s"]), n("Add", ["s", "bias"], ["sb"]),
        n("Softmax", ["sb"], ["p"], axis=-1), n("MatMul", ["p", "vt"], ["pv"]),
        n("Transpose", ["pv"], ["pt"], perm=[0, 2, 1, 3]), n("Reshape", ["pt", "flat"], ["o"]),
    ]  # fmt: skip
    fused = [
        n("Split", ["kv", "split"], ["k", "v"], axis=2),
        n("MultiHeadAttention", ["q", "k", "v", "", "", "bias"], ["o"], domain="com.microsoft",
          num_heads=heads, scale=1.0),  # the export folds the scale into the queries' weights
    ]  # fmt: skip
    opsets = [helper.make_opsetid("", 17), helper.make_opsetid("com.microsoft", 1)]
    bias_unfused = helper.make_tensor_value_info("bias", f, ["B", 1, 1, KEYS])
    bias_fused = helper.make_tensor_value_info("bias", f, ["B", 1, QUERIES, KEYS])
    return {
        "unfused": helper.make_model(
            helper.make_graph(unfused, "block", [q, kv, bias_unfused], out, [split, heads_shape,
                              flat]), opset_imports=opsets).SerializeToString(),
        "fused": helper.make_model(
            helper.make_graph(fused, "block", [q, kv, bias_fused], out, [split]),
            opset_imports=opsets).SerializeToString(),
    }  # fmt: skip


def median_us(session: Any, feeds: dict[str, np.ndarray], runs: int = 3000) -> float:
    for _ in range(runs // 10):
        session.run(None, feeds)
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        session.run(None, feeds)
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/attention_fusion.json")
    args = parser.parse_args()
    os.sched_setaffinity(0, {0})
    weights = ROOT / "weights"
    manifest = json.loads((weights / "manifest.json").read_text())
    default = manifest_default(weights)
    entry = next(e for e in manifest["files"].values() if e["kind"] == default)
    width, heads = entry["config"]["d_model"], entry["config"]["heads"]
    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    sessions = {name: ort.InferenceSession(g, options, providers=["CPUExecutionProvider"])
                for name, g in graphs(width, heads).items()}  # fmt: skip
    rng = np.random.default_rng(0)
    result: dict[str, Any] = {"model": default, "d_model": width, "heads": heads,
                              "queries": QUERIES, "keys": KEYS, "batches": {}}  # fmt: skip
    print(f"{'batch':>5} {'unfused µs':>18} {'fused µs':>18} {'fused / unfused':>16}")
    for batch in (1, 32):
        bias = np.where(rng.random((batch, 1, 1, KEYS)) < 0.2, -1e9, 0.0).astype(np.float32)
        feeds = {"q": rng.normal(size=(batch, QUERIES, width)).astype(np.float32),
                 "kv": rng.normal(size=(batch, KEYS, 2 * width)).astype(np.float32)}  # fmt: skip
        per = {"unfused": {**feeds, "bias": bias},
               "fused": {**feeds, "bias": np.ascontiguousarray(
                   np.broadcast_to(bias, (batch, 1, QUERIES, KEYS)))}}  # fmt: skip
        a, b = (sessions[k].run(None, per[k])[0] for k in ("unfused", "fused"))
        diff = float(np.abs(a - b).max())
        if diff > 1e-5:
            raise SystemExit(f"the fused block answers otherwise (max difference {diff})")
        times: dict[str, list[float]] = {"unfused": [], "fused": []}
        for _ in range(args.rounds):
            for name in times:
                times[name].append(round(median_us(sessions[name], per[name]), 1))
        u, f = statistics.median(times["unfused"]), statistics.median(times["fused"])
        result["batches"][str(batch)] = {**times, "max_difference": diff,
                                         "fused_over_unfused": round(f / u, 3)}  # fmt: skip
        print(f"{batch:>5} {times['unfused']!s:>18} {times['fused']!s:>18} {f / u:>16.3f}")
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

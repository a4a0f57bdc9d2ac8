"""ONNX Runtime latency of the shipped models, one intra-op thread.

    python -m bench onnx_latency [--weights weights] [--repeats 500] [--reference FILE]
                                 [--out bench/results/onnx_latency.json]

Targets: MM-ITF B=1 ≤ 0.5 ms, B=64 with T=11 (10 objects and the non-object token)
≤ 10 ms. Medians and 95th percentiles over ``--repeats`` runs after a warm-up, each case measured in
three interleaved rounds on this noisy 2-core machine.

Beside the shipped files it times the same checkpoints traced by ``torch.onnx.export`` (what
``mmitf export`` wrote before ``model_export/graph.py``; rows ``mmitf3 (traced)``): what the
hand-written graph buys. ``--reference FILE`` times another MM-ITF file in the same interleaved
rounds (for example the default model of an earlier commit, ``git show REV:weights/mmitf3.onnx >
/tmp/before.onnx``) and prints each shipped model's median over the reference's, case by case.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.inference.engine import BaselineEngine, MMITFEngine  # noqa: E402
from bench import write_results  # noqa: E402
from model_export.export import random_batch  # noqa: E402

CASES = ((1, 11), (8, 11), (16, 11), (32, 11), (64, 11), (64, 13))
TARGETS_MS = {(1, 11): 0.5, (64, 11): 10.0}


def traced(checkpoint: Path, out: Path) -> Path:
    """The checkpoint's model traced by PyTorch's exporter (opset 18, dynamic B and T)."""
    import io
    import warnings
    from contextlib import redirect_stdout

    import torch

    from model_export.export import _torch_inputs
    from model_export.train import load_checkpoint

    _, model, _ = load_checkpoint(checkpoint)
    example = _torch_inputs(random_batch(4, 6, np.random.default_rng(0)))
    names = ["pose", "objects", "relation", "mask"]
    axes = {"pose": {0: "B"}, "objects": {0: "B", 1: "T"}, "relation": {0: "B", 1: "T"},
            "mask": {0: "B", 1: "T"}, "scores": {0: "B", 1: "T"}}  # fmt: skip
    with warnings.catch_warnings(), redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        torch.onnx.export(model.eval(), example, str(out), input_names=names,
                          output_names=["scores"], dynamic_axes=axes, opset_version=18,
                          dynamo=False)  # fmt: skip
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", type=Path, default=ROOT / "weights")
    parser.add_argument("--repeats", type=int, default=500)
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/onnx_latency.json")
    parser.add_argument("--reference", type=Path, help="another MM-ITF file to compare against")
    args = parser.parse_args()
    manifest = json.loads((args.weights / "manifest.json").read_text())
    rng = np.random.default_rng(0)
    batches = {case: random_batch(*case, rng) for case in CASES}
    engines: dict[str, MMITFEngine | BaselineEngine] = {}
    nodes: dict[str, int] = {}  # each MM-ITF graph's node count, as written
    with tempfile.TemporaryDirectory() as tmp:
        for name, entry in manifest["files"].items():
            path = args.weights / name
            if entry["kind"] == "baseline":
                engines[name] = BaselineEngine(path, threads=1)
                continue
            graphs = {name: path}
            if entry["kind"] == "mmitf3":
                ckpt = args.weights / entry["checkpoint"]["path"]
                graphs[f"{name} (traced)"] = traced(ckpt, Path(tmp) / name)
            for label, graph in graphs.items():
                engines[label] = MMITFEngine(graph, threads=1)  # loaded: the file may go
                nodes[label] = len(onnx.load(str(graph)).graph.node)
    if args.reference is not None:
        engines["reference"] = MMITFEngine(args.reference, threads=1)
        nodes["reference"] = len(onnx.load(str(args.reference)).graph.node)
    print("graph nodes:", nodes)
    times: dict[tuple[str, tuple[int, int]], list[float]] = {}
    for _ in range(3):  # interleaved rounds
        for name, engine in engines.items():
            for case, batch in batches.items():
                if isinstance(engine, BaselineEngine):
                    landmarks = batch.pose.astype(np.float64) * [640.0, 480.0]
                    run = lambda e=engine, lm=landmarks: e.pointing(lm)  # noqa: E731
                else:
                    run = lambda e=engine, b=batch: e.scores(b)  # noqa: E731
                for _ in range(20):
                    run()
                for _ in range(args.repeats // 3):
                    t = time.perf_counter()
                    run()
                    times.setdefault((name, case), []).append(time.perf_counter() - t)
    rows = []
    print(f"{'model':22} {'B':>3} {'T':>3} {'median ms':>10} {'p95 ms':>8} {'target':>8}")
    for (name, (b, t)), ts in times.items():
        med, p95 = float(np.median(ts) * 1e3), float(np.quantile(ts, 0.95) * 1e3)
        target = TARGETS_MS.get((b, t)) if "mmitf" in name and "traced" not in name else None
        rows.append({"model": name, "B": b, "T": t, "median_ms": round(med, 3),
                     "p95_ms": round(p95, 3), "target_ms": target})  # fmt: skip
        shown = f"≤ {target:g}" if target else ""
        print(f"{name:22} {b:3d} {t:3d} {med:10.3f} {p95:8.3f} {shown:>8}")
    ratios = []
    if args.reference is not None:
        ref = {(r["B"], r["T"]): r["median_ms"] for r in rows if r["model"] == "reference"}
        print(f"\nmedian over the reference ({args.reference.name})")
        for r in rows:
            if r["model"] in ("reference",) or "traced" in r["model"] or "mmitf" not in r["model"]:
                continue
            ratio = r["median_ms"] / ref[(r["B"], r["T"])]
            ratios.append({"model": r["model"], "B": r["B"], "T": r["T"], "ratio": round(ratio, 3)})
            print(f"{r['model']:22} {r['B']:3d} {r['T']:3d} {ratio:10.2f}")
    result = {"threads": 1, "nodes": nodes, "rows": rows, "reference": str(args.reference),
              "ratios": ratios}  # fmt: skip
    write_results(args.out, result)


if __name__ == "__main__":
    main()

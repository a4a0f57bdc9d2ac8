"""ONNX Runtime session options against the served session's, on the keypoints body.

    python -m bench ort_options [--rounds 5] [--out bench/results/ort_options.json]

The served session's options (``app.inference.engine``: one intra-op thread, ORT_ENABLE_ALL)
against the extended and basic graph optimisation levels, no memory pattern, no CPU arena, and
intra-op spinning off, on the keypoints body's features.

Pinned to core 0; per model and batch size (1 and 32) every variant runs 200 timed calls after
20 warm ones, round after round; each variant's ratio to the served options is the median of the
per-round ratios (this machine's speed moves within minutes).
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import onnxruntime as ort  # noqa: E402

from app.features import collate, encode_hand  # noqa: E402
from bench import write_results  # noqa: E402
from bench.peers import body_1280x720  # noqa: E402

LEVELS = ort.GraphOptimizationLevel
VARIANTS: dict[str, dict[str, Any]] = {
    "served (ENABLE_ALL)": {},
    "ENABLE_EXTENDED": {"level": LEVELS.ORT_ENABLE_EXTENDED},
    "ENABLE_BASIC": {"level": LEVELS.ORT_ENABLE_BASIC},
    "no memory pattern": {"mem_pattern": False},
    "no CPU arena": {"arena": False},
    "intra-op spinning off": {"config": {"session.intra_op.allow_spinning": "0"}},
}


def session(
    path: Path,
    level: Any = LEVELS.ORT_ENABLE_ALL,
    mem_pattern: bool = True,
    arena: bool = True,
    config: dict[str, str] | None = None,
) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = level
    opts.enable_mem_pattern = mem_pattern
    opts.enable_cpu_mem_arena = arena
    for k, v in (config or {}).items():
        opts.add_session_config_entry(k, v)
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/ort_options.json")
    args = parser.parse_args()
    os.sched_setaffinity(0, {0})
    body = json.loads(body_1280x720())
    size = (body["image"]["width"], body["image"]["height"])
    hand = encode_hand(
        body["hands"][0]["landmarks"], [o["centroid"] for o in body["objects"]], size
    )
    results: dict[str, Any] = {}
    for model in ("mmitf3.onnx", "mmitf3-hand-loc.onnx"):
        sessions = {name: session(ROOT / "weights" / model, **kw) for name, kw in VARIANTS.items()}
        for batch in (1, 32):
            inputs = collate([hand] * batch).as_inputs()
            ms: dict[str, list[float]] = {name: [] for name in VARIANTS}
            for _ in range(args.rounds):
                for name, s in sessions.items():
                    names = {i.name for i in s.get_inputs()}
                    feeds = {k: v for k, v in inputs.items() if k in names}
                    for _ in range(20):
                        s.run(["scores"], feeds)
                    times = []
                    for _ in range(200):
                        t = time.perf_counter()
                        s.run(["scores"], feeds)
                        times.append(time.perf_counter() - t)
                    ms[name].append(statistics.median(times) * 1e3)
            served = ms["served (ENABLE_ALL)"]
            rows = {
                name: {
                    "median_ms": round(statistics.median(v), 4),
                    "ratio": round(
                        statistics.median(a / b for a, b in zip(v, served, strict=True)), 3
                    ),
                    "rounds_ms": [round(x, 4) for x in v],
                }
                for name, v in ms.items()
            }
            results[f"{model} B={batch}"] = rows
            print(f"\n{model}, batch {batch}:  median ms, ratio to the served options")
            for name, row in rows.items():
                print(f"  {name:24} {row['median_ms']:8.3f}  {row['ratio']:.3f}")
    write_results(args.out, results)


if __name__ == "__main__":
    main()

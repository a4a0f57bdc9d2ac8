"""Keypoints at four times the measured capacity, admission by the expected wait on and off.

    python -m bench overload [--seconds 10] [--rounds 2] [--out bench/results/overload.json]

The server is pinned to core 0 and this load to core 1 (as ``bench/load.py``). Each round, for
each configuration: the capacity is measured closed-loop at 32 connections for 3 s, then
requests are scheduled open-loop at four times it for ``--seconds`` over 1024 connections
(latency counted from the scheduled send). Configurations:

- ``admission``: the defaults (``MMITF_MAX_QUEUE_WAIT_MS=250``): what would wait longer is
  refused at once with 503 and Retry-After (``app/http/admission.py``, at the head of the route);
- ``deadline only``: ``MMITF_MAX_QUEUE_WAIT_MS=0``, only each request's deadline (2 s) refuses:
  everything admitted waits.

Printed per configuration: the capacity, the 200s a second (goodput) and its share of the
capacity, the 503s and 504s, the admitted p50 / p99, the p50 of a refusal, and how many
scheduled requests were answered within the run (the rest waited on the client's connections).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import write_results  # noqa: E402
from bench.load import (  # noqa: E402
    CLIENT_CORE,
    Server,
    closed_loop,
    http_request,
    keypoints_body,
    open_loop,
)

CONFIGS = {"admission": {}, "deadline only": {"MMITF_MAX_QUEUE_WAIT_MS": "0"}}


async def run(port: int, seconds: float) -> dict[str, Any]:
    request = http_request("/predict", keypoints_body(), "application/json")
    await closed_loop(port, request, 16, 1.0)  # warm
    capacity = (await closed_loop(port, request, 32, 3.0))["rps"]
    answers: list[tuple[int, float, bytes, bytes, float]] = []
    start = time.perf_counter()
    await open_loop(port, request, 4 * capacity, seconds, connections=1024, answers=answers)
    took = time.perf_counter() - start
    ok = [a[1] for a in answers if a[0] == 200]
    shed = [a[1] for a in answers if a[0] == 503]

    def q(values: list[float], p: float) -> float | None:
        return round(float(np.quantile(values, p)) * 1e3, 1) if values else None

    return {
        "capacity_rps": capacity,
        "offered_rps": round(4 * capacity, 1),
        "goodput_rps": round(len(ok) / took, 1),
        "goodput_share": round(len(ok) / took / capacity, 2),
        "503": len(shed),
        "504": sum(a[0] == 504 for a in answers),
        "admitted_p50_ms": q(ok, 0.5),
        "admitted_p99_ms": q(ok, 0.99),
        "refused_p50_ms": q(shed, 0.5),
        "run_s": round(took, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "overload.json")
    args = parser.parse_args()
    os.sched_setaffinity(0, {CLIENT_CORE})
    results: dict[str, list[dict[str, Any]]] = {name: [] for name in CONFIGS}
    for r in range(args.rounds):
        for name, env in CONFIGS.items():
            server = Server({"MMITF_LOG_LEVEL": "warning", **env})
            try:
                row = asyncio.run(run(server.port, args.seconds))
            finally:
                server.stop()
            results[name].append(row)
            print(f"round {r + 1} {name:>14}: " + json.dumps(row), flush=True)
    print(f"\n{'':>14} {'capacity':>9} {'goodput':>8} {'share':>6} {'503':>6} {'504':>6} "
          f"{'ok p50':>8} {'ok p99':>8} {'503 p50':>8} {'run s':>6}")  # fmt: skip
    for name, rows in results.items():
        for row in rows:
            print(f"{name:>14} {row['capacity_rps']:>9} {row['goodput_rps']:>8} "
                  f"{row['goodput_share']:>6} {row['503']:>6} {row['504']:>6} "
                  f"{row['admitted_p50_ms']!s:>8} {row['admitted_p99_ms']!s:>8} "
                  f"{row['refused_p50_ms']!s:>8} {row['run_s']:>6}")  # fmt: skip
    write_results(args.out, {"seconds": args.seconds, "results": results})


if __name__ == "__main__":
    main()

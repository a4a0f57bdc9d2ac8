"""Event latency: how long a stream that points steadily takes to get its ``selected`` event.

    python -m bench events [--runs 20] [--out bench/results/events.json]

A stream points steadily at one object at 30 frames a second; measured: how long from its
first frame until the answer that carries ``selected`` arrives (``app/events.py``).

Starts ``mmitf serve`` (pinned to core 0, this client on core 1). Each run opens a stream, sends
keypoints messages (a pointing hand of the simulator and its ten objects) at 30 a second, and
stops at the selection. The target: the hold time (``hold_ms``, 300 ms by default) plus at most
two frames (66.7 ms), beside the answer's own latency; also run with ``hold_ms`` 100.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import write_results  # noqa: E402
from bench.load import CLIENT_CORE, Server, keypoints_body  # noqa: E402

FPS = 30.0


async def one(port: int, message: str, config: dict[str, Any]) -> tuple[float, float]:
    """Seconds from the first frame sent to the answer with ``selected``, and the mean answer
    latency of the frames before it."""
    import websockets

    async with websockets.connect(f"ws://127.0.0.1:{port}/stream") as ws:
        await ws.send(json.dumps({"type": "config", **config}))
        start = time.perf_counter()
        lags = []
        k = 0
        while True:
            sent = time.perf_counter()
            await ws.send(message)
            m = json.loads(await ws.recv())
            lags.append(time.perf_counter() - sent)
            if any(e["event"] == "selected" for e in m.get("events", [])):
                return time.perf_counter() - start, statistics.fmean(lags)
            k += 1
            if k > 10 * FPS:
                raise RuntimeError("no selection within 10 s")
            await asyncio.sleep(max(0.0, start + k / FPS - time.perf_counter()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "events.json")
    args = parser.parse_args()
    os.sched_setaffinity(0, {CLIENT_CORE})
    message = keypoints_body().decode()
    server = Server({"MMITF_LOG_LEVEL": "warning"})
    results = {}
    try:
        for hold in (300.0, 100.0):
            runs = [asyncio.run(one(server.port, message, {"hold_ms": hold}))
                    for _ in range(args.runs)]  # fmt: skip
            took = sorted(r[0] * 1e3 for r in runs)
            lag = statistics.fmean(r[1] for r in runs) * 1e3
            over = [t - hold for t in took]
            results[f"hold_{hold:.0f}ms"] = {
                "runs": args.runs,
                "selected_ms_median": round(statistics.median(took), 1),
                "selected_ms_max": round(took[-1], 1),
                "over_hold_ms_median": round(statistics.median(over), 1),
                "over_hold_ms_max": round(max(over), 1),
                "answer_latency_ms_mean": round(lag, 2),
                "within_hold_plus_two_frames": all(o <= 2000 / FPS + lag for o in over),
            }
    finally:
        server.stop()
    print(f"{'':>12} {'selected p50':>13} {'max':>8} {'over hold p50':>14} {'max':>8} "
          f"{'answer ms':>10} {'<= hold + 2 frames':>19}")  # fmt: skip
    for name, r in results.items():
        print(f"{name:>12} {r['selected_ms_median']:>13} {r['selected_ms_max']:>8} "
              f"{r['over_hold_ms_median']:>14} {r['over_hold_ms_max']:>8} "
              f"{r['answer_latency_ms_mean']:>10} "
              f"{r['within_hold_plus_two_frames']!s:>19}")  # fmt: skip
    write_results(args.out, {"fps": FPS, "results": results})


if __name__ == "__main__":
    main()

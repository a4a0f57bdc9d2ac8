"""Soak: mixed traffic for minutes, the service's resources printed every minute.

    python -m bench soak [--minutes 10] [--out bench/results/soak.json]

Starts ``mmitf serve`` (pinned to core 0, this load on core 1, as ``bench/load.py``) and runs at
once, for ``--minutes``:

- keypoints JSON (21 landmarks, 10 objects) from 8 keep-alive connections, closed loop;
- the real 640 x 480 tabletop JPEG with its objects, as multipart, 4 a second;
- websocket streams that come and go: two at a time, each sending that JPEG at 15 frames a
  second for 5 to 20 s, then closing (and one in five closing without a close frame);
- a client that connects, sends half a request and vanishes, 10 a second.

Every minute it prints the server's RSS, threads and open files, and each kind's requests, p99
and errors over that minute. Flat is the target: the table ends with each resource's change
from the second minute to the last (the first holds the warm-up: MediaPipe instances, ORT
arenas).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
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
    frame_640x480,
    http_request,
    keypoints_body,
    multipart,
    response,
)
from tests.load import resources  # noqa: E402


class Window:
    """Latencies and errors of one kind of traffic since the last minute's report."""

    def __init__(self) -> None:
        self.latencies: list[float] = []
        self.errors = 0

    def take(self) -> dict[str, Any]:
        lat, errors = self.latencies, self.errors
        self.latencies, self.errors = [], 0
        return {
            "n": len(lat),
            "p99_ms": round(float(np.quantile(lat, 0.99)) * 1e3, 1) if lat else None,
            "errors": errors,
        }


async def requests(
    port: int, request: bytes, window: Window, end: float, rate: float | None = None
) -> None:
    """One keep-alive connection sending ``request``: flat out, or ``rate`` a second."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        while time.monotonic() < end:
            t = time.perf_counter()
            writer.write(request)
            status, _, _ = await response(reader)
            window.latencies.append(time.perf_counter() - t)
            window.errors += status != 200
            if rate is not None:
                await asyncio.sleep(max(0.0, 1 / rate - (time.perf_counter() - t)))
    finally:
        writer.close()


async def streams(
    port: int, jpeg: bytes, objects: list[Any], window: Window, end: float, rng: random.Random
) -> None:
    import websockets

    while time.monotonic() < end:
        seconds = rng.uniform(5, 20)
        abrupt = rng.random() < 0.2
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}/stream", max_size=None)
            await ws.send(json.dumps({"type": "objects", "objects": objects}))
            sent: dict[int, float] = {}

            async def receive(ws: Any = ws, sent: dict[int, float] = sent) -> None:
                async for message in ws:
                    m = json.loads(message)
                    if m.get("type") == "prediction":
                        window.latencies.append(time.perf_counter() - sent[m["seq"]])
                    else:
                        window.errors += 1

            reader = asyncio.create_task(receive())
            start = time.perf_counter()
            k = 0
            while time.perf_counter() - start < seconds and time.monotonic() < end:
                sent[k] = time.perf_counter()
                await ws.send(jpeg)
                k += 1
                await asyncio.sleep(max(0.0, start + k / 15 - time.perf_counter()))
            await asyncio.sleep(0.3)
            reader.cancel()
            if abrupt:  # gone without a close frame: the server finds out from the socket
                ws.transport.abort()
            else:
                await ws.close()
        except Exception:  # a stream refused or broken counts as an error
            window.errors += 1
            await asyncio.sleep(1)


async def vanishing(port: int, request: bytes, end: float) -> None:
    while time.monotonic() < end:
        try:
            _, writer = await asyncio.open_connection("127.0.0.1", port)
            writer.write(request[: len(request) // 2])
            await writer.drain()
            writer.transport.abort()
        except OSError:
            pass
        await asyncio.sleep(0.1)


async def soak(server: Server, minutes: float) -> list[dict[str, Any]]:
    kp = http_request("/predict", keypoints_body(), "application/json")
    jpeg, objects = frame_640x480()
    form, content_type = multipart(jpeg, objects)
    img = http_request("/predict", form, content_type)
    end = time.monotonic() + minutes * 60
    windows = {"keypoints": Window(), "image": Window(), "stream": Window()}
    rng = random.Random(1)
    tasks = [asyncio.create_task(requests(server.port, kp, windows["keypoints"], end))
             for _ in range(8)]  # fmt: skip
    tasks.append(asyncio.create_task(requests(server.port, img, windows["image"], end, 4.0)))
    tasks += [asyncio.create_task(streams(server.port, jpeg, objects, windows["stream"], end, rng))
              for _ in range(2)]  # fmt: skip
    tasks.append(asyncio.create_task(vanishing(server.port, kp, end)))
    rows = []
    started = time.monotonic()
    minute = 0
    while time.monotonic() < end:
        await asyncio.sleep(min(60.0, max(0.0, end - time.monotonic())))
        minute += 1
        row = {"minute": minute, "at_s": round(time.monotonic() - started)}
        row |= resources(server.proc.pid)
        row |= {k: w.take() for k, w in windows.items()}
        rows.append(row)
        print(_line(row), flush=True)
    await asyncio.gather(*tasks, return_exceptions=True)
    return rows


def _line(row: dict[str, Any]) -> str:
    kinds = "  ".join(
        f"{k} {row[k]['n']:>6} p99 {row[k]['p99_ms'] or 0:>7.1f} ms err {row[k]['errors']}"
        for k in ("keypoints", "image", "stream")
    )
    return (f"{row['minute']:>4} {row['rss_mb']:>8.1f} {row['threads']:>7} "
            f"{row['open_files']:>5}  {kinds}")  # fmt: skip


def main() -> None:
    import os

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "soak.json")
    args = parser.parse_args()
    os.sched_setaffinity(0, {CLIENT_CORE})
    server = Server({"MMITF_LOG_LEVEL": "warning"})
    print("minute   RSS MB threads files  (per minute: requests or stream frames answered)")
    try:
        rows = asyncio.run(soak(server, args.minutes))
    finally:
        server.stop()
    if len(rows) >= 3:
        first, last = rows[1], rows[-1]
        drift = {k: round(last[k] - first[k], 1) for k in ("rss_mb", "threads", "open_files")}
    else:
        drift = {}
    print("change from minute 2 to the last:", drift)
    write_results(args.out, {"minutes": args.minutes, "rows": rows, "drift": drift})


if __name__ == "__main__":
    main()

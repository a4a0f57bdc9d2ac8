"""Streams that come and go: the server's memory and threads as connections open and close.

    python -m bench stream_churn [--streams 180] [--every 15] [--out FILE]

(``FILE`` defaults to ``bench/results/stream_churn.json``.)

Starts ``mmitf serve`` pinned to core 0 (``bench/load.py``'s server) and, from core 1, opens
``--streams`` websocket streams one after another, each taking its own MediaPipe detector:

- ``answered``: the scene's objects, one 640 x 480 frame, its answer, a clean close;
- ``dropped``: the objects and three frames, then the TCP connection cut at once (a client that
  crashes, or a network that goes, while its first frames are in flight).

The server's RSS and thread count are read from ``/proc`` every ``--every`` streams (2 s after the
last close, so that the released detector is closed and the spare refilled), then while eight
streams are open at once, each answered. A server that leaks a detector per stream grows by tens
of MB and two threads each; one that does not levels off.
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import load, write_results  # bench/load.py: the server, the frame, the cores


def _proc(pid: int) -> tuple[float, int]:
    """(RSS in MB, threads) of the server process."""
    rss = float("nan")
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            rss = round(int(line.split()[1]) / 1024, 1)
    return rss, sum(1 for _ in Path(f"/proc/{pid}/task").iterdir())


async def _stream(
    port: int,
    jpeg: bytes,
    objects: list[dict[str, Any]],
    drop: bool,
    hold: asyncio.Event | None = None,
    answered: list[int] | None = None,
) -> str | None:
    """One stream: ``None`` when its frame was answered (or not waited for), else the error's
    code; ``hold``: stay open after the answer (counted in ``answered``) until it is set."""
    import websockets

    async with websockets.connect(f"ws://127.0.0.1:{port}/stream", max_size=None) as ws:
        await ws.send(json.dumps({"type": "objects", "objects": objects}))
        await ws.send(jpeg)
        if drop:
            await ws.send(jpeg)
            await ws.send(jpeg)
            ws.transport.abort()
            return None
        answer = json.loads(await ws.recv())
        if hold is not None and answered is not None:
            answered.append(1)
            await hold.wait()
        return None if answer.get("type") == "prediction" else str(answer["error"]["code"])


def churn(streams: int, every: int, drop: bool) -> dict[str, Any]:
    jpeg, objects = load.frame_640x480()
    server = load.Server(load.BATCHING_ON)
    try:
        pid = server.proc.pid  # taskset execs the server in the same process
        time.sleep(2)
        rss, threads = _proc(pid)
        samples = [{"streams": 0, "rss_mb": rss, "threads": threads}]
        errors: list[str] = []  # the codes of the frames answered with an error
        for k in range(1, streams + 1):
            error = asyncio.run(_stream(server.port, jpeg, objects, drop))
            errors += [error] if error else []
            if k % every == 0 or k == streams:
                time.sleep(2)
                rss, threads = _proc(pid)
                samples.append({"streams": k, "rss_mb": rss, "threads": threads})
                print(f"  {k:4d} streams: RSS {rss:7.1f} MB, {threads} threads", flush=True)

        async def eight() -> tuple[float, int]:
            """Eight streams open at once, each answered: the server then."""
            hold, answered = asyncio.Event(), []
            opened = [
                asyncio.create_task(_stream(server.port, jpeg, objects, False, hold, answered))
                for _ in range(8)
            ]
            deadline = time.monotonic() + 120
            while len(answered) < 8 and time.monotonic() < deadline:
                await asyncio.sleep(0.2)
            await asyncio.sleep(1)
            at = _proc(pid)
            hold.set()
            eight_errors.extend(e for e in await asyncio.gather(*opened) if e)
            return at

        eight_errors: list[str] = []
        rss, threads = asyncio.run(eight())
    finally:
        server.stop()
    return {
        "samples": samples,
        "errors": errors,
        "eight_open_at_once": {"rss_mb": rss, "threads": threads, "errors": eight_errors},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--streams", type=int, default=180)
    parser.add_argument("--every", type=int, default=15)
    parser.add_argument("--out", type=Path, default=load.ROOT / "bench/results/stream_churn.json")
    args = parser.parse_args()
    os.sched_setaffinity(0, {load.CLIENT_CORE})
    result: dict[str, Any] = {"streams": args.streams}
    for mode in ("answered", "dropped"):
        print(f"{mode}:", flush=True)
        result[mode] = churn(args.streams, args.every, drop=mode == "dropped")
    print(f"\n{'streams opened and closed':28}" + "".join(
        f"{s['streams']:>12}" for s in result["answered"]["samples"]))  # fmt: skip
    for mode in ("answered", "dropped"):
        samples = result[mode]["samples"]
        print(f"{mode + ', RSS MB':28}" + "".join(f"{s['rss_mb']:>12.0f}" for s in samples))
        print(f"{mode + ', threads':28}" + "".join(f"{s['threads']:>12}" for s in samples))
        last = result[mode]["eight_open_at_once"]
        print(f"{'':28}frames answered with an error: {result[mode]['errors'] or 'none'}")
        print(f"{'':28}then eight open at once: RSS {last['rss_mb']:.0f} MB, "
              f"{last['threads']} threads, errors: {last['errors'] or 'none'}")  # fmt: skip
    write_results(args.out, result)


if __name__ == "__main__":
    main()

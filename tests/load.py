"""The test suite's HTTP/1.1 load client: raw keep-alive connections on asyncio streams, so that
one Python core can offer a one-core service more than it serves (an HTTP library's client is
slower than the service). Closed loop (each connection sends its next request when the last is
answered) and open loop (requests at a fixed rate, each timed from its schedule); and the
resources of a process, from ``/proc``."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path
from typing import Any

import numpy as np

# what one answer was: status, latency (s), head, body, seconds from its write to its answer
Answer = tuple[int, float, bytes, bytes, float]


def http_request(path: str, body: bytes, content_type: str, *headers: str) -> bytes:
    """A ``POST`` of ``body`` as raw HTTP/1.1 bytes, with ``headers`` (``Name: value``)."""
    extra = "".join(f"{h}\r\n" for h in headers)
    head = (
        f"POST {path} HTTP/1.1\r\nHost: mmitf\r\nContent-Type: {content_type}\r\n"
        f"Content-Length: {len(body)}\r\n{extra}\r\n"
    )
    return head.encode() + body


async def response(reader: asyncio.StreamReader) -> tuple[int, bytes, bytes]:
    """One HTTP/1.1 response: its status, body and head (status line and headers)."""
    head = await reader.readuntil(b"\r\n\r\n")
    status = int(head.split(b" ", 2)[1])
    length = 0
    for line in head.split(b"\r\n"):
        if line[:15].lower() == b"content-length:":
            length = int(line[15:])
    return status, await reader.readexactly(length), head


async def closed_loop(
    port: int,
    request: bytes,
    connections: int,
    seconds: float,
    bodies: list[bytes] | None = None,
    latencies: list[float] | None = None,
    answers: list[Answer] | None = None,
) -> dict[str, Any]:
    """``connections`` clients each sending the next request when the last is answered; the
    answers' bodies (of the 200s) go to ``bodies`` when given, every latency to ``latencies``,
    every answer to ``answers``."""
    latencies = [] if latencies is None else latencies
    first = len(latencies)
    errors = 0
    end = time.perf_counter() + seconds

    async def worker() -> None:
        nonlocal errors
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        try:
            while time.perf_counter() < end:
                t = time.perf_counter()
                writer.write(request)
                status, body, head = await response(reader)
                took = time.perf_counter() - t
                latencies.append(took)
                if answers is not None:
                    answers.append((status, took, head, body, took))
                if status != 200:
                    errors += 1
                elif bodies is not None:
                    bodies.append(body)
        finally:
            writer.close()

    start = time.perf_counter()
    await asyncio.gather(*(worker() for _ in range(connections)))
    return summary(latencies[first:], time.perf_counter() - start, errors)


async def open_loop(
    port: int,
    request: bytes,
    rate: float,
    seconds: float,
    *,
    connections: int = 64,
    answers: list[Answer] | None = None,
) -> dict[str, Any]:
    """Requests scheduled at a constant rate over a pool of connections; a request's latency runs
    from its scheduled time, so a stall counts against every request it delays."""
    pool: asyncio.Queue[tuple[asyncio.StreamReader, asyncio.StreamWriter]] = asyncio.Queue()
    for _ in range(connections):
        pool.put_nowait(await asyncio.open_connection("127.0.0.1", port))
    latencies: list[float] = []
    errors = 0
    start = time.perf_counter()
    n = int(rate * seconds)

    async def one(at: float) -> None:
        nonlocal errors
        reader, writer = await pool.get()
        sent = time.perf_counter()
        writer.write(request)
        status, body, head = await response(reader)
        if status != 200:
            errors += 1
        done = time.perf_counter()
        latencies.append(done - at)
        if answers is not None:
            answers.append((status, latencies[-1], head, body, done - sent))
        pool.put_nowait((reader, writer))

    tasks = []
    for k in range(n):
        at = start + k / rate
        delay = at - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        tasks.append(asyncio.create_task(one(at)))
    await asyncio.gather(*tasks)
    while not pool.empty():
        pool.get_nowait()[1].close()
    return summary(latencies, time.perf_counter() - start, errors)


def summary(latencies: list[float], elapsed: float, errors: int) -> dict[str, Any]:
    if not latencies:
        return {"requests": 0, "rps": 0.0, "errors": errors}
    q = np.quantile(latencies, [0.5, 0.95, 0.99])
    return {
        "requests": len(latencies),
        "rps": round(len(latencies) / elapsed, 1),
        "p50_ms": round(float(q[0]) * 1e3, 3),
        "p95_ms": round(float(q[1]) * 1e3, 3),
        "p99_ms": round(float(q[2]) * 1e3, 3),
        "errors": errors,
    }


def resources(pid: int) -> dict[str, float]:
    """A process's resident memory (MB), threads and open files."""
    status = dict(
        line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines()
    )
    return {
        "rss_mb": round(int(status["VmRSS"].split()[0]) / 1024, 1),
        "threads": int(status["Threads"]),
        "open_files": len(list(Path(f"/proc/{pid}/fd").iterdir())),
    }

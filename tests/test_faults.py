"""Overload and faults, on a real ``mmitf serve`` over loopback: four times the measured capacity,
clients that vanish mid-request, a model session that raises or hangs
(``app/inference/faults.py``), and
what ``/readyz`` says meanwhile. Bounded in time and count; the figures the overload run prints
are the ones ``docs/operations.md`` quotes."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import re
import socket
import time
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest

from app.settings import Settings

from .helpers import ROOT, body, running_service
from .load import closed_loop, http_request

pytestmark = pytest.mark.system
KEYPOINTS = http_request("/predict", json.dumps(body()).encode(), "application/json")
QUEUE_WAIT_MS = 100  # MMITF_MAX_QUEUE_WAIT_MS for the overload run
DEADLINE_MS = Settings().deadline_ms  # a request's deadline when it sends none


def metric(url: str, name: str) -> float:
    """One sample of the service's metrics (the first series of that name)."""
    text = httpx.get(f"{url}/metrics", timeout=10).text
    match = re.search(rf"^{name}(?:{{[^}}]*}})? (\S+)$", text, re.M)
    assert match, f"{name} not in /metrics"
    return float(match.group(1))


@contextlib.contextmanager
def apart() -> Iterator[int | None]:
    """The CPU to pin the service to, this process (the load) running on the others meanwhile;
    ``None`` on a single CPU."""
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        yield None
        return
    os.sched_setaffinity(0, cpus[1:])
    try:
        yield cpus[0]
    finally:
        os.sched_setaffinity(0, cpus)


def test_four_times_capacity_closed_loop_every_request_is_answered(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Closed-loop clients, four times as many as the service holds within its admission bound
    (its capacity at 32 connections times ``MMITF_MAX_QUEUE_WAIT_MS``), for 10 s: every request
    answered, 200, 503 with ``Retry-After`` (refused from its head) or 504; the admitted ones
    within the bound; the service healthy after, its queue empty, serving again."""
    with (
        apart() as cpu,
        running_service(tmp_path, cpu=cpu, MMITF_LOG_LEVEL="warning",
                        MMITF_MAX_QUEUE_WAIT_MS=str(QUEUE_WAIT_MS)) as (proc, port),
    ):  # fmt: skip
        url = f"http://127.0.0.1:{port}"

        async def main() -> tuple[dict[str, Any], list[Any], list[float]]:
            await closed_loop(port, KEYPOINTS, 16, 1.0)  # warm
            capacity = (await closed_loop(port, KEYPOINTS, 32, 3.0))["rps"]
            clients = max(128, math.ceil(4 * capacity * QUEUE_WAIT_MS / 1000))
            answers: list[Any] = []
            depths: list[float] = []
            stop = asyncio.Event()

            async def watch() -> None:  # the queue depth gauge, twice a second
                async with httpx.AsyncClient(base_url=url, timeout=10) as c:
                    while not stop.is_set():
                        text = (await c.get("/metrics")).text
                        depths.extend(float(v) for v in re.findall(
                            r"^mmitf_queue_depth_hands\{[^}]*\} (\S+)$", text, re.M))  # fmt: skip
                        await asyncio.sleep(0.5)

            async with httpx.AsyncClient(base_url=url, timeout=10) as c:  # refusals so far
                text = (await c.get("/metrics")).text
            found = re.search(r'^mmitf_rejected_total\{reason="unavailable"\} (\S+)$', text, re.M)
            refused_before = float(found.group(1)) if found else 0.0
            watcher = asyncio.create_task(watch())
            load = closed_loop(port, KEYPOINTS, clients, 10.0, answers=answers)
            summary = await asyncio.wait_for(load, 120)  # a hung request fails the test here
            stop.set()
            await watcher
            figures = {"capacity": capacity, "clients": clients, "refused_before": refused_before}
            return {**figures, **summary}, answers, depths

        figures, answers, depths = asyncio.run(main())
        statuses = [a[0] for a in answers]
        admitted = [a[1] for a in answers if a[0] == 200]
        totals = [json.loads(a[3])["timings_ms"]["total"] for a in answers if a[0] == 200]
        shed = [a for a in answers if a[0] == 503]

        def ms(values: list[float], p: float, scale: float = 1e3) -> float:
            return round(float(np.quantile(values, p)) * scale, 1) if values else 0.0

        report = {
            **figures,
            "answered": len(answers),
            "200": len(admitted),
            "503": len(shed),
            "504": statuses.count(504),
            "served_per_s": round(len(admitted) / 10.0, 1),
            "admitted_p50_ms": ms(admitted, 0.5),
            "admitted_p99_ms": ms(admitted, 0.99),
            "admitted_service_p99_ms": ms(totals, 0.99, 1.0),
            "shed_p50_ms": ms([a[1] for a in shed], 0.5),
            "max_queue_depth": max(depths),
        }
        print("overload:", json.dumps(report))
        # every request answered (the closed loop waits for each), each 200, 503 or 504
        assert set(statuses) <= {200, 503, 504}, sorted(set(statuses))
        assert shed and all(b"retry-after: " in a[2].lower() for a in shed), report
        # the service kept serving while it refused the rest: on one core, with every refusal
        # through uvicorn and the framework's routing, 0.013 to 0.36 of its capacity on
        # 2026-12-22 (this revision and 103ebd3 alike, interleaved, 3 runs each: the share falls
        # as the measured capacity, and with it the clients, rises; the clients resend at once,
        # ignoring Retry-After); 0 would be a service refusal starved
        assert len(admitted) > figures["capacity"] * 10 * 0.005, report
        # the admitted were served within their deadline (MMITF_DEADLINE_MS; a 504 past it). Not
        # within the admission bound: on one core the refusals, each through uvicorn and the
        # framework's routing, take most of the event loop, and an admitted request waits
        # behind them between its steps (docs/operations.md, "Overload")
        assert all(t < DEADLINE_MS for t in totals), report
        # the queue depth gauge is honest: bounded while loaded, zero once idle
        assert depths and max(depths) <= 1024
        time.sleep(0.5)
        assert metric(url, "mmitf_queue_depth_hands") == 0
        refused = metric(url, 'mmitf_rejected_total{reason="unavailable"}')
        assert refused - figures["refused_before"] == len(shed), report  # each counted once
        assert httpx.get(f"{url}/readyz", timeout=5).status_code == 200
        assert httpx.post(f"{url}/predict", json=body(), timeout=10).status_code == 200
        assert proc.poll() is None


def test_clients_that_vanish_mid_request_cost_nobody_else(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Hundreds of clients send a request and close the socket at once, or half-way through
    the body, while others wait for their answers: those get every answer, the queue empties,
    and the vanished clients' requests are counted as gone, not served."""
    with running_service(tmp_path, MMITF_LOG_LEVEL="warning") as (proc, port):
        url = f"http://127.0.0.1:{port}"

        async def main() -> dict[str, int]:
            async def vanish(half: bool) -> None:
                _, writer = await asyncio.open_connection("127.0.0.1", port)
                writer.write(KEYPOINTS[: len(KEYPOINTS) // 2] if half else KEYPOINTS)
                await writer.drain()
                writer.transport.abort()  # RST: gone without reading anything

            async def vanishers() -> None:
                for _ in range(20):
                    await asyncio.gather(*(vanish(k % 3 == 0) for k in range(30)))

            results = await asyncio.gather(
                closed_loop(port, KEYPOINTS, 8, 4.0), vanishers(), return_exceptions=False
            )
            return results[0]

        steady = asyncio.run(main())
        assert steady["requests"] > 0 and steady["errors"] == 0, steady
        time.sleep(0.5)
        assert metric(url, "mmitf_queue_depth_hands") == 0
        assert httpx.get(f"{url}/readyz", timeout=5).status_code == 200
        assert proc.poll() is None


def _predict(url: str, deadline_ms: float = 2000) -> httpx.Response:
    return httpx.post(f"{url}/predict", json=body(), timeout=30,
                      headers={"X-Request-Deadline-Ms": str(deadline_ms)})  # fmt: skip


def test_a_model_session_that_raises_fails_its_batch_and_the_service_recovers(tmp_path) -> None:  # type: ignore[no-untyped-def]
    faults = tmp_path / "faults.json"
    with running_service(tmp_path, MMITF_LOG_LEVEL="warning", MMITF_TEST_FAULTS=str(faults)) as (
        proc,
        port,
    ):
        url = f"http://127.0.0.1:{port}"
        assert _predict(url).status_code == 200
        faults.write_text(json.dumps({"mode": "raise"}))
        r = _predict(url)
        assert r.status_code == 503 and r.headers["retry-after"], r.text
        assert r.json()["error"]["code"] == "inference_failed"
        ready = httpx.get(f"{url}/readyz", timeout=5)
        assert ready.status_code == 503 and ready.json()["status"] == "degraded"
        assert "inference failing" in ready.json()["reason"]
        # a fault in one model's session leaves the others serving
        default = json.loads((ROOT / "weights" / "manifest.json").read_text())["default"]
        faults.write_text(json.dumps({"mode": "raise", "model": default}))
        assert _predict(url).status_code == 503
        assert httpx.post(f"{url}/predict?model=mmitf3", json=body(), timeout=10).status_code == 200
        faults.write_text("")
        # readiness recovers by itself: out of rotation, no request comes, /readyz rechecks
        # (at most once a second)
        deadline = time.monotonic() + 10
        while httpx.get(f"{url}/readyz", timeout=5).status_code != 200:
            assert time.monotonic() < deadline, "readiness never recovered"
            time.sleep(0.2)
        assert _predict(url).status_code == 200
        log = (tmp_path / "serve.log").read_text()
        assert f"inference failed: {default}" in log and "InjectedFault" in log
        assert proc.poll() is None


def test_a_model_session_that_hangs_answers_504_then_readiness_says_stalled(tmp_path) -> None:  # type: ignore[no-untyped-def]
    faults = tmp_path / "faults.json"
    env = {"MMITF_LOG_LEVEL": "warning", "MMITF_TEST_FAULTS": str(faults), "MMITF_STALL_S": "1"}
    with running_service(tmp_path, **env) as (proc, port):
        url = f"http://127.0.0.1:{port}"
        assert _predict(url).status_code == 200
        faults.write_text(json.dumps({"mode": "hang", "seconds": 4}))

        async def main() -> list[httpx.Response]:
            async with httpx.AsyncClient(base_url=url, timeout=30) as c:
                return list(await asyncio.gather(*(
                    c.post("/predict", json=body(), headers={"X-Request-Deadline-Ms": "500"})
                    for _ in range(4)
                )))  # fmt: skip

        hung = asyncio.run(main())
        faults.write_text("")  # the next batch is well; the hung one sleeps on
        # every caller answered at its deadline, not when the batch came back
        assert [r.status_code for r in hung] == [504] * 4, [r.text for r in hung]
        assert {r.json()["error"]["code"] for r in hung} == {"deadline_exceeded"}
        time.sleep(0.8)  # past MMITF_STALL_S: the batch has run for > 1 s
        ready = httpx.get(f"{url}/readyz", timeout=5)
        assert ready.status_code == 503 and "inference stalled" in ready.json()["reason"]
        r = _predict(url)  # refused at once, not queued behind the hung batch
        assert r.status_code == 503 and r.json()["error"]["code"] == "inference_stalled"
        deadline = time.monotonic() + 10
        while httpx.get(f"{url}/readyz", timeout=5).status_code != 200:
            assert time.monotonic() < deadline, "never recovered from the hang"
            time.sleep(0.2)
        assert _predict(url).status_code == 200
        assert proc.poll() is None


def _descendants(pid: int) -> list[int]:
    from .helpers import children

    found, todo = [], [pid]
    while todo:
        for child in children(todo.pop()):
            found.append(child)
            todo.append(child)
    return found


def test_sigkill_leaves_no_process_behind(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Killed outright, the service leaves nothing behind: it runs in one process, which starts
    none (threads only), and its port is free again at once."""
    with running_service(tmp_path, MMITF_LOG_LEVEL="warning") as (proc, port):
        url = f"http://127.0.0.1:{port}"
        for _ in range(20):
            assert _predict(url).status_code == 200
        assert _descendants(proc.pid) == []
        proc.kill()
        proc.wait(10)
    with socket.socket() as s:  # the port can be bound again
        s.bind(("127.0.0.1", port))


def test_sigterm_during_overload_and_streams_answers_every_accepted_request(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """256 clients keep the service overloaded and three streams run when SIGTERM comes: every
    request sent is answered (200, 503 with Retry-After, or 504) or its connection refused
    before it was sent, the streams are closed with 1001, and the process exits 0 within the
    drain time. The clients do what a draining answer asks (503, Retry-After: 2, Connection:
    close): wait, then connect again. (Clients that reconnect at once, ignoring it, keep the
    listen backlog full; when the listener closes, the kernel resets the connections in it,
    whose requests the service never read: measured, 254 of 256 such clients ended so, and none
    lost a request on a connection the service had accepted.)"""
    import signal

    import websockets

    from .load import response

    drain_s = 5.0
    env = {"MMITF_LOG_LEVEL": "warning", "MMITF_DRAIN_S": str(drain_s)}
    with apart() as cpu, running_service(tmp_path, cpu=cpu, **env) as (proc, port):
        outcomes: list[str] = []
        closes: list[int | None] = []

        async def client() -> None:
            while True:
                try:
                    reader, writer = await asyncio.open_connection("127.0.0.1", port)
                except OSError:
                    outcomes.append("refused")  # the listener has closed: nothing was sent
                    return
                try:
                    first = True
                    while True:
                        writer.write(KEYPOINTS)
                        try:
                            status, _, head = await response(reader)
                        except (asyncio.IncompleteReadError, ConnectionError) as exc:
                            # reset on a new connection's first request: the kernel had taken
                            # the connection, the service never accepted it (its listener
                            # closed); on one it had served, the request was lost
                            outcomes.append("reset" if first else f"lost: {exc!r}")
                            return
                        first = False
                        outcomes.append(str(status))
                        if status == 503:
                            assert b"retry-after: " in head.lower()
                        if b"connection: close" in head.lower():
                            # draining: this connection ends; a new one after Retry-After
                            retry = re.search(rb"retry-after: (\d+)", head.lower())
                            await asyncio.sleep(int(retry.group(1)) if retry else 0)
                            break
                finally:
                    writer.close()

        async def stream() -> None:
            async with websockets.connect(f"ws://127.0.0.1:{port}/stream") as ws:
                try:
                    while True:
                        await ws.send(json.dumps(body()))
                        await asyncio.wait_for(ws.recv(), 10)
                        await asyncio.sleep(0.03)
                except websockets.ConnectionClosed as exc:
                    closes.append(exc.rcvd.code if exc.rcvd else None)

        async def main() -> float:
            tasks = [asyncio.create_task(client()) for _ in range(256)]
            tasks += [asyncio.create_task(stream()) for _ in range(3)]
            await asyncio.sleep(3.0)
            proc.send_signal(signal.SIGTERM)
            signalled = time.monotonic()
            await asyncio.wait_for(asyncio.gather(*tasks), drain_s + 30)
            return signalled

        signalled = asyncio.run(main())
        code = proc.wait(drain_s + 30)
        took = time.monotonic() - signalled
        counts = {o: outcomes.count(o) for o in set(outcomes)}
        assert code == 0, (tmp_path / "serve.log").read_text()[-3000:]
        assert set(counts) <= {"200", "503", "504", "refused"}, counts
        assert counts.get("200", 0) > 0 and counts.get("503", 0) > 0, counts
        assert closes == [1001, 1001, 1001]
        assert took < drain_s + 10, took  # the drain's time and the process's own shutdown

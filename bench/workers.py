"""More than one core on one machine: ``mmitf serve --workers N`` for N = 1 and 2, interleaved.

    python bench/workers.py [--rounds 2] [--seconds 5] [--stream-seconds 4] [--workers 1 2]
                            [--wrk-cpus 0-1] [--out bench/results/workers.json]

Each round starts, for each N (the order turned by one each round, since this machine's speed
drifts by up to 2x within an hour), ``mmitf serve --workers N`` *unpinned* (``bench/load.py``'s
``Server`` pins to core 0, which would put every worker on one core), waits until every worker
process has answered ``GET /readyz`` with 200 (which worker holds a connection is read from
``/proc``: the socket's inode among each worker's file descriptors), and measures:

- how much CPU each worker takes while idle (2 s; a spinning thread would take a core from the
  others) and its threads;
- keypoints ``POST /predict`` (``bench/load.py``'s body) with wrk, one thread, 32 connections
  (``bench/peers.py``'s ``wrk``), after a 2 s warm-up; wrk runs on the same two cores as the
  server (``--wrk-cpus``, default both, not pinned: with 2 workers on 2 cores the load generator
  must share a core; one wrk thread is light), and its own CPU time is reported (``getrusage``
  of the finished child) beside each worker's (utime + stime from ``/proc/PID/stat``) and the
  connections each worker holds, sampled mid-run;
- the websocket streams held (``bench/load.py``'s ``stream``): N streams at once (connecting
  0.1 s apart, or over 1 s above 10), N raised until a stream answers under 95 % of its frames
  (after its first second) or the worst stream's p95 lag is 100 ms or more; the most that pass.
  Three kinds: the 640 x 480 JPEG with its objects at 30 and at 15 frames/s (MediaPipe
  tracking per frame, heavy: raised by one), and keypoints requests sent as text messages at
  30/s (the same body as above, no MediaPipe: doubled until one fails, then bisected twice;
  every try is in the JSON). ``MMITF_MAX_STREAMS=1024`` so that the service's own cap is not
  what is measured. This process is the streams' client, on the same cores; its CPU time is
  reported too, and where each worker's connections went;
- the memory of each worker after the keypoints run (RSS from ``/proc/PID/status``, and PSS from
  ``/proc/PID/smaps_rollup``: workers share the pages of their libraries and weights, which RSS
  counts in each) and of the whole server (supervisor and ``multiprocessing``'s resource
  tracker included), again after the stream runs.

The CPU time the rest of the machine used during each window (``/proc/stat`` less the server's
and the load generators') is reported as ``others_cores``: another program on these cores lowers
the figures. The scaling ratios (N=2 over N=1) are per round, against the ideal 2.0x.

Each worker listens on a socket of its own (``SO_REUSEPORT``, ``app/server.py``); with uvicorn's
one shared socket, connections that came 0.1 s apart went mostly to one worker (7 of 8 in 10 of
16 tries), which ran out of CPU while the other idled.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import shutil
import socket
import statistics
import sys
import threading
import time
from collections.abc import Callable, Coroutine, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast
from unittest import mock

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import bench.peers as peers  # noqa: E402
from bench.load import Server, frame_640x480, keypoints_body, stream  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")
STREAMS = (("image", 30.0), ("image", 15.0), ("keypoints", 30.0))  # what, frames/s
ANSWERED, LAG_MS = 0.95, 100.0  # a stream is held: ≥ 95 % of its frames answered, p95 lag below
STREAM_ENV = {"MMITF_MAX_STREAMS": "1024"}


# ----------------------------------------------------------------------------- /proc


def cpu_s(pid: int) -> float:
    """The process's CPU time, all its threads, user + system (``/proc/PID/stat``), seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def machine_cpu_s() -> float:
    """The CPU time all programs have used since boot, every core (``/proc/stat``), seconds."""
    values = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    # user nice system idle iowait irq softirq steal guest guest_nice: busy is all but idle,
    # iowait, and guest (already counted in user)
    return (sum(values[:8]) - values[3] - values[4]) / TICK


def children(pid: int) -> list[tuple[int, str]]:
    """The process's children: their pids and command lines."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, IndexError, ValueError):
            continue
        if ppid == pid:
            out.append((int(entry.name), cmdline))
    return sorted(out)


def server_pids(server: Server) -> tuple[list[int], list[int]]:
    """The worker processes serving requests, and every process of the server (the supervisor,
    its workers, ``multiprocessing``'s resource tracker): one of each with a single worker."""
    top = server.proc.pid
    kids = children(top)
    workers = [pid for pid, cmd in kids if "spawn_main" in cmd]
    return (workers or [top]), [top, *(pid for pid, _ in kids)]


def memory_mb(pid: int) -> dict[str, float]:
    """RSS (``/proc/PID/status``) and PSS, its shared pages split among the processes that map
    them (``/proc/PID/smaps_rollup``), MB."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            out["rss_mb"] = round(int(line.split()[1]) / 1024, 1)
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
        key = line.split(":", 1)[0]
        if key in ("Pss", "Shared_Clean", "Shared_Dirty"):
            out[f"{key.lower()}_mb"] = round(int(line.split()[1]) / 1024, 1)
    return out


def _established(port: int) -> dict[int, int]:
    """The server side of every established TCP connection to ``port`` (IPv4): socket inode ->
    the client's port."""
    out = {}
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        f = line.split()
        local, remote, state, inode = f[1], f[2], f[3], int(f[9])
        if state == "01" and int(local.split(":")[1], 16) == port:
            out[inode] = int(remote.split(":")[1], 16)
    return out


def _socket_inodes(pid: int) -> set[int]:
    inodes = set()
    fd_dir = Path(f"/proc/{pid}/fd")
    for fd in fd_dir.iterdir():
        try:
            target = str(fd.readlink())
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(int(target[8:-1]))
    return inodes


def connections(pids: list[int], port: int) -> dict[int, list[int]]:
    """Which worker holds each established connection to ``port``: worker -> clients' ports."""
    conns = _established(port)
    return {pid: sorted(conns[i] for i in _socket_inodes(pid) & conns.keys()) for pid in pids}


def all_ready(port: int, workers: list[int], timeout: float = 90.0) -> dict[int, float]:
    """Send ``GET /readyz`` on new connections until every worker has answered one with 200:
    each worker -> the seconds it took. ``Server`` waits only for the first answer."""
    start = time.monotonic()
    seen: dict[int, float] = {}
    while len(seen) < len(workers) and time.monotonic() - start < timeout:
        with socket.create_connection(("127.0.0.1", port), timeout=30) as s:
            s.sendall(b"GET /readyz HTTP/1.1\r\nHost: x\r\n\r\n")
            answer = s.recv(256)
            client = s.getsockname()[1]
            owner = next((w for w, c in connections(workers, port).items() if client in c), None)
        if owner is not None and b" 200 " in answer:
            seen.setdefault(owner, round(time.monotonic() - start, 2))
        time.sleep(0.05)
    return seen


@dataclass
class Window:
    """CPU time over a measured window: each of ``pids``'s, this process's and its finished
    children's (wrk), and the rest of the machine's."""

    pids: list[int]
    wall_s: float = 0.0
    cpu: dict[int, float] = field(default_factory=dict)
    self_s: float = 0.0
    children_s: float = 0.0
    machine_s: float = 0.0

    @property
    def server_s(self) -> float:
        return sum(self.cpu.values())

    def summary(self) -> dict[str, Any]:
        wall = self.wall_s or 1e-9
        return {
            "wall_s": round(self.wall_s, 2),
            "server_cores": round(self.server_s / wall, 2),  # cores' worth the server used
            "per_process_cores": [round(v / wall, 2) for v in self.cpu.values()],
            "client_cores": round((self.self_s + self.children_s) / wall, 2),
            "others_cores": round(
                max(0.0, self.machine_s - self.server_s - self.self_s - self.children_s) / wall, 2
            ),
        }


def _usage() -> tuple[float, float]:
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime, kids.ru_utime + kids.ru_stime


@contextmanager
def window(pids: list[int]) -> Iterator[Window]:
    """Measure the CPU time of ``pids`` (and the load generators', and the machine's) over the
    block."""
    w = Window(pids)
    cpu0 = {p: cpu_s(p) for p in pids}
    self0, kids0 = _usage()
    machine0, t0 = machine_cpu_s(), time.perf_counter()
    yield w
    w.wall_s = time.perf_counter() - t0
    w.machine_s = machine_cpu_s() - machine0
    self1, kids1 = _usage()
    w.self_s, w.children_s = self1 - self0, kids1 - kids0
    w.cpu = {p: cpu_s(p) - cpu0[p] for p in pids}


def load_now() -> dict[str, float]:
    """The load averages, and the share of both cores busy over the last second."""
    one, five, _ = os.getloadavg()
    before, t = machine_cpu_s(), time.perf_counter()
    time.sleep(1.0)
    busy = (machine_cpu_s() - before) / (time.perf_counter() - t) / (os.cpu_count() or 1)
    return {"load1": round(one, 2), "load5": round(five, 2), "busy_share": round(busy, 2)}


def wait_quiet(limit: float = 0.25, patience_s: float = 120.0) -> dict[str, float]:
    """Wait (up to ``patience_s``) until the machine's cores are less than ``limit`` busy (a CI
    run shares them now and then); the load found."""
    deadline = time.monotonic() + patience_s
    while True:
        now = load_now()
        if now["busy_share"] < limit or time.monotonic() > deadline:
            return now
        print(f"  the machine is busy ({now}); waiting", flush=True)
        time.sleep(5)


# ----------------------------------------------------------------------------- measurements


def start(workers: int, env: dict[str, str]) -> tuple[Server, list[int], list[int]]:
    """``mmitf serve --workers N`` unpinned, every worker ready: it, the workers, all pids."""
    argv = ["-m", "app.cli", "serve", "--host", "127.0.0.1", "--port", "{port}",
            "--workers", str(workers)]  # fmt: skip
    server = Server(env, pin=False, argv=argv)
    pids: list[int] = []
    for _ in range(100):  # the supervisor has started every worker process by its first answer
        pids, everything = server_pids(server)
        if len(pids) == workers:
            break
        time.sleep(0.1)
    ready = all_ready(server.port, pids)
    if len(ready) < workers:
        server.stop()
        raise RuntimeError(f"only {len(ready)} of {workers} workers answered /readyz: {ready}")
    return server, pids, everything


def keypoints_rps(
    server: Server, pids: list[int], body_file: Path, args: argparse.Namespace
) -> dict[str, Any]:
    """wrk on ``--wrk-cpus`` (``bench/peers.py``'s ``wrk``, its core swapped), with each
    worker's share of the CPU and the connections each holds mid-run."""
    held: dict[int, list[int]] = {}

    def sample() -> None:
        held.update(connections(pids, server.port))

    with mock.patch.object(peers, "CLIENT_CORE", args.wrk_cpus):
        peers.wrk(server.port, "/predict", body_file, 2, args.connections)  # warm every worker
        timer = threading.Timer(args.seconds / 2, sample)
        timer.start()
        with window(pids) as w:
            got = peers.wrk(server.port, "/predict", body_file, args.seconds, args.connections)
        timer.join()
    errors = sum(v for k, v in got.items() if k.startswith("err_"))
    return {
        "rps": round(got["rps"], 1),
        "p50_ms": got["p50_us"] / 1e3,
        "p99_ms": got["p99_us"] / 1e3,
        "errors": errors,
        "connections_per_worker": [len(v) for v in held.values()],
        **w.summary(),
    }


async def _streams(
    n: int, make: Callable[[], Coroutine[Any, Any, dict[str, Any]]], stagger_s: float
) -> list[dict[str, Any]]:
    async def one(k: int) -> dict[str, Any]:
        await asyncio.sleep(k * stagger_s)  # robots do not connect in the same millisecond
        return await make()

    return list(await asyncio.gather(*(one(k) for k in range(n))))


def try_streams(
    server: Server,
    pids: list[int],
    n: int,
    make: Callable[[], Coroutine[Any, Any, dict[str, Any]]],
    fps: float,
) -> dict[str, Any]:
    """``n`` streams at once: whether each held ``fps``, the worst of them, the CPU and where
    the connections went."""
    held: dict[int, list[int]] = {}

    def sample() -> None:
        held.update(connections(pids, server.port))

    stagger = min(0.1, 1.0 / max(1, n))
    timer = threading.Timer(1.0 + n * stagger, sample)
    timer.start()
    with window(pids) as w:
        runs = asyncio.run(_streams(n, make, stagger))
    timer.join()
    share = min(r["answered_fps_after_1s"] for r in runs) / fps
    lag = max((r["lag_p95_ms"] if r["lag_p95_ms"] is not None else 1e9) for r in runs)
    time.sleep(1.0)  # closed streams give back their MediaPipe instances, spares are refilled
    return {
        "streams": n,
        "held": share >= ANSWERED and lag < LAG_MS,
        "worst_answered_share": round(share, 3),
        "worst_lag_p95_ms": lag,
        "connections_per_worker": [len(v) for v in held.values()],
        **w.summary(),
    }


def most_streams(
    server: Server,
    pids: list[int],
    make: Callable[[], Coroutine[Any, Any, dict[str, Any]]],
    fps: float,
    first: int,
    step: str,
    limit: int,
    label: str,
) -> dict[str, Any]:
    """The most streams held: raised by one (``step="add"``) from ``first``, or doubled until
    one fails and then bisected twice (``"double"``); every try is kept."""
    tries: list[dict[str, Any]] = []

    def run(n: int) -> bool:
        t = try_streams(server, pids, n, make, fps)
        tries.append(t)
        print(
            f"    {label} x{n}: held {t['held']} (answered {t['worst_answered_share']:.0%}, p95 "
            f"lag {t['worst_lag_p95_ms']:.0f} ms, per worker {t['connections_per_worker']}, "
            f"server {t['server_cores']} cores, client {t['client_cores']}, "
            f"others {t['others_cores']})",
            flush=True,
        )
        return bool(t["held"])

    n, best, failed = first, 0, None
    while n <= limit:
        if not run(n):
            failed = n
            break
        best = n
        n = n + 1 if step == "add" else n * 2
    if failed is not None and best == 0 and first > 1:  # the first try failed: come down
        n = first
        while n > 1 and failed == n:
            n //= 2
            if run(n):
                best = n
            else:
                failed = n
    if step == "double" and failed is not None:
        lo, hi = best, failed
        for _ in range(2):
            if hi - lo <= 1:
                break
            mid = (lo + hi) // 2
            if run(mid):
                lo = mid
            else:
                hi = mid
        best, failed = lo, hi
    return {"held": best, "first_failed": failed, "tries": tries}


def measure(workers: int, body: bytes, body_file: Path, args: argparse.Namespace,
            start_keypoints_streams: int) -> dict[str, Any]:  # fmt: skip
    load = wait_quiet()
    t = time.perf_counter()
    server, pids, everything = start(workers, STREAM_ENV)
    started_s = round(time.perf_counter() - t, 1)
    jpeg, objects = frame_640x480()
    text = body.decode()
    kp_objects = json.loads(body)["objects"]
    try:
        with window(pids) as idle:  # a worker that spins while idle takes a core from the others
            time.sleep(2.0)
        threads = [len(list(Path(f"/proc/{pid}/task").iterdir())) for pid in pids]
        kp = keypoints_rps(server, pids, body_file, args)
        print(
            f"  workers {workers}: keypoints {kp['rps']:,.0f} req/s (p99 {kp['p99_ms']} ms, "
            f"connections per worker {kp['connections_per_worker']}, server {kp['server_cores']} "
            f"cores {kp['per_process_cores']}, wrk {kp['client_cores']}, others "
            f"{kp['others_cores']})",
            flush=True,
        )
        memory = {pid: memory_mb(pid) for pid in everything}

        held = {}
        for kind, fps in STREAMS:
            if kind == "image":
                frame, frame_objects, first, step = jpeg, objects, 1, "add"
                limit = args.max_image_streams
            else:  # websockets sends a str as a text message: a keypoints request (docs/api.md)
                frame, frame_objects, step = cast(bytes, text), kp_objects, "double"
                first, limit = start_keypoints_streams, args.max_keypoints_streams

            def make(
                frame: bytes = frame, frame_objects: list[Any] = frame_objects, fps: float = fps
            ) -> Coroutine[Any, Any, dict[str, Any]]:
                return stream(server.port, frame, frame_objects, fps, args.stream_seconds)

            label = f"{kind} streams at {fps:g} fps"
            held[f"{kind}_streams_{fps:g}fps"] = most_streams(
                server, pids, make, fps, first, step, limit, label
            )
        memory_after = {pid: memory_mb(pid) for pid in everything}
    finally:
        server.stop()
    worker_mem = [memory[p] for p in pids]
    return {
        "workers": workers,
        "load_before": load,
        "start_s": started_s,
        "idle_cores_per_worker": idle.summary()["per_process_cores"],
        "threads_per_worker": threads,
        "keypoints": kp,
        **held,
        "memory_mb": {
            "per_worker": worker_mem,
            "server_rss_mb": round(sum(m["rss_mb"] for m in memory.values()), 1),
            "server_pss_mb": round(sum(m["pss_mb"] for m in memory.values()), 1),
            "processes": len(memory),
            "after_streams_per_worker": [memory_after[p] for p in pids],
            "after_streams_server_pss_mb": round(
                sum(m["pss_mb"] for m in memory_after.values()), 1
            ),
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=5.0, help="wrk's measured run")
    parser.add_argument("--stream-seconds", type=float, default=4.0, help="each stream try")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--connections", type=int, default=32)
    parser.add_argument("--wrk-cpus", default="0-1", help="taskset's CPU list for wrk")
    parser.add_argument("--max-image-streams", type=int, default=12)
    parser.add_argument("--max-keypoints-streams", type=int, default=512)
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/workers.json")
    args = parser.parse_args()
    if shutil.which("wrk") is None:
        raise SystemExit("wrk is needed: apt-get install wrk")
    os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))  # this client: not pinned either
    body = keypoints_body()
    body_file = ROOT / "bench" / "results" / ".workers_body.json"
    body_file.write_bytes(body)
    rounds: list[dict[str, dict[str, Any]]] = []
    began = time.perf_counter()
    start_kp = {n: 8 for n in args.workers}  # keypoints streams: where the doubling starts
    try:
        for r in range(args.rounds):
            order = args.workers[r % len(args.workers) :] + args.workers[: r % len(args.workers)]
            got: dict[str, dict[str, Any]] = {}
            for n in order:
                print(f"round {r + 1}, {n} worker(s):", flush=True)
                got[str(n)] = measure(n, body, body_file, args, start_kp[n])
                # the next round starts its doubling at half of this one's figure
                start_kp[n] = max(1, got[str(n)]["keypoints_streams_30fps"]["held"] // 2)
            rounds.append(got)
    finally:
        body_file.unlink(missing_ok=True)
    took_s = round(time.perf_counter() - began)

    def per_round(key: Callable[[dict[str, Any]], float]) -> dict[str, list[float]]:
        return {str(n): [key(g[str(n)]) for g in rounds] for n in args.workers}

    figures = {
        "keypoints_rps": per_round(lambda m: m["keypoints"]["rps"]),
        "keypoints_p99_ms": per_round(lambda m: m["keypoints"]["p99_ms"]),
        "keypoints_server_cores": per_round(lambda m: m["keypoints"]["server_cores"]),
        "keypoints_rps_per_server_core": per_round(
            lambda m: round(m["keypoints"]["rps"] / m["keypoints"]["server_cores"], 1)
        ),
        "keypoints_wrk_cores": per_round(lambda m: m["keypoints"]["client_cores"]),
        "keypoints_others_cores": per_round(lambda m: m["keypoints"]["others_cores"]),
        "image_streams_held": per_round(lambda m: m["image_streams_30fps"]["held"]),
        "image_streams_15fps_held": per_round(lambda m: m["image_streams_15fps"]["held"]),
        "keypoints_streams_held": per_round(lambda m: m["keypoints_streams_30fps"]["held"]),
        "worker_rss_mb": per_round(
            lambda m: statistics.mean(w["rss_mb"] for w in m["memory_mb"]["per_worker"])
        ),
        "worker_pss_mb": per_round(
            lambda m: statistics.mean(w["pss_mb"] for w in m["memory_mb"]["per_worker"])
        ),
        "server_pss_mb": per_round(lambda m: m["memory_mb"]["server_pss_mb"]),
    }
    ratios: dict[str, list[float | None]] = {}
    if {1, 2} <= set(args.workers):
        for key in ("keypoints_rps", "image_streams_held", "image_streams_15fps_held",
                    "keypoints_streams_held"):  # fmt: skip
            pairs = zip(figures[key]["1"], figures[key]["2"], strict=True)
            ratios[key] = [round(b / a, 2) if a else None for a, b in pairs]

    def cell(values: list[float | None], fmt: str = ",.0f") -> str:
        known = [v for v in values if v is not None]
        if not known:
            return "-"
        mid = statistics.median(known)
        return f"{mid:{fmt}} ({min(known):{fmt}}..{max(known):{fmt}})"

    rows = [
        ("keypoints req/s (wrk, 32 conn.)", "keypoints_rps", ",.0f"),
        ("keypoints p99 ms", "keypoints_p99_ms", ".1f"),
        ("server CPU, cores", "keypoints_server_cores", ".2f"),
        ("keypoints req/s per server core", "keypoints_rps_per_server_core", ",.0f"),
        ("wrk CPU, cores", "keypoints_wrk_cores", ".2f"),
        ("other programs' CPU, cores", "keypoints_others_cores", ".2f"),
        ("image streams held at 30 fps", "image_streams_held", ".0f"),
        ("image streams held at 15 fps", "image_streams_15fps_held", ".0f"),
        ("keypoints streams held at 30 fps", "keypoints_streams_held", ".0f"),
        ("RSS per worker, MB", "worker_rss_mb", ",.0f"),
        ("PSS per worker, MB", "worker_pss_mb", ",.0f"),
        ("PSS of the whole server, MB", "server_pss_mb", ",.0f"),
    ]
    header = f"\n{'median of ' + str(args.rounds) + ' rounds (min..max)':34}" + "".join(
        f"{f'{n} worker' + ('s' if n > 1 else ''):>24}" for n in args.workers
    )
    print(header + f"{'2 over 1 (ideal 2.0)':>24}")
    table = []
    for label, key, fmt in rows:
        cells = [cell(list(figures[key][str(n)]), fmt) for n in args.workers]
        ratio = ratios.get(key)
        ratio_cell = cell(ratio, ".2f") if ratio else ""
        print(f"{label:34}" + "".join(f"{c:>24}" for c in cells) + f"{ratio_cell:>24}")
        table.append({"row": label, "key": key, "cells": cells, "ratio": ratio_cell})
    result = {
        "command": "python bench/workers.py " + " ".join(sys.argv[1:]),
        "date": time.strftime("%Y-%m-%d %H:%M %Z"),
        "machine": {"cpus": os.cpu_count(), "model": cpu_model()},
        "took_s": took_s,
        "criteria": {"answered_share_min": ANSWERED, "lag_p95_ms_max": LAG_MS},
        "settings": {
            "wrk_cpus": args.wrk_cpus,
            "connections": args.connections,
            "seconds": args.seconds,
            "stream_seconds": args.stream_seconds,
            "env": STREAM_ENV,
        },
        "figures": figures,
        "ratios_2_over_1": ratios,
        "table": table,
        "rounds": rounds,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"\ntook {took_s} s; wrote {args.out}")


def cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown"


if __name__ == "__main__":
    main()

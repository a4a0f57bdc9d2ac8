"""Two revisions of the service side by side in one interleaved run: what a change cost or gained.

    python -m bench revisions --before REV [--rounds 2] [--seconds 4] [--overload-s 8]
                              [--spin-ms 40] [--busy-loop] [--grpc]
                              [--out bench/results/revisions.json]

``REV`` (a commit) is checked out in a git worktree of its own (``bench/.revisions/REV``, left for
the next run) and served from there by this checkout's virtual environment, beside this checkout
(``after``); with ``--spin-ms``, also ``REV`` with ``MMITF_IDLE_SPIN_MS`` set (for a revision that
still had the idle spinners); with ``--busy-loop``, also this checkout beside a busy loop at
``SCHED_IDLE`` pinned to the server's core (what ``docs/operations.md`` suggests where the kernel
has no cpuidle driver). Each server runs pinned to core 0, the load from core 1; per round
every configuration is started, warmed, measured and stopped, in an order turned by one each round.
Per configuration, on ``bench/load.py``'s keypoints body:

- ``rps_32``: requests a second at 32 connections, closed loop;
- ``p50_ms_1``: the median at one connection, back to back;
- ``p50_ms_paced``: the median at one connection, 10 ms between an answer and the next request
  (where a core halts in the gaps);
- ``rps_2``: requests a second at 2 connections (where a batch that waits for requests that are
  not coming costs most);
- with ``--grpc``, the same keypoints over gRPC's ``ModelInfer`` (``bench/grpc_http.py``'s
  message) by h2load on one connection: ``grpc_rps_32``, ``grpc_rps_2`` (calls in flight) and
  ``grpc_p50_ms_1``;
- overload: closed-loop clients, four times as many as the service holds within
  ``MMITF_MAX_QUEUE_WAIT_MS=100`` at its measured ``rps_32`` (as ``tests/test_faults.py``):
  ``served_per_s`` (200s), ``refused_per_s`` (503s), ``p99_ms_served`` and the statuses seen
  (``--overload-s 0`` leaves it out).

The table gives each figure's median over the rounds and the ratio after / before within each
round (median, min..max): on this machine only such ratios count (``bench/README.md``).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import statistics
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.load import SERVER_CORE, Server, free_port, h2load, keypoints_body  # noqa: E402
from tests.load import closed_loop, http_request, response  # noqa: E402

QUEUE_WAIT_MS = 100
WORKTREES = ROOT / "bench" / ".revisions"


def worktree(rev: str) -> Path:
    """``rev`` checked out in a worktree of its own (made once, reused)."""
    commit = subprocess.run(["git", "rev-parse", "--short", rev], cwd=ROOT, check=True,
                            capture_output=True, text=True).stdout.strip()  # fmt: skip
    path = WORKTREES / commit
    if not path.exists():
        WORKTREES.mkdir(parents=True, exist_ok=True)
        subprocess.run(["git", "worktree", "add", "--detach", str(path), commit], cwd=ROOT,
                       check=True, capture_output=True)  # fmt: skip
    return path


async def paced(port: int, request: bytes, seconds: float, gap_s: float) -> float:
    """The median latency (ms) at one connection, ``gap_s`` between an answer and the next."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    latencies = []
    end = time.perf_counter() + seconds
    try:
        while time.perf_counter() < end:
            t = time.perf_counter()
            writer.write(request)
            await response(reader)
            latencies.append(time.perf_counter() - t)
            await asyncio.sleep(gap_s)
    finally:
        writer.close()
    return round(statistics.median(latencies) * 1e3, 3)


async def measure(port: int, request: bytes, seconds: float, overload_s: float) -> dict[str, Any]:
    await closed_loop(port, request, 16, 1.0)  # warm
    rps = (await closed_loop(port, request, 32, seconds))["rps"]
    rps_2 = (await closed_loop(port, request, 2, seconds))["rps"]
    p50 = (await closed_loop(port, request, 1, seconds))["p50_ms"]
    p50_paced = await paced(port, request, seconds, 0.010)
    out: dict[str, Any] = {
        "rps_32": rps,
        "rps_2": rps_2,
        "p50_ms_1": p50,
        "p50_ms_paced": p50_paced,
        "served_per_s": None,
        "refused_per_s": None,
        "p99_ms_served": None,
    }
    if overload_s > 0:
        clients = max(128, math.ceil(4 * rps * QUEUE_WAIT_MS / 1000))
        answers: list[Any] = []
        await closed_loop(port, request, clients, overload_s, answers=answers)
        served = [a[1] for a in answers if a[0] == 200]
        out.update(
            overload_clients=clients,
            served_per_s=round(len(served) / overload_s, 1),
            refused_per_s=round(sum(a[0] == 503 for a in answers) / overload_s, 1),
            p99_ms_served=round(float(np.quantile(served, 0.99)) * 1e3, 1) if served else None,
            statuses=sorted({a[0] for a in answers}),
        )
    return out


def measure_grpc(http_port: int, grpc_port: int, seconds: float) -> dict[str, Any]:
    """Keypoints over ``ModelInfer`` by h2load: 32 and 2 calls in flight, and one."""
    from bench.grpc_http import INFER, keypoints_message

    with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/info", timeout=10) as r:
        model = json.loads(r.read())["default_model"]
    message = keypoints_message(keypoints_body(), model)
    url = f"http://127.0.0.1:{grpc_port}{INFER}"
    h2load(url, message, 16, 1.0)  # warm
    return {
        "grpc_rps_32": h2load(url, message, 32, seconds)["rps"],
        "grpc_rps_2": h2load(url, message, 2, seconds)["rps"],
        "grpc_p50_ms_1": h2load(url, message, 1, seconds)["p50_ms"],
    }


FIGURES = ("rps_32", "rps_2", "p50_ms_1", "p50_ms_paced", "served_per_s", "refused_per_s",
           "p99_ms_served", "grpc_rps_32", "grpc_rps_2", "grpc_p50_ms_1")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--before", required=True, help="the revision to compare this checkout with")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--overload-s", type=float, default=8.0)
    ap.add_argument("--spin-ms", type=float, default=None,
                    help="also the revision with MMITF_IDLE_SPIN_MS set to this")  # fmt: skip
    ap.add_argument("--busy-loop", action="store_true",
                    help="also this checkout beside a SCHED_IDLE busy loop")  # fmt: skip
    ap.add_argument("--grpc", action="store_true",
                    help="also keypoints over gRPC's ModelInfer (h2load)")  # fmt: skip
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "revisions.json")
    args = ap.parse_args()
    before = worktree(args.before)
    env = {"MMITF_MAX_QUEUE_WAIT_MS": str(QUEUE_WAIT_MS)}
    configs: dict[str, tuple[Path, dict[str, str]]] = {
        "before": (before, env),
        "after": (ROOT, env),
    }
    if args.spin_ms:
        configs["before, idle spinning"] = (
            before,
            {**env, "MMITF_IDLE_SPIN_MS": str(args.spin_ms)},
        )
    if args.busy_loop:
        configs["after, busy loop beside"] = (ROOT, env)
    request = http_request("/predict", keypoints_body(), "application/json")
    rounds: list[dict[str, dict[str, Any]]] = []
    names = list(configs)
    for r in range(args.rounds):
        order = names[r % len(names) :] + names[: r % len(names)]
        got: dict[str, dict[str, Any]] = {}
        for name in order:
            cwd, extra = configs[name]
            loop = None
            if name.endswith("busy loop beside"):
                loop = subprocess.Popen(["taskset", "-c", str(SERVER_CORE), "chrt", "--idle", "0",
                                         sys.executable, "-c", "while True: pass"])  # fmt: skip
            grpc_port = free_port() if args.grpc else 0
            server = Server({**extra, "MMITF_GRPC_PORT": str(grpc_port)}, cwd=cwd)
            try:
                got[name] = asyncio.run(measure(server.port, request, args.seconds,
                                                args.overload_s))  # fmt: skip
                if args.grpc:
                    got[name].update(measure_grpc(server.port, grpc_port, args.seconds))
            finally:
                server.stop()
                if loop is not None:
                    loop.kill()
                    loop.wait()
            print(f"round {r + 1} {name}: {json.dumps(got[name])}", flush=True)
        rounds.append(got)
    table: dict[str, dict[str, Any]] = {}
    for name in names:
        row: dict[str, Any] = {}
        for f in FIGURES:
            values = [rd[name][f] for rd in rounds if rd[name].get(f) is not None]
            row[f] = round(statistics.median(values), 3) if values else None
            if name != "before" and values:
                ratios = [rd[name][f] / rd["before"][f] for rd in rounds
                          if rd[name].get(f) is not None and rd["before"].get(f)]  # fmt: skip
                if ratios:
                    spread = (statistics.median(ratios), min(ratios), max(ratios))
                    row[f"{f}_vs_before"] = [round(v, 3) for v in spread]
        table[name] = row
    head = f"{'':24}" + "".join(f"{f:>16}" for f in FIGURES)
    print(head)
    for name, row in table.items():
        print(f"{name:24}" + "".join(f"{row[f]!s:>16}" for f in FIGURES))
        if name != "before":
            ratio = "".join(f"{row.get(f + '_vs_before', ['-'])[0]!s:>16}" for f in FIGURES)
            print(f"{'  ratio to before':24}" + ratio)
    command = "python -m bench revisions " + " ".join(sys.argv[1:])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"command": command, "before": args.before,
                                    "rounds": rounds, "table": table}, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()

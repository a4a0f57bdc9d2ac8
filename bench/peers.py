"""Keypoints ``POST /predict`` beside servers that differ from mmitf only in the serving layer.

    python -m bench peers [--rounds 3] [--seconds 20] [--warmup 5] [--only NAME ...]
                          [--slices 10] [--slice 1.0] [--ray-python PATH]
                          [--out bench/results/peers.json]

The peers (``bench/peer_servers.py``) take the same body, run the same model
(``weights/mmitf3.onnx``) with the same feature code and ONNX Runtime options, and answer each
object's score. Before anything is timed, every server is sent the body once and must answer
200 with the scores mmitf's ``POST /predict`` gives (within 1e-6; the ``minimal`` peer, which
runs no model, a ranking of every object): a comparison of serving layers holds only while the
servers compute the same thing. The Ray Serve peers are checked the same way when they start.

Each server runs pinned to core 0; the load comes from core 1: wrk (Debian's ``wrk``; one
thread, 32 connections, ``bench/wrk_post.lua``) for throughput, and a client that times every
request (``tests/load.py``'s closed loop: wrk's percentiles are skewed at low concurrency) for the
median at one connection. Per round every configuration is started, warmed for ``--warmup`` s,
measured and stopped, in an order turned by one each round; this machine's speed moves by up to
2x within an hour, so the table reports each figure's median over the rounds (min..max) and the
ratios within each round. The medians at one connection move with the machine's speed by more
than the differences between servers, so they are also taken side by side (``--slices``, after
the rounds): the servers that run in this Python (not Ray) all started at once on the server's
core, each idle while another is measured, and one connection's requests sent to each in turn in
slices of ``--slice`` seconds, the order reversed every other pass, each server's latencies
pooled. Ray Serve (``bench/peer_ray.py``, in its default proxy and in its
high-throughput mode) is among them when ``--ray-python`` names a Python that has
``ray[serve]==2.60.0`` (a virtual environment of its own, as that file says; Ray is not a
dependency of the project), or when this Python has it.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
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
    response,
)

LUA = ROOT / "bench" / "wrk_post.lua"
SIZE = (1280, 720)
TOLERANCE = 1e-6  # float32 scores: the same graph and inputs, perhaps another kernel order


def body_1280x720() -> bytes:
    """bench/load.py's keypoints body (a simulated pointing hand, ten objects) scaled to
    1280 x 720."""
    body = json.loads(keypoints_body())
    sx, sy = SIZE[0] / body["image"]["width"], SIZE[1] / body["image"]["height"]
    body["image"] = {"width": SIZE[0], "height": SIZE[1]}
    for hand in body["hands"]:
        hand["landmarks"] = [[round(x * sx, 1), round(y * sy, 1)] for x, y in hand["landmarks"]]
    for o in body["objects"]:
        o["centroid"] = [round(o["centroid"][0] * sx, 1), round(o["centroid"][1] * sy, 1)]
    return json.dumps(body).encode()


# a peer server (bench/peer_servers.py) under uvicorn, as its docstring runs it
PEER_ARGV = ["-m", "uvicorn", "bench.peer_servers:app", "--host", "127.0.0.1", "--port", "{port}",
             "--http", "httptools", "--loop", "uvloop", "--no-access-log", "--log-level",
             "warning"]  # fmt: skip


RAY_ARGV = ["bench/peer_ray.py", "--port", "{port}"]
RAY_FAST = {"RAY_SERVE_ENABLE_HA_PROXY": "1", "RAY_SERVE_THROUGHPUT_OPTIMIZED": "1"}


@dataclass
class Config:
    name: str
    path: str
    peer: dict[str, str] | None = None  # a peer server's environment, or None for mmitf
    mmitf: dict[str, str] = field(default_factory=dict)  # mmitf's settings
    ray: bool = False  # bench/peer_ray.py, run by --ray-python

    def start(self, ray_python: str | None) -> Server:
        if self.ray:
            return Server(self.peer or {}, argv=RAY_ARGV, python=ray_python, start_s=180)
        if self.peer is not None:
            return Server(self.peer, argv=PEER_ARGV)
        return Server({"MMITF_DEFAULT_MODEL": "mmitf3", **self.mmitf})  # the peers' model

    def stop(self, server: Server | None, ray_python: str | None) -> None:
        if server is not None:
            server.stop()
        if self.ray:  # whatever of Ray outlived its driver's shutdown, or its failed start
            stop = [ray_python or sys.executable, "-m", "ray.scripts.scripts", "stop", "--force"]
            subprocess.run(stop, capture_output=True, check=False)


CONFIGS = [
    Config("minimal route: validate + features, no model", "/rank", {"PEER": "minimal"}),
    Config("mmitf ceiling route (/_bench/features)", "/_bench/features"),
    Config("mmitf POST /predict", "/predict"),
    Config("asyncio batcher 32 / 2 ms, orjson", "/rank", {"PEER": "batch_orjson"}),
    Config("asyncio batcher 32 / 2 ms", "/rank", {"PEER": "batch"}),
    Config("asyncio batcher, no wait", "/rank", {"PEER": "batch", "WAIT_S": "0"}),
    Config("plain FastAPI, model in the handler", "/rank", {"PEER": "plain"}),
]
BATCHER, CEILING, MMITF, PLAIN = CONFIGS[3].name, CONFIGS[1].name, CONFIGS[2].name, CONFIGS[6].name
RAY_CONFIGS = [
    Config("Ray Serve 2.60 @serve.batch 32 / 2 ms, HAProxy", "/rank", RAY_FAST, ray=True),
    Config("Ray Serve 2.60 @serve.batch 32 / 2 ms", "/rank", ray=True),
]


def ray_python(given: str | None) -> str | None:
    """The Python that runs Ray Serve: ``given``, else this one if it has Ray, else none (the
    Ray configurations are left out)."""
    if given:  # absolute: Popen runs it from the repository's root
        return str(Path.cwd() / (shutil.which(given) or given))  # not resolve(): a venv's link
    has = subprocess.run([sys.executable, "-c", "import ray.serve"], capture_output=True)
    return sys.executable if has.returncode == 0 else None


def wrk(
    port: int,
    path: str,
    body: Path,
    seconds: float,
    connections: int = 32,
    content_type: str = "application/json",
    method: str = "POST",
) -> dict[str, Any]:
    """wrk from the client's core, POSTing ``body`` (or, ``method="GET"``, sending none): its
    figures (``bench/wrk_post.lua``)."""
    duration = f"-d{max(1, round(seconds))}s"  # wrk takes whole seconds
    out = subprocess.run(
        ["taskset", "-c", str(CLIENT_CORE), "wrk", "-t1", f"-c{connections}", duration,
         "-s", str(LUA), f"http://127.0.0.1:{port}{path}"],
        env={**os.environ, "BODY": str(body), "CONTENT_TYPE": content_type, "METHOD": method},
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    line = next(x for x in out.stdout.splitlines() if x.startswith("RESULT "))
    result: dict[str, Any] = json.loads(line[len("RESULT ") :])
    return result


def one_connection(port: int, path: str, body: bytes, seconds: float) -> dict[str, Any]:
    request = http_request(path, body, "application/json")
    return asyncio.run(closed_loop(port, request, 1, seconds))


def answers(port: int, request: bytes, within_s: float) -> bool:
    """Whether the route answers 200 within ``within_s`` (Ray Serve's HAProxy answers 404 for
    a few seconds after its application is ready)."""
    until = time.monotonic() + within_s
    while True:
        try:
            check = asyncio.run(closed_loop(port, request, 1, 0.3))
        except (OSError, asyncio.IncompleteReadError):  # closed on us: not serving yet
            check = {"requests": 0}
        if check["requests"] and not check.get("errors"):
            return True
        if time.monotonic() > until:
            return False
        time.sleep(1.0)


def post(port: int, path: str, body: bytes) -> tuple[int, Any]:
    """One ``POST`` of the keypoints body: the status and the parsed answer."""

    async def once() -> tuple[int, bytes]:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        try:
            writer.write(http_request(path, body, "application/json"))
            status, answer, _ = await response(reader)
        finally:
            writer.close()
        return status, answer

    status, answer = asyncio.run(once())
    return status, json.loads(answer) if answer else None


def scores(cfg: Config, answer: dict[str, Any]) -> dict[int, float] | None:
    """Each object's score, and the non-object token's (-1), from a server's answer; ``None``
    for the ceiling route, which answers how many hands it computed features for."""
    if cfg.path == "/_bench/features":
        return None
    if cfg.path == "/predict":  # mmitf's
        hand = answer["hands"][0]
        return {e["index"]: e["score"] for e in hand["ranking"]} | {-1: hand["no_object_score"]}
    return {e["index"]: e["score"] for e in answer["ranking"]} | {-1: answer["none_score"]}


def check(cfg: Config, port: int, body: bytes, want: dict[int, float]) -> None:
    """Raise unless the server answers the body with 200 and mmitf's scores (``want``), ranked
    highest first; the servers that run no model, 200 and every object."""
    status, answer = post(port, cfg.path, body)
    if status != 200:
        raise SystemExit(f"{cfg.name}: {cfg.path} answered {status}: {answer}")
    got = scores(cfg, answer)
    if got is None:
        return
    if got.keys() != want.keys():
        raise SystemExit(f"{cfg.name}: scored objects {sorted(got)}, mmitf {sorted(want)}")
    if cfg.peer == {"PEER": "minimal"}:  # no model: a ranking of every object is all it gives
        return
    off = {i: (got[i], want[i]) for i in want if abs(got[i] - want[i]) > TOLERANCE}
    if off:
        raise SystemExit(f"{cfg.name} scores objects otherwise than mmitf: {off}")
    ranking = answer["hands"][0]["ranking"] if cfg.path == "/predict" else answer["ranking"]
    ranked = [e["index"] for e in ranking]
    if ranked != sorted((i for i in want if i >= 0), key=lambda i: -want[i]):
        raise SystemExit(f"{cfg.name} ranks the objects otherwise than mmitf: {ranked}")


def verify(configs: list[Config], body: bytes) -> dict[int, float]:
    """mmitf's scores of the body, every configuration that runs in this Python checked against
    them (``check``) before anything is timed."""
    mmitf = next(c for c in CONFIGS if c.name == MMITF)
    server = mmitf.start(None)
    try:
        status, answer = post(server.port, mmitf.path, body)
    finally:
        server.stop()
    if status != 200:
        raise SystemExit(f"mmitf's POST /predict answered {status}: {answer}")
    want = scores(mmitf, answer)
    assert want is not None
    for cfg in (c for c in configs if not c.ray):
        server = cfg.start(None)
        try:
            check(cfg, server.port, body, want)
        finally:
            server.stop()
        print(f"checked: {cfg.name}", flush=True)
    return want


def measure(
    cfg: Config, body: bytes, body_file: Path, args: argparse.Namespace, want: dict[int, float]
) -> dict[str, Any]:
    try:
        server = cfg.start(args.ray_python)
    except RuntimeError:
        cfg.stop(None, args.ray_python)
        raise
    try:
        # the answer must be a 200, or the figures would be of an error path
        request = http_request(cfg.path, body, "application/json")
        if not answers(server.port, request, 30.0 if cfg.ray else 0.0):
            raise RuntimeError(f"{cfg.name}: {cfg.path} does not answer 200")
        if cfg.ray:  # started here only: checked as the others were before the rounds
            check(cfg, server.port, body, want)
        wrk(server.port, cfg.path, body_file, args.warmup)
        loaded = wrk(server.port, cfg.path, body_file, args.seconds)
        single = one_connection(server.port, cfg.path, body, args.seconds / 2)
    finally:
        cfg.stop(server, args.ray_python)
    errors = sum(v for k, v in loaded.items() if k.startswith("err_"))
    return {
        "rps_32": round(loaded["rps"], 1),
        "wrk_errors": errors,
        "p50_ms_1": single["p50_ms"],
        "p99_ms_1": single["p99_ms"],
        "rps_1": single["rps"],
    }


def side_by_side(
    configs: list[Config], body: bytes, slices: int, seconds: float
) -> dict[str, dict[str, Any]]:
    """One connection's latencies on every configuration, in turns of ``seconds`` on servers
    that all run at once (each idle while another is measured)."""
    servers: dict[str, Server] = {}
    try:
        for cfg in configs:
            servers[cfg.name] = cfg.start(None)
        requests = {cfg.name: http_request(cfg.path, body, "application/json") for cfg in configs}
        latencies: dict[str, list[float]] = {cfg.name: [] for cfg in configs}
        for name, server in servers.items():  # warm, and a 200 or nothing
            if not answers(server.port, requests[name], 0.0):
                raise RuntimeError(f"{name} does not answer 200")
        for k in range(slices):
            for cfg in configs if k % 2 == 0 else configs[::-1]:
                port = servers[cfg.name].port
                asyncio.run(closed_loop(port, requests[cfg.name], 1, seconds,
                                        latencies=latencies[cfg.name]))  # fmt: skip
    finally:
        for server in servers.values():
            server.stop()
    return {name: {"requests": len(v), "p50_ms": round(statistics.median(v) * 1e3, 3),
                   "p99_ms": round(float(np.quantile(v, 0.99)) * 1e3, 3)}
            for name, v in latencies.items()}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--warmup", type=float, default=5.0)
    parser.add_argument("--only", nargs="*", help="configurations whose name contains these")
    parser.add_argument("--slices", type=int, default=10, help="side-by-side passes at c=1")
    parser.add_argument("--slice", type=float, default=1.0, help="seconds a server a pass")
    parser.add_argument("--ray-python", help="a Python with ray[serve]==2.60.0 (bench/peer_ray.py)")
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/peers.json")
    args = parser.parse_args()
    if shutil.which("wrk") is None:
        raise SystemExit("wrk is needed: apt-get install wrk")
    os.sched_setaffinity(0, {CLIENT_CORE})
    args.ray_python = ray_python(args.ray_python)
    every = CONFIGS + (RAY_CONFIGS if args.ray_python else [])
    if args.ray_python is None:
        print("Ray Serve left out: no --ray-python, and this Python has no ray[serve]")
    configs = [c for c in every if not args.only or any(o in c.name for o in args.only)]
    body = body_1280x720()
    body_file = ROOT / "bench" / "results" / ".peers_body.json"
    body_file.write_bytes(body)
    want = verify(configs, body)
    rounds: list[dict[str, dict[str, Any]]] = []
    try:
        for r in range(args.rounds):
            order = configs[r % len(configs) :] + configs[: r % len(configs)]
            got: dict[str, dict[str, Any]] = {}
            for cfg in order:
                got[cfg.name] = measure(cfg, body, body_file, args, want)
                print(f"round {r + 1}: {cfg.name}: {got[cfg.name]}", flush=True)
            rounds.append(got)
    finally:
        body_file.unlink(missing_ok=True)
    local = [c for c in configs if not c.ray]
    paired: dict[str, dict[str, Any]] = {}
    if args.slices > 0 and local:
        paired = side_by_side(local, body, args.slices, args.slice)
        for name, figures in paired.items():
            print(f"side by side at 1 connection: {name}: {figures}", flush=True)

    def ratios(of: str, to: str, key: str) -> list[float]:
        return [round(g[of][key] / g[to][key], 3) for g in rounds if of in g and to in g]

    table = []
    print(f"\n{'server (one core)':46} {'req/s at 32: median (min..max)':>32} {'p50 at 1, ms':>14}"
          f" {'side by side':>13}")  # fmt: skip
    for cfg in configs:
        rps = [g[cfg.name]["rps_32"] for g in rounds]
        p50 = [g[cfg.name]["p50_ms_1"] for g in rounds]
        beside = paired.get(cfg.name, {}).get("p50_ms")
        row = {"name": cfg.name, "rps_32": rps, "p50_ms_1": p50, "p50_ms_1_side_by_side": beside}
        table.append(row)
        spread = f"{statistics.median(rps):,.0f} ({min(rps):,.0f}..{max(rps):,.0f})"
        shown = "" if beside is None else f"{beside:.2f}"
        print(f"{cfg.name:46} {spread:>32} {statistics.median(p50):>14.2f} {shown:>13}")
    summary = {
        "predict_over_batcher_32": ratios(MMITF, BATCHER, "rps_32"),
        "predict_over_ceiling_32": ratios(MMITF, CEILING, "rps_32"),
        "predict_over_plain_p50_1": ratios(MMITF, PLAIN, "p50_ms_1"),
        "predict_over_ray_32": ratios(MMITF, RAY_CONFIGS[0].name, "rps_32"),
        "predict_minus_ceiling_p50_1_ms": [
            round(g[MMITF]["p50_ms_1"] - g[CEILING]["p50_ms_1"], 3)
            for g in rounds
            if MMITF in g and CEILING in g
        ],
    }
    if MMITF in paired:
        p50 = {name: figures["p50_ms"] for name, figures in paired.items()}
        if PLAIN in p50:
            summary["side_by_side_predict_over_plain_p50_1"] = round(p50[MMITF] / p50[PLAIN], 3)
        if CEILING in p50:
            summary["side_by_side_predict_minus_ceiling_p50_1_ms"] = round(
                p50[MMITF] - p50[CEILING], 3
            )
    print("\nper round (side by side: one figure):")
    for k, v in summary.items():
        print(f"  {k}: {v}")
    result = {
        "ray_python": args.ray_python,
        "checked": "every server answered the body with mmitf's scores (within 1e-6) first",
        "mmitf_scores": {str(k): v for k, v in want.items()},
        "body": {"image": list(SIZE), "landmarks": 21, "objects": 10, "bytes": len(body)},
        "rounds": rounds,
        "table": table,
        "side_by_side_1": {"slices": args.slices, "slice_s": args.slice, "servers": paired},
        "ratios": summary,
    }
    write_results(args.out, result)


if __name__ == "__main__":
    main()

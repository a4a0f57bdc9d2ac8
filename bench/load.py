"""The service under load: keypoints at 1 to 64 connections and at set rates, images, streams.

    python -m bench load [--seconds 4] [--rounds 2] [--out bench/results/load.json]

Starts ``mmitf serve`` pinned to core 0 (``taskset``) with the benchmark routes on, and drives it
from core 1 with the small asyncio HTTP/1.1 client of ``tests/load.py``, which records every
request's latency (wrk's percentiles are skewed at low concurrency, shared/FACTS.md). Measured,
interleaved over ``--rounds`` rounds since this machine is noisy:

- keypoints JSON (21 landmarks, 10 objects), closed loop at 1 … 64 connections, on
  ``POST /predict`` with batching on (the defaults: 64 hands; under load a batch takes what
  keeps arriving, up to 2 ms: ``docs/operations.md``, "The batching queue"), on without waiting
  (a batch is whatever waits when the worker frees, the default before issue 36) and off
  (batches of one), on ``/_bench/direct`` (the model run in the handler, no queue) and on
  ``/_bench/features`` (parse and features only: the ceiling);
- keypoints at constant request rates (open loop; latency counted from the scheduled send);
- a 640 x 480 real JPEG with its objects as multipart, against its hand models' own time on it
  (the palm detector and the landmark model, one frame at a time: ``HandLandmarker``);
- websocket streams of that JPEG at 30 frames/s: one in each round (and one that tracks one hand,
  ``{"type": "config", "max_hands": 1}``), and four at once at the end;
- before each round, how much CPU time the server's core loses to the machine itself: a busy loop
  on it for 3 s, counting the gaps between its clock reads (a VM's cores are taken away now and
  then, for up to tens of ms: no request in flight then can be answered in time).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import write_results  # noqa: E402

# the raw HTTP/1.1 client is the test suite's (tests/load.py), shared with the benchmarks
from tests.load import closed_loop, http_request, open_loop, response  # noqa: E402, F401

TABLETOP = ROOT.parent / "shared" / "data" / "images" / "tabletop"
SERVER_CORE, CLIENT_CORE = 0, 1
CONCURRENCY = (1, 2, 4, 8, 16, 32, 64)
RATES = (250, 500, 1000, 2000)


# ----------------------------------------------------------------------------- bodies


def keypoints_body() -> bytes:
    """A pointing hand of the simulator and ten objects, as a client would send them."""
    from model_export.synth import SimConfig, generate

    _, samples, _ = generate(SimConfig(real_shapes=0.0, n_scenes=10, n_test=2, n_folds=2))
    sample = next(s for s in samples if len(s.objects) >= 10 and s.hands[0].target is not None)
    return json.dumps(
        {
            "image": {"width": sample.width, "height": sample.height},
            "hands": [
                {"landmarks": sample.hands[0].landmarks.round(1).tolist(), "handedness": "Right"}
            ],
            "objects": [
                {"label": o.label, "centroid": [round(c, 1) for c in o.centroid]}
                for o in sample.objects[:10]
            ],
        }
    ).encode()


def frame_640x480() -> tuple[bytes, list[dict[str, Any]]]:
    """frame1 of the real tabletop photos scaled to 640 x 480, and its cubes scaled with it."""
    return frame(640, 480)


# frame1's rows from above the pointing hand's wrist to the cubes: what a 16:9 crop keeps
FRAME1_BAND_TOP = 256


def frame(width: int, height: int, crop: bool = False) -> tuple[bytes, list[dict[str, Any]]]:
    """frame1 of the real tabletop photos scaled to ``width`` x ``height`` (JPEG quality 90), and
    its cubes scaled with it. ``crop``: first cut to the frame's aspect (its full width, the rows
    from ``FRAME1_BAND_TOP``), so that the hand keeps its shape; the portrait photo stretched to
    16:9, or letterboxed into it, leaves a hand that neither MediaPipe nor its models on ONNX
    Runtime find."""
    import cv2

    img = cv2.imread(str(TABLETOP / "frame1.jpg"))
    top = 0
    if crop:
        rows = round(img.shape[1] * height / width)
        top = FRAME1_BAND_TOP
        img = img[top : top + rows]
    h, w = img.shape[:2]
    sx, sy = width / w, height / h
    resized = cv2.resize(img, (width, height))
    jpeg = cv2.imencode(".jpg", resized, [cv2.IMWRITE_JPEG_QUALITY, 90])[1]
    notes = json.loads((TABLETOP / "annotations.json").read_text())["frame1.jpg"]
    objects = []
    for o in notes["objects"]:
        x0, y0, x1, y1 = o["box"]
        y0, y1 = max(0, y0 - top), min(h, y1 - top)
        objects.append({"label": o["label"], "box": [x0 * sx, y0 * sy, x1 * sx, y1 * sy]})
    return jpeg.tobytes(), objects


def multipart(jpeg: bytes, objects: list[dict[str, Any]]) -> tuple[bytes, str]:
    boundary = "mmitfbench"
    parts = [
        f'--{boundary}\r\nContent-Disposition: form-data; name="objects"\r\n\r\n'
        f"{json.dumps(objects)}\r\n".encode(),
        f'--{boundary}\r\nContent-Disposition: form-data; name="image"; filename="f.jpg"\r\n'
        "Content-Type: image/jpeg\r\n\r\n".encode()
        + jpeg
        + b"\r\n",
        f"--{boundary}--\r\n".encode(),
    ]
    return b"".join(parts), f"multipart/form-data; boundary={boundary}"


# ----------------------------------------------------------------------------- client


async def stream(
    port: int,
    jpeg: bytes,
    objects: list[dict[str, Any]],
    fps: float,
    seconds: float,
    config: dict[str, Any] | None = None,
) -> dict[str, Any]:
    import websockets

    sent, answered, dropped, lags, seqs = 0, 0, 0, [], []
    first: float | None = None  # when the first answer came
    sent_at: dict[int, float] = {}
    async with websockets.connect(f"ws://127.0.0.1:{port}/stream", max_size=None) as ws:
        await ws.send(json.dumps({"type": "objects", "objects": objects}))
        if config is not None:
            await ws.send(json.dumps({"type": "config", **config}))

        async def receive() -> None:
            nonlocal answered, dropped, first
            async for message in ws:
                m = json.loads(message)
                if m.get("type") == "prediction":
                    first = first or time.perf_counter()
                    answered += 1
                    dropped += m.get("dropped", 0)  # a peer may not count them
                    lags.append(time.perf_counter() - sent_at[m["seq"]])
                    seqs.append(m["seq"])

        reader = asyncio.create_task(receive())
        start = time.perf_counter()
        while time.perf_counter() - start < seconds:
            sent_at[sent] = time.perf_counter()
            await ws.send(jpeg)
            sent += 1
            await asyncio.sleep(max(0.0, start + sent / fps - time.perf_counter()))
        await asyncio.sleep(0.5)
        reader.cancel()
    # the steady state: the frames sent from 1 s on (a stream that asks for its own max_hands
    # waits for a new MediaPipe instance on its first frame, ≈0.2 s, and drops frames meanwhile)
    steady_sent = sum(t - start >= 1.0 for t in sent_at.values())
    steady_answered = sum(sent_at[q] - start >= 1.0 for q in seqs)
    return {
        "sent": sent,
        "answered": answered,
        "dropped": dropped,
        "answered_fps": round(answered / seconds, 1),
        "answered_fps_after_1s": round(fps * steady_answered / max(1, steady_sent), 1),
        "first_answer_ms": round((first - start) * 1e3, 1) if first else None,
        "lag_p50_ms": round(statistics.median(lags) * 1e3, 1) if lags else None,
        "lag_p95_ms": round(float(np.quantile(lags, 0.95)) * 1e3, 1) if lags else None,
    }


def grpc_message(message: bytes) -> bytes:
    """A serialized protobuf as one gRPC message on the wire (what ``h2load -d`` sends): a 0
    byte, its length in 4 big-endian bytes, the message."""
    return b"\x00" + len(message).to_bytes(4, "big") + message


def h2load(url: str, message: bytes, streams: int, seconds: float) -> dict[str, Any]:
    """h2load (Debian's nghttp2-client, a C load generator) from the client's core: ``streams``
    gRPC calls of ``message`` (serialized) in flight on one connection, closed loop, for
    ``seconds`` (``url``: ``http://HOST:PORT/package.Service/Method``). Its requests a second,
    and the p50 and p99 of its per-request log. It counts HTTP statuses only: a gRPC error rides
    in the trailers with status 200, so callers check one call with a real client first."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        body, log = Path(tmp) / "message.bin", Path(tmp) / "log.tsv"
        body.write_bytes(grpc_message(message))
        out = subprocess.run(
            ["taskset", "-c", str(CLIENT_CORE), "h2load", "-D", str(max(1, round(seconds))),
             "-c", "1", "-m", str(streams), "-d", str(body), "--log-file", str(log),
             "-H", "content-type: application/grpc", "-H", "te: trailers", url],
            capture_output=True, text=True, check=True,
        ).stdout  # fmt: skip
        rows = [line.split("\t") for line in log.read_text().splitlines() if line.strip()]
    durations = sorted(int(r[2]) / 1e3 for r in rows)  # ms
    statuses = {r[1] for r in rows}
    finished = next(x for x in out.splitlines() if x.startswith("finished in"))
    rps = float(finished.split(",")[1].split()[0])
    return {
        "rps": rps,
        "requests": len(rows),
        "p50_ms": round(durations[len(durations) // 2], 3) if durations else None,
        "p99_ms": round(durations[int(len(durations) * 0.99)], 3) if durations else None,
        "http_statuses": sorted(statuses),
    }


# ----------------------------------------------------------------------------- server


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """``mmitf serve`` (or, with ``argv``, another server run by this Python or by ``python``:
    its arguments, ``{port}`` filled in), pinned to the server's core, once ``GET /readyz`` (or
    ``readiness``) answers 200 (within ``start_s``); run from ``cwd`` (this checkout, or another
    revision's worktree: ``bench/revisions.py``)."""

    def __init__(
        self,
        env: dict[str, str],
        *,
        cwd: Path = ROOT,
        pin: bool = True,
        argv: list[str] | None = None,
        python: str | None = None,
        start_s: float = 90.0,
        readiness: str = "/readyz",
    ) -> None:
        self.port = free_port()
        # the command line's module, in this checkout or in another revision's worktree (before
        # issue 35 it was app.cli)
        cli = "mmitf_cli" if (cwd / "mmitf_cli").is_dir() else "app.cli"
        argv = argv or ["-m", cli, "serve", "--host", "127.0.0.1", "--port", "{port}"]
        cmd = [
            *(["taskset", "-c", str(SERVER_CORE)] if pin else []),
            python or sys.executable,
            *(a.replace("{port}", str(self.port)) for a in argv),
        ]
        full_env = {
            **os.environ,
            "MMITF_BENCH_ROUTES": "1",
            "MMITF_LOG_LEVEL": "warning",
            "MMITF_INTRA_OP_THREADS": "1",
            "MMITF_GRPC_PORT": "0",  # servers side by side: a benchmark of gRPC gives its own
            **env,
        }
        self.proc = subprocess.Popen(
            cmd, cwd=cwd, env=full_env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        deadline = time.monotonic() + start_s
        while True:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=1) as s:
                    s.sendall(f"GET {readiness} HTTP/1.1\r\nHost: x\r\n\r\n".encode())
                    if b" 200 " in s.recv(256):
                        break
            except OSError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.proc.kill()  # not left running on the server's core
                self.proc.wait()
                raise RuntimeError("the server did not start")
            time.sleep(0.3)

    def rss_mb(self) -> float:
        pid = self.proc.pid
        try:  # taskset execs the server in the same process
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return round(int(line.split()[1]) / 1024, 1)
        except OSError:
            pass
        return float("nan")

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()


BATCHING_ON = {"MMITF_MAX_BATCH_SIZE": "64", "MMITF_MAX_WAIT_MS": "2"}  # the defaults
# a batch is whatever waits when the worker frees: the default before issue 36
BATCHING_AT_ONCE = {"MMITF_MAX_BATCH_SIZE": "64", "MMITF_MAX_WAIT_MS": "0"}
BATCHING_OFF = {"MMITF_MAX_BATCH_SIZE": "1", "MMITF_MAX_WAIT_MS": "0"}


def hands_alone_ms(jpeg: bytes, repeats: int = 30) -> float:
    """The hand models' own time on the frame (a photo: palm detector, landmark model), in this
    process, on the server's core (idle between runs): the core of the image path it is compared
    with."""
    from app.vision.decode import decode

    rgb = decode(jpeg, max_pixels=10**8, max_side=10**5).rgb
    os.sched_setaffinity(0, {SERVER_CORE})
    try:
        return _hands_alone_ms(rgb, repeats)
    finally:
        os.sched_setaffinity(0, {CLIENT_CORE})


def photo_detector() -> Any:
    """The hand models with the server's settings, as its photos' are made
    (``app.hands.batched.Hands``)."""
    from app.hands.landmarker import HandLandmarker
    from app.settings import Settings

    settings = Settings()
    return HandLandmarker(
        max_hands=settings.max_hands,
        min_detection_confidence=settings.hand_min_confidence,
        model_complexity=settings.hand_model_complexity,
    )


def _hands_alone_ms(rgb: Any, repeats: int) -> float:
    with photo_detector() as d:
        for _ in range(5):
            d.detect(rgb)
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            d.detect(rgb)
            times.append(time.perf_counter() - t)
    return round(statistics.median(times) * 1e3, 2)


def stalls(core: int, seconds: float = 3.0) -> dict[str, float]:
    """How much of ``seconds`` a busy loop on ``core`` did not get: the gaps of over 1 ms between
    its clock reads (this machine is a VM whose cores are taken away now and then). Nothing else
    of the benchmark runs meanwhile."""
    os.sched_setaffinity(0, {core})
    try:
        gaps = []
        last = start = time.perf_counter()
        while last - start < seconds:
            now = time.perf_counter()
            if now - last > 1e-3:
                gaps.append(now - last)
            last = now
    finally:
        os.sched_setaffinity(0, {CLIENT_CORE})
    return {
        "seconds": seconds,
        "lost_pct": round(100 * sum(gaps) / seconds, 1),
        "gaps_over_10ms": sum(g > 0.01 for g in gaps),
        "longest_ms": round(max(gaps, default=0.0) * 1e3, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/load.json")
    args = parser.parse_args()
    os.sched_setaffinity(0, {CLIENT_CORE})
    body = keypoints_body()
    keypoints = {
        path: http_request(path, body, "application/json")
        for path in ("/predict", "/_bench/direct", "/_bench/features")
    }
    jpeg, objects = frame_640x480()
    form, form_type = multipart(jpeg, objects)
    image_request = http_request("/predict", form, form_type)

    sweep: dict[str, dict[int, list[dict[str, Any]]]] = {}
    rate_runs: dict[int, list[dict[str, Any]]] = {}
    image_runs: list[dict[str, Any]] = []
    mp_runs: list[float] = []
    image_steps: list[dict[str, float]] = []  # the medians of those requests' timings_ms
    stall_runs: list[dict[str, float]] = []
    stream_runs: list[dict[str, Any]] = []  # one stream at 30 frames/s, each round
    stream_runs_one_hand: list[dict[str, Any]] = []  # the same with {"max_hands": 1}
    for _round in range(args.rounds):
        stall_runs.append(stalls(SERVER_CORE))
        print(f"server core, a busy loop for 3 s: {stall_runs[-1]}", flush=True)
        for label, env in (
            ("batching on", BATCHING_ON),
            ("batching on, no waiting", BATCHING_AT_ONCE),
            ("batching off", BATCHING_OFF),
        ):
            server = Server(env)
            try:
                routes = {label: keypoints["/predict"]}
                if label == "batching on":
                    routes["direct (no queue)"] = keypoints["/_bench/direct"]
                    routes["features only (ceiling)"] = keypoints["/_bench/features"]
                for c in CONCURRENCY:
                    for name, req in routes.items():
                        r = asyncio.run(closed_loop(server.port, req, c, args.seconds))
                        sweep.setdefault(name, {}).setdefault(c, []).append(r)
                        print(
                            f"{name:24} c={c:2d}: {r['rps']:8.1f} req/s  p50 {r['p50_ms']:.2f} ms"
                            f"  p99 {r['p99_ms']:.2f} ms",
                            flush=True,
                        )
                if label == "batching on":
                    for rate in RATES:
                        r = asyncio.run(
                            open_loop(server.port, keypoints["/predict"], rate, args.seconds)
                        )
                        rate_runs.setdefault(rate, []).append(r)
                        print(
                            f"rate {rate:5d}/s: {r['rps']:8.1f} req/s  p50 {r['p50_ms']:.2f} ms"
                            f"  p99 {r['p99_ms']:.2f} ms",
                            flush=True,
                        )
                    answers: list[bytes] = []
                    image_runs.append(
                        asyncio.run(
                            closed_loop(server.port, image_request, 1, args.seconds, answers)
                        )
                    )
                    steps = [json.loads(a)["timings_ms"] for a in answers]
                    image_steps.append(
                        {k: round(statistics.median(t[k] for t in steps), 2) for k in steps[0]}
                    )
                    mp_runs.append(hands_alone_ms(jpeg))  # right after, on the same core
                    stream_runs.append(asyncio.run(stream(server.port, jpeg, objects, 30, 8)))
                    track_one = {"max_hands": 1}
                    stream_runs_one_hand.append(
                        asyncio.run(stream(server.port, jpeg, objects, 30, 8, track_one))
                    )
            finally:
                server.stop()

    stream_stalls = stalls(SERVER_CORE)
    print(f"server core, a busy loop for 3 s before the streams: {stream_stalls}", flush=True)
    server = Server(BATCHING_ON)
    try:
        rss_before = server.rss_mb()

        async def four() -> list[dict[str, Any]]:
            return list(
                await asyncio.gather(*(stream(server.port, jpeg, objects, 30, 8) for _ in range(4)))
            )

        many = asyncio.run(four())
        rss_after = server.rss_mb()
    finally:
        server.stop()
    mp = statistics.median(mp_runs)
    image_rounds = [
        {
            "p50_ms": r["p50_ms"],
            "hands_alone_ms": m,
            "in_request_hands_ms": steps["hands"],  # the server's own, in those requests
            "timings_ms": steps,
        }
        for r, m, steps in zip(image_runs, mp_runs, image_steps, strict=True)
    ]
    in_request_mp = statistics.median(r["in_request_hands_ms"] for r in image_rounds)

    def best(runs: list[dict[str, Any]], key: str = "rps") -> dict[str, Any]:
        """Of repeated runs, the median by ``key`` (throughput, or a stream's answered rate)."""
        return sorted(runs, key=lambda r: r[key])[len(runs) // 2]

    one = best(stream_runs, "answered_fps")
    one_hand = best(stream_runs_one_hand, "answered_fps")

    table = {name: {c: best(runs) for c, runs in by_c.items()} for name, by_c in sweep.items()}
    print(
        f"\n{'keypoints, req/s (p50 / p99 ms)':28}"
        + "".join(f"{f'c={c}':>22}" for c in CONCURRENCY)
    )
    for name, by_c in table.items():
        cells = "".join(
            f"{r['rps']:>8.0f} ({r['p50_ms']:.1f}/{r['p99_ms']:.1f})".rjust(22)
            for r in by_c.values()
        )
        print(f"{name:28}{cells}")
    print("\nconstant rate (batching on):")
    for rate, runs in rate_runs.items():
        r = best(runs)
        print(
            f"  {rate:5d}/s offered: {r['rps']:7.0f} served, p50 {r['p50_ms']:.2f} ms, "
            f"p95 {r['p95_ms']:.2f} ms, p99 {r['p99_ms']:.2f} ms"
        )
    img = best(image_runs)
    print(
        f"\n640x480 JPEG, 1 connection: p50 {img['p50_ms']:.1f} ms; its hand models alone "
        f"{mp:.1f} ms, in the requests (timings_ms.hands) {in_request_mp:.1f} ms"
    )
    print(f"server core stalls per round: {stall_runs}")
    print(f"stream, 1 at 30 fps (the median round): {one}")
    print(f"the same with max_hands 1: {one_hand}")
    print(f"streams, 4 at 30 fps: {many}; server RSS {rss_before} -> {rss_after} MB")
    # the checks per round (each round's routes ran on one server, minutes apart at most: the
    # machine's noise drifts between rounds more than within one), then their median
    on, ceiling, direct = (sweep[k] for k in ("batching on", "features only (ceiling)",
                                                  "direct (no queue)"))  # fmt: skip
    per_round = {
        "c32_share_of_ceiling": [round(a["rps"] / b["rps"], 3)
                                 for a, b in zip(on[32], ceiling[32], strict=True)],
        "c32_p99_ms": [r["p99_ms"] for r in on[32]],
        "ceiling_c32_p99_ms": [r["p99_ms"] for r in ceiling[32]],  # the machine's share of it
        f"rate_{RATES[0]}_p99_ms": [r["p99_ms"] for r in rate_runs[RATES[0]]],
        "c1_median_vs_direct": [round(a["p50_ms"] / b["p50_ms"], 3)
                                for a, b in zip(on[1], direct[1], strict=True)],
        "image_median_minus_hands_alone_ms": [round(r["p50_ms"] - r["hands_alone_ms"], 2)
                                            for r in image_rounds],
        "image_median_minus_in_request_hands_ms": [
            round(r["p50_ms"] - r["in_request_hands_ms"], 2) for r in image_rounds],
        "one_stream_answered_fps": [r["answered_fps"] for r in stream_runs],
        "one_stream_max_hands_1_answered_fps": [r["answered_fps"] for r in stream_runs_one_hand],
        "one_stream_answered_fps_after_1s": [r["answered_fps_after_1s"] for r in stream_runs],
        "one_stream_max_hands_1_answered_fps_after_1s": [
            r["answered_fps_after_1s"] for r in stream_runs_one_hand],
    }  # fmt: skip

    result = {
        "machine": {"cpus": os.cpu_count(), "server_core": SERVER_CORE, "client_core": CLIENT_CORE},
        "seconds_per_point": args.seconds,
        "rounds": args.rounds,
        "keypoints_closed_loop": {
            name: {str(c): r for c, r in by_c.items()} for name, by_c in table.items()
        },
        "keypoints_constant_rate": {str(rate): best(runs) for rate, runs in rate_runs.items()},
        "image_640x480": {
            "closed_loop_1": img,
            "hands_alone_ms": mp,
            "in_request_hands_ms": in_request_mp,
            "rounds": image_rounds,
        },
        "server_core_stalls": {"rounds": stall_runs, "before_streams": stream_stalls},
        "stream_one_30fps": one,
        "stream_one_30fps_max_hands_1": one_hand,
        "streams_four_30fps": many,
        "server_rss_mb": {"before_streams": rss_before, "after_streams": rss_after},
        "checks": {k: round(statistics.median(v), 3) for k, v in per_round.items()},
        "checks_per_round": per_round,
    }
    print(f"\nchecks (median over rounds): {result['checks']}")
    print(f"per round: {per_round}")
    write_results(args.out, result)


if __name__ == "__main__":
    main()

"""The image path against MediaPipe 0.10.21 alone, as a user would serve it instead, in one
interleaved run.

    python -m bench hands [--rounds 3] [--seconds 10] [--streams 8]
                          [--mediapipe-python .venv-mp/bin/python]
                          [--out bench/results/hands.json]

Two servers as in ``bench/load.py`` (pinned to core 0, this client on core 1, ONNX Runtime on one
thread), started at once and measured in turn, the side that goes first alternating by round:
``mmitf`` (``mmitf serve``, this environment) and ``mediapipe``, the peer
``../shared/peers/srv_g_mediapipe.py`` (``solutions.hands`` in video mode behind a websocket that
speaks ``/stream``'s frame protocol), run by ``--mediapipe-python``, an environment of its own
(``python3.11 -m venv .venv-mp && .venv-mp/bin/pip install mediapipe==0.10.21 numpy==1.26.4
starlette uvicorn websockets``, its docstring). Each round, on each server:

- ``stream_1280x720``: one websocket stream of the real tabletop frame cut to 16:9 and scaled to
  1280 x 720 (JPEG, one pointing hand; ``bench/load.py``'s ``frame``: stretched to 16:9, the
  photo's hand is found by neither side) at 30 frames/s for ``--seconds``: frames answered a
  second, lag p50 / p95, and the server's CPU time per answered frame (all its threads, from /proc);
- ``streams_640x480_15fps``: ``--streams`` streams of the 640 x 480 frame at 15 frames/s at once:
  frames answered, the server's CPU per answered frame, and from it the image streams at 15
  frames/s one core serves (1000 ms / (CPU-ms a frame x 15)); on the ONNX server the landmark
  model's batch sizes over the round (``mmitf_batch_size_hands{model="hand_landmarks"}``);
- ``photo_640x480``, ``photo_1280x720`` (mmitf only: the peer serves no photos): ``POST
  /predict`` of the frame with its objects, one at a time: p50 latency;

and once, after the first round, pinned to core 0: each step alone (the frame's decode, the
palm detector, the landmark model on the hand's region: the floors a tracked frame, decode +
landmark model, and a photo, decode + palm detector + landmark model, can be held to; and what a
half-size or a fast-IDCT decode would cost instead, with the hand's size in the frame), and each
photo's hands found alone on the decoded frames: MediaPipe's static graph (by
``--mediapipe-python``) and the service's models one at a time
(``app.hands.landmarker.HandLandmarker``): p50 of one frame. The medians over rounds, the ratios
mmitf / MediaPipe, and the service's against its floors, are printed as a table and written
(``--out``) with every round's figures.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import load, median_s, write_results
from bench.procfs import window

MEDIAPIPE_PYTHON = load.ROOT / ".venv-mp" / "bin" / "python"
PEERS = load.ROOT.parent / "shared" / "peers"
SIDES = ("mmitf", "mediapipe")
PHOTOS = 20  # requests a photo size a round

# each side's hands of one photo alone, pinned to the server's core: p50 ms by frame size
TIMED = """
out = {}
for name, path in json.loads(sys.argv[1]).items():
    rgb = cv2.cvtColor(cv2.imread(path), cv2.COLOR_BGR2RGB)
    for _ in range(5):
        find(rgb)
    times = []
    for _ in range(%(repeats)d):
        t = time.perf_counter(); find(rgb); times.append(time.perf_counter() - t)
    out[name] = round(statistics.median(times) * 1e3, 2)
print(json.dumps(out))
"""
ALONE = {
    "mmitf": """
import json, os, statistics, sys, time
import cv2
os.sched_setaffinity(0, {%(core)d})
from app.settings import Settings
from app.hands.landmarker import HandLandmarker
s = Settings()
d = HandLandmarker(max_hands=s.max_hands, model_complexity=s.hand_model_complexity,
                   min_detection_confidence=s.hand_min_confidence)
find = d.detect
""",
    "mediapipe": """
import json, os, statistics, sys, time
import cv2
os.sched_setaffinity(0, {%(core)d})
import mediapipe as mp
graph = mp.solutions.hands.Hands(static_image_mode=True, max_num_hands=4,
                                 min_detection_confidence=0.3, model_complexity=1)
find = graph.process
""",
}


def landmark_batches(port: int) -> dict[str, float]:
    """The landmark model's batch-size histogram of a server, cumulative by bucket."""
    import urllib.request

    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    found = re.findall(
        r'mmitf_batch_size_hands_bucket\{le="([^"]+)",model="hand_landmarks"\} (\S+)', text
    )
    return {le: float(v) for le, v in found}


def histogram_delta(before: dict[str, float], after: dict[str, float]) -> dict[str, Any]:
    """Batches by size bucket over a window, and the share of crops in batches of more than one."""
    cumulative = {le: after.get(le, 0.0) - before.get(le, 0.0) for le in after}
    total = cumulative.get("+Inf", 0.0)
    ones = cumulative.get("1.0", 0.0)
    return {"batches": total, "batches_of_one": ones, "by_bucket_cumulative": cumulative}


async def photos(port: int, request: bytes, n: int) -> float:
    """p50 ms of ``n`` requests one at a time on one connection."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    times = []
    try:
        for _ in range(n):
            t = time.perf_counter()
            writer.write(request)
            status, body, _ = await load.response(reader)
            times.append(time.perf_counter() - t)
            if status != 200:
                raise RuntimeError(f"photo answered {status}: {body[:200]!r}")
    finally:
        writer.close()
    return round(statistics.median(times) * 1e3, 2)


async def streams_at_once(port: int, jpeg: bytes, objects: list[Any], n: int, seconds: float):  # type: ignore[no-untyped-def]
    return await asyncio.gather(*(load.stream(port, jpeg, objects, 15, seconds) for _ in range(n)))


def one_round(
    side: str, server: load.Server, frames: dict[str, Any], args: argparse.Namespace
) -> dict[str, Any]:
    out: dict[str, Any] = {}
    jpeg, objects = frames["1280x720"]
    with window([server.proc.pid]) as w:
        s = asyncio.run(load.stream(server.port, jpeg, objects, 30, args.seconds))
    out["stream_1280x720"] = {
        **s,
        "server_cpu_ms_per_frame": round(w.cpu[server.proc.pid] * 1e3 / max(1, s["answered"]), 2),
    }
    jpeg, objects = frames["640x480"]
    before = landmark_batches(server.port) if side == "mmitf" else {}
    with window([server.proc.pid]) as w:
        many = asyncio.run(streams_at_once(server.port, jpeg, objects, args.streams, args.seconds))
    answered = sum(r["answered"] for r in many)
    cpu_ms = w.cpu[server.proc.pid] * 1e3 / max(1, answered)
    out["streams_640x480_15fps"] = {
        "streams": args.streams,
        "answered": answered,
        "sent": sum(r["sent"] for r in many),
        "answered_fps_per_stream": round(answered / args.seconds / args.streams, 1),
        "server_cpu_ms_per_frame": round(cpu_ms, 2),
        "streams_per_core_15fps": round(1000 / (cpu_ms * 15), 2),
        "lag_p50_ms_median_of_streams": statistics.median(
            r["lag_p50_ms"] for r in many if r["lag_p50_ms"] is not None
        ),
    }
    if side != "mmitf":
        return out
    out["streams_640x480_15fps"]["landmark_batches"] = histogram_delta(
        before, landmark_batches(server.port)
    )
    for size, (jpeg, objects) in frames.items():
        form, content_type = load.multipart(jpeg, objects)
        request = load.http_request("/predict", form, content_type)
        out[f"photo_{size}_p50_ms"] = asyncio.run(photos(server.port, request, PHOTOS))
    return out


def alone(python: Path, side: str, frames: dict[str, Any], repeats: int = 20) -> dict[str, float]:
    """``side``'s hands of each frame as a photo, alone, by ``python``, on the server's core:
    p50 ms a frame."""
    folder = load.ROOT / "bench" / "results" / ".hands-frames"
    folder.mkdir(exist_ok=True)
    paths = {}
    for size, (jpeg, _) in frames.items():
        paths[size] = str(folder / f"{size}.jpg")
        Path(paths[size]).write_bytes(jpeg)
    try:
        done = subprocess.run(
            [str(python), "-c",
             (ALONE[side] + TIMED) % {"core": load.SERVER_CORE, "repeats": repeats},
             json.dumps(paths)],
            cwd=load.ROOT, capture_output=True, text=True, check=True,
        )  # fmt: skip
    finally:
        for path in paths.values():
            Path(path).unlink()
        folder.rmdir()
    return {k: float(v) for k, v in json.loads(done.stdout.strip().splitlines()[-1]).items()}


def floors(frames: dict[str, Any], repeats: int = 50) -> dict[str, dict[str, float]]:
    """What a frame must cost, each step alone on the server's core (p50 ms), in this process:
    its decode, the palm detector on it, and the landmark model on the hand's region (the crop
    and the run: what a tracked frame runs), as the service runs them (one thread)."""

    import simplejpeg

    from app.hands.landmarker import HandLandmarker
    from app.settings import Settings
    from app.vision.decode import decode

    s = Settings()
    os.sched_setaffinity(0, {load.SERVER_CORE})
    try:
        out = {}
        for size, (jpeg, _) in frames.items():
            lm = HandLandmarker(
                max_hands=s.max_hands,
                model_complexity=s.hand_model_complexity,
                min_detection_confidence=s.hand_min_confidence,
                tracking=True,
            )
            rgb = decode(jpeg, max_pixels=10**8, max_side=10**5).rgb
            if not lm.detect(rgb):
                raise RuntimeError(f"no hand in the {size} frame")
            region = lm.track.regions[0]

            def p50(fn: Any) -> float:
                return round(median_s(fn, repeats, warmup=5) * 1e3, 3)

            row = {
                "decode": p50(lambda j=jpeg: decode(j, max_pixels=10**8, max_side=10**5)),
                "palm_detector": p50(lambda r=rgb, m=lm.models: m.palms([r])),
                "landmark_model": p50(lambda r=rgb, g=region, m=lm.models: m.landmarks([(r, g)])),
            }
            # what a smaller decode would save (libjpeg-turbo's DCT scaling, by simplejpeg; its
            # pixels are not the full decode's, so the service does not use it) and the hand's
            # size in the frame, which says whether a half-size decode would still fill the
            # landmark model's 224 x 224 crop
            h, w = rgb.shape[:2]
            row["decode_half_size"] = p50(
                lambda j=jpeg, h=h, w=w: simplejpeg.decode_jpeg(
                    j, "RGB", min_height=h // 2, min_width=w // 2
                )
            )
            row["decode_fast_idct_upsampling"] = p50(
                lambda j=jpeg: simplejpeg.decode_jpeg(j, "RGB", fastdct=True, fastupsample=True)
            )
            row["hand_region_px"] = round(region.width, 1)
            row["stream_floor"] = round(row["landmark_model"] + row["decode"], 3)
            row["photo_floor"] = round(row["stream_floor"] + row["palm_detector"], 3)
            out[size] = row
        return out
    finally:
        os.sched_setaffinity(0, {load.CLIENT_CORE})


def median(rounds: list[dict[str, Any]], *keys: str) -> float:
    values = []
    for r in rounds:
        v: Any = r
        for k in keys:
            v = v[k]
        values.append(v)
    return round(statistics.median(values), 2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--streams", type=int, default=8)
    parser.add_argument("--mediapipe-python", type=Path, default=MEDIAPIPE_PYTHON)
    parser.add_argument("--out", type=Path, default=load.ROOT / "bench/results/hands.json")
    args = parser.parse_args()
    if not args.mediapipe_python.exists():
        raise SystemExit(
            f"no {args.mediapipe_python}: make the MediaPipe peer's environment first, "
            "python3.11 -m venv .venv-mp && .venv-mp/bin/pip install mediapipe==0.10.21 "
            "numpy==1.26.4 starlette uvicorn websockets"
        )
    os.sched_setaffinity(0, {load.CLIENT_CORE})
    frames = {"640x480": load.frame(640, 480), "1280x720": load.frame(1280, 720, crop=True)}
    peer = ["-m", "uvicorn", "srv_g_mediapipe:app", "--app-dir", str(PEERS), "--host",
            "127.0.0.1", "--port", "{port}", "--log-level", "warning"]  # fmt: skip
    servers = {
        "mmitf": load.Server(load.BATCHING_ON),
        "mediapipe": load.Server({}, argv=peer, python=str(args.mediapipe_python)),
    }
    rounds: dict[str, list[dict[str, Any]]] = {side: [] for side in SIDES}
    stalls = []
    by_itself: dict[str, dict[str, float]] = {}
    floor: dict[str, dict[str, float]] = {}
    try:
        for i in range(args.rounds):
            stalls.append(load.stalls(load.SERVER_CORE))
            print(f"round {i + 1}: server core, a busy loop for 3 s: {stalls[-1]}", flush=True)
            for side in SIDES if i % 2 == 0 else SIDES[::-1]:
                r = one_round(side, servers[side], frames, args)
                rounds[side].append(r)
                st, many = r["stream_1280x720"], r["streams_640x480_15fps"]
                photos = ""
                if side == "mmitf":
                    photos = (f"; photo p50 {r['photo_640x480_p50_ms']} / "
                              f"{r['photo_1280x720_p50_ms']} ms")  # fmt: skip
                print(
                    f"  {side:9} 1280x720 stream {st['answered_fps']:4.1f} fps, lag p50 "
                    f"{st['lag_p50_ms']} ms, {st['server_cpu_ms_per_frame']} CPU-ms a frame; "
                    f"{args.streams} x 15 fps: {many['server_cpu_ms_per_frame']} CPU-ms a frame, "
                    f"{many['streams_per_core_15fps']} streams a core{photos}",
                    flush=True,
                )
            if i == 0:
                floor = floors(frames)
                print(f"  each step alone, p50 ms: {floor}", flush=True)
                for side, python in (
                    ("mediapipe", args.mediapipe_python),
                    ("mmitf", sys.executable),
                ):
                    by_itself[side] = alone(Path(python), side, frames)
                print(f"  each side's photo hands alone, p50 ms: {by_itself}", flush=True)
    finally:
        for server in servers.values():
            server.stop()

    rows = [
        ("1280x720 stream at 30 fps: frames answered a second",
         ("stream_1280x720", "answered_fps")),
        ("  lag p50 ms", ("stream_1280x720", "lag_p50_ms")),
        ("  lag p95 ms", ("stream_1280x720", "lag_p95_ms")),
        ("  server CPU-ms a frame", ("stream_1280x720", "server_cpu_ms_per_frame")),
        (f"{args.streams} streams 640x480 at 15 fps: server CPU-ms a frame",
         ("streams_640x480_15fps", "server_cpu_ms_per_frame")),
        ("  image streams at 15 fps a core", ("streams_640x480_15fps", "streams_per_core_15fps")),
        ("  frames answered a second a stream",
         ("streams_640x480_15fps", "answered_fps_per_stream")),
    ]  # fmt: skip
    summary: dict[str, dict[str, float]] = {}
    print(f"\n{'median of ' + str(args.rounds) + ' rounds':58} {'mmitf':>9} {'mediapipe':>9} ratio")
    for label, keys in rows:
        a, b = (median(rounds[side], *keys) for side in SIDES)
        ratio = round(a / b, 3) if b else float("nan")
        summary[label.strip()] = {"mmitf": a, "mediapipe": b, "ratio": ratio}
        print(f"{label:58} {a:9.2f} {b:9.2f} {ratio:5.2f}")
    for size in frames:
        photo = median(rounds["mmitf"], f"photo_{size}_p50_ms")
        print(
            f"photo {size}: the service p50 {photo} ms; alone, its hand models "
            f"{by_itself['mmitf'][size]} ms, MediaPipe's {by_itself['mediapipe'][size]} ms"
        )
    against = {
        "1280x720 stream: CPU a frame / (landmark model + decode)": (
            median(rounds["mmitf"], "stream_1280x720", "server_cpu_ms_per_frame"),
            floor["1280x720"]["stream_floor"]),
        f"{args.streams} x 640x480 streams: CPU a frame / (landmark model + decode)": (
            median(rounds["mmitf"], "streams_640x480_15fps", "server_cpu_ms_per_frame"),
            floor["640x480"]["stream_floor"]),
        "640x480 photo: p50 / (palm detector + landmark model + decode)": (
            median(rounds["mmitf"], "photo_640x480_p50_ms"), floor["640x480"]["photo_floor"]),
    }  # fmt: skip
    for label, (got, least) in against.items():
        summary[label] = {"mmitf": got, "floor": least, "ratio": round(got / least, 3)}
        print(f"{label:70} {got:6.2f} / {least:6.2f} = {got / least:.2f}")
    batches = [r["streams_640x480_15fps"]["landmark_batches"] for r in rounds["mmitf"]]
    print(
        "landmark batches with "
        f"{args.streams} streams (per round, batches / of one): "
        f"{[(b['batches'], b['batches_of_one']) for b in batches]}"
    )
    write_results(
        args.out,
        {
            "rounds": args.rounds,
            "seconds": args.seconds,
            "server_core_stalls": stalls,
            "summary": summary,
            "hands_alone_p50_ms": by_itself,
            "floors_p50_ms": floor,
            "runs": rounds,
        },
    )


if __name__ == "__main__":
    main()

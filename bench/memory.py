"""The resident memory of one `mmitf serve` process, the figure deploy/base/deployment.yaml's
memory request and limit are sized from: ready, after keypoint and image requests, and with N
image streams open (each holds a MediaPipe instance of its own).

    .venv/bin/python bench/memory.py --streams 2 16

Prints a table and writes the figures as JSON (``--out``). VmRSS from /proc (Linux).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
from websockets.sync.client import connect

ROOT = Path(__file__).resolve().parents[1]
FRAME = ROOT / "tests" / "data" / "hand_photos" / "demo_pointing.png"  # a hand, committed
OBJECTS = [{"label": "left", "centroid": [100, 100]}, {"label": "right", "centroid": [300, 300]}]
# a hand pointing straight down from (300, 200): tests/test_api.py's pointing_hand
HAND = [[300, 200], [320, 220], [330, 240], [332, 260], [330, 275],  # wrist, thumb
        [300, 270], [300, 290], [300, 310], [300, 330],  # index, straight down
        [290, 265], [290, 285], [292, 280], [293, 270],  # the other three folded
        [280, 265], [280, 285], [282, 280], [283, 270],
        [270, 265], [270, 285], [272, 280], [273, 270]]  # fmt: skip
KEYPOINTS = {"image": {"width": 640, "height": 480}, "hands": [{"landmarks": HAND}],
             "objects": OBJECTS}  # fmt: skip


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def measure(streams: int, frames: int) -> dict[str, float]:
    port = free_port()
    serve = [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1", "--port", str(port)]
    env = {**os.environ, "MMITF_LOG_LEVEL": "warning", "MMITF_MAX_STREAMS": str(max(16, streams))}
    proc = subprocess.Popen(serve, cwd=ROOT, env=env, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    try:
        start = time.monotonic()
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if proc.poll() is not None or time.monotonic() - start > 120:
                raise RuntimeError("the service did not start")
            time.sleep(0.1)
        out = {"start_s": time.monotonic() - start, "ready_mib": rss_mib(proc.pid)}
        png = FRAME.read_bytes()
        with httpx.Client(base_url=url, timeout=30) as c:
            for _ in range(50):
                c.post("/predict", json=KEYPOINTS).raise_for_status()
            for _ in range(20):
                files = {"image": ("frame.png", png, "image/png")}
                data = {"objects": json.dumps(OBJECTS)}
                c.post("/predict", files=files, data=data).raise_for_status()
        out["requests_mib"] = rss_mib(proc.pid)
        with contextlib.ExitStack() as stack:
            for _ in range(streams):
                ws = stack.enter_context(connect(f"ws://127.0.0.1:{port}/stream", max_size=None))
                ws.send(json.dumps({"type": "objects", "objects": OBJECTS}))
                for _ in range(frames):
                    ws.send(png)
                    assert json.loads(ws.recv(timeout=30))["type"] == "prediction"
            out[f"streams_{streams}_mib"] = rss_mib(proc.pid)
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
        return out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--streams", type=int, nargs="+", default=[2, 16])
    parser.add_argument("--frames", type=int, default=20, help="image frames sent per stream")
    parser.add_argument("--out", type=Path, help="write the figures here as JSON")
    args = parser.parse_args()
    runs = {n: measure(n, args.frames) for n in args.streams}
    print("| streams | start (s) | ready (MiB) | after 50 keypoints + 20 images (MiB) | "
          "streams open (MiB) |")  # fmt: skip
    print("|---|---|---|---|---|")
    for n, r in runs.items():
        print(f"| {n} | {r['start_s']:.1f} | {r['ready_mib']:.0f} | {r['requests_mib']:.0f} | "
              f"{r[f'streams_{n}_mib']:.0f} |")  # fmt: skip
    if args.out:
        args.out.write_text(json.dumps({str(n): r for n, r in runs.items()}, indent=1) + "\n")


if __name__ == "__main__":
    main()

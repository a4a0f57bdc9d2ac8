"""The resident memory of one ``mmitf serve`` process: ready, after requests, with N streams.

    python -m bench memory [--streams 2 16] [--frames 20] [--out bench/results/memory.json]

The figure deploy/base/deployment.yaml's memory request and limit are sized from: ready, after
keypoint and image requests, and with N image streams open (each holds a MediaPipe instance of
its own). Prints a table; VmRSS from /proc (Linux).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path

import httpx
from websockets.sync.client import connect

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import write_results  # noqa: E402
from bench.load import Server, keypoints_body  # noqa: E402
from bench.procfs import memory_mb  # noqa: E402

FRAME = ROOT / "tests" / "data" / "hand_photos" / "demo_pointing.png"  # a hand, committed
OBJECTS = [{"label": "left", "centroid": [100, 100]}, {"label": "right", "centroid": [300, 300]}]


def rss_mib(pid: int) -> float:
    return memory_mb(pid)["rss_mb"]


def measure(streams: int, frames: int) -> dict[str, float]:
    start = time.monotonic()
    server = Server({"MMITF_MAX_STREAMS": str(max(16, streams))}, pin=False)
    pid, url = server.proc.pid, f"http://127.0.0.1:{server.port}"
    try:
        out = {"start_s": time.monotonic() - start, "ready_mib": rss_mib(pid)}
        png, keypoints = FRAME.read_bytes(), keypoints_body()
        json_body = {"content-type": "application/json"}
        with httpx.Client(base_url=url, timeout=30) as c:
            for _ in range(50):
                c.post("/predict", content=keypoints, headers=json_body).raise_for_status()
            for _ in range(20):
                files = {"image": ("frame.png", png, "image/png")}
                data = {"objects": json.dumps(OBJECTS)}
                c.post("/predict", files=files, data=data).raise_for_status()
        out["requests_mib"] = rss_mib(pid)
        with contextlib.ExitStack() as stack:
            for _ in range(streams):
                ws = stack.enter_context(connect(f"ws://{url[7:]}/stream", max_size=None))
                ws.send(json.dumps({"type": "objects", "objects": OBJECTS}))
                for _ in range(frames):
                    ws.send(png)
                    assert json.loads(ws.recv(timeout=30))["type"] == "prediction"
            out[f"streams_{streams}_mib"] = rss_mib(pid)
        return out
    finally:
        server.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--streams", type=int, nargs="+", default=[2, 16])
    parser.add_argument("--frames", type=int, default=20, help="image frames sent per stream")
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/memory.json")
    args = parser.parse_args()
    runs = {n: measure(n, args.frames) for n in args.streams}
    print("| streams | start (s) | ready (MiB) | after 50 keypoints + 20 images (MiB) | "
          "streams open (MiB) |")  # fmt: skip
    print("|---|---|---|---|---|")
    for n, r in runs.items():
        print(f"| {n} | {r['start_s']:.1f} | {r['ready_mib']:.0f} | {r['requests_mib']:.0f} | "
              f"{r[f'streams_{n}_mib']:.0f} |")  # fmt: skip
    write_results(args.out, {"streams": {str(n): r for n, r in runs.items()}})


if __name__ == "__main__":
    main()

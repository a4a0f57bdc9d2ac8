"""The idle spinners (``MMITF_IDLE_SPIN_MS``, ``app/keepawake.py``) on and off, interleaved.

    python bench/idle_spin.py [--pairs 8] [--slice 1.5] [--out bench/results/idle_spin.json]

Two ``mmitf serve`` processes, both pinned to core 0 (``bench/load.py``'s server): one with
``MMITF_IDLE_SPIN_MS=40``, one with ``MMITF_IDLE_SPIN_MS=0`` (off, the default). From core 1,
in alternating slices of ``--slice`` seconds (``--pairs`` of each, the order swapped every
other pair, so that both meet the same stretches of this noisy VM), each is sent

- the 640 x 480 JPEG with its objects as multipart, one client (``timings_ms.hands`` kept: the
  MediaPipe time inside the requests);
- the keypoints JSON at one client, and at 32 (throughput: the spinner must cost nothing under
  load, when the core has no idle time to fill);
- one websocket stream of that JPEG at 30 frames/s, for at least 3 s (its first second is not
  counted: ``bench/load.py``).

Then the spinner's claim to take only time nobody else wants: a CPU-bound program on the server's
core counts loop turns for 2 s, with a spinner's window held open on that core (``KeepAwake``
itself, no server) and without, six interleaved pairs.

While a server is not being sent anything its window has closed, so its spinner blocks and does
not take the core from the other. The spinner's CPU seconds, per second of each slice, say what
the window cost (``/proc``: the children of the server process).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import load  # bench/load.py: the server, the client, the request bodies, the stall meter

TICK = os.sysconf("SC_CLK_TCK")


def _children_cpu_s(pid: int) -> float:
    """CPU seconds the server's child processes (its spinners) have used."""
    total = 0.0
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:  # a thread (a stream's) may end meanwhile
            children = (task / "children").read_text().split()
        except FileNotFoundError:
            continue
        for child in children:
            fields = Path(f"/proc/{child}/stat").read_text().rsplit(") ", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / TICK
    return total


def _q(values: list[float], q: float) -> float:
    return round(float(np.quantile(values, q)) * 1e3, 2)


NEIGHBOUR = """
import os, time
os.sched_setaffinity(0, {%d})
n, end = 0, time.perf_counter() + 2.0
while time.perf_counter() < end:
    n += 1
print(n)
"""


def neighbour_turns(pairs: int = 6) -> dict[str, list[int]]:
    """Loop turns of a CPU-bound program on the server's core in 2 s, beside an open spinner
    window and beside none."""
    from app.keepawake import KeepAwake

    def turns() -> int:
        code = NEIGHBOUR % load.SERVER_CORE
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        return int(out.stdout)

    spin = KeepAwake(5000.0, {load.SERVER_CORE})
    spin.start()
    found: dict[str, list[int]] = {"spinning": [], "none": []}
    try:
        for k in range(pairs):
            for side in ("spinning", "none") if k % 2 == 0 else ("none", "spinning"):
                if side == "spinning":
                    for _ in range(2):  # two short idle gaps open the window (5 s)
                        spin.busy()
                        spin.idle()
                found[side].append(turns())
                spin.busy()  # the window closes
                time.sleep(0.2)
    finally:
        spin.close()
    return found


def _median(runs: list[dict[str, Any]], key: str) -> float:
    return round(float(statistics.median(r[key] for r in runs)), 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=8)
    parser.add_argument("--slice", type=float, default=1.5, help="seconds per slice")
    parser.add_argument("--out", type=Path, default=load.ROOT / "bench/results/idle_spin.json")
    args = parser.parse_args()
    os.sched_setaffinity(0, {load.CLIENT_CORE})
    jpeg, objects = load.frame_640x480()
    form, form_type = load.multipart(jpeg, objects)
    image = load.http_request("/predict", form, form_type)
    keypoints = load.http_request("/predict", load.keypoints_body(), "application/json")
    stalls_before = load.stalls(load.SERVER_CORE)
    print(f"server core, a busy loop for 3 s: {stalls_before}", flush=True)
    servers = {"on": load.Server({**load.BATCHING_ON, "MMITF_IDLE_SPIN_MS": "40"}),
               "off": load.Server({**load.BATCHING_ON, "MMITF_IDLE_SPIN_MS": "0"})}  # fmt: skip
    kinds = ("image", "keypoints_c1", "keypoints_c32", "stream")
    lat: dict[str, dict[str, list[float]]] = {s: {k: [] for k in kinds} for s in servers}
    hands: dict[str, list[float]] = {s: [] for s in servers}
    rps: dict[str, dict[str, list[float]]] = {s: {k: [] for k in kinds} for s in servers}
    streams: dict[str, list[dict[str, Any]]] = {s: [] for s in servers}
    spin_share: dict[str, dict[str, list[float]]] = {s: {k: [] for k in kinds} for s in servers}
    try:
        for server in servers.values():  # warm both: the first requests pay for lazy set-ups
            asyncio.run(load.closed_loop(server.port, image, 1, 0.5))
            asyncio.run(load.closed_loop(server.port, keypoints, 8, 0.5))
        for k in range(args.pairs):
            for side in ("on", "off") if k % 2 == 0 else ("off", "on"):
                port, pid = servers[side].port, servers[side].proc.pid
                for kind in kinds:
                    time.sleep(0.1)  # the other server's window closes
                    cpu, t = _children_cpu_s(pid), time.perf_counter()
                    if kind == "stream":
                        seconds = max(3.0, args.slice)  # its first second is left out
                        r = asyncio.run(load.stream(port, jpeg, objects, 30, seconds))
                        streams[side].append(r)
                    else:
                        bodies: list[bytes] = []
                        r = asyncio.run(load.closed_loop(
                            port, image if kind == "image" else keypoints,
                            32 if kind == "keypoints_c32" else 1, args.slice,
                            bodies if kind == "image" else None, lat[side][kind],
                        ))  # fmt: skip
                        rps[side][kind].append(r["rps"])
                        hands[side] += [json.loads(b)["timings_ms"]["hands"] for b in bodies]
                    took = time.perf_counter() - t
                    spin_share[side][kind].append((_children_cpu_s(pid) - cpu) / took)
            print(f"pair {k + 1}/{args.pairs} done", flush=True)
    finally:
        for server in servers.values():
            server.stop()
    stalls_after = load.stalls(load.SERVER_CORE)
    neighbour = neighbour_turns()

    result: dict[str, Any] = {"pairs": args.pairs, "slice_s": args.slice,
                              "server_core_stalls": {"before": stalls_before,
                                                     "after": stalls_after},
                              "neighbour_turns_in_2s": neighbour}  # fmt: skip
    for side in servers:
        img = lat[side]["image"]
        out = {
            "image_p50_ms": _q(img, 0.5),
            "image_p99_ms": _q(img, 0.99),
            "image_hands_p50_ms": round(statistics.median(hands[side]), 2),
            "image_over_hands_ms": round(_q(img, 0.5) - statistics.median(hands[side]), 2),
            "keypoints_c1_p50_ms": _q(lat[side]["keypoints_c1"], 0.5),
            "keypoints_c1_p99_ms": _q(lat[side]["keypoints_c1"], 0.99),
            "keypoints_c32_rps": round(statistics.median(rps[side]["keypoints_c32"]), 1),
            "keypoints_c32_p99_ms": _q(lat[side]["keypoints_c32"], 0.99),
            "stream_lag_p50_ms": _median(streams[side], "lag_p50_ms"),
            "stream_lag_p95_ms": _median(streams[side], "lag_p95_ms"),
            "stream_answered_fps": _median(streams[side], "answered_fps_after_1s"),
            "spinner_cpu_share": {
                kind: round(statistics.median(v), 3) for kind, v in spin_share[side].items()
            },
        }
        result[side] = out
    print(f"\n{'':32} {'spinner on':>12} {'off':>12}")
    for key in result["on"]:
        if key == "spinner_cpu_share":
            continue
        print(f"{key:32} {result['on'][key]:>12} {result['off'][key]:>12}")
    for kind in kinds:
        print(f"{'spinner CPU share, ' + kind:32} {result['on']['spinner_cpu_share'][kind]:>12}")
    ratio = statistics.median(neighbour["spinning"]) / statistics.median(neighbour["none"])
    result["neighbour_work_ratio"] = round(ratio, 3)
    print(f"a CPU-bound program on the server's core, its work beside an open spinner window "
          f"against beside none: {ratio:.3f} (medians of {len(neighbour['none'])})")  # fmt: skip
    print(f"server core stalls: before {stalls_before}, after {stalls_after}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

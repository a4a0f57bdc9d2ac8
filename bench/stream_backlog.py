"""One websocket stream at 30 frames/s with and without the stream backlog, interleaved.

    python bench/stream_backlog.py [--rounds 4] [--seconds 8] [--out FILE]

Two servers, as in ``bench/load.py`` (pinned to core 0, this client on core 1): one with
``MMITF_STREAM_BACKLOG=1`` (only the newest frame ever waits) and one with the default (a stream
that keeps up keeps up to three waiting). Each round streams the 640 x 480 tabletop JPEG to one,
then the other, tracking the default number of hands and then one (``{"type": "config",
"max_hands": 1}``); a busy loop on the server's core says how much of it the machine took first.
Reported per run (and written to ``bench/results/stream_backlog.json`` unless ``--out`` says
otherwise): the answered frames per second over the whole stream and from 1 s on (the one-hand
stream's first frame waits for a new MediaPipe instance), frames dropped, lag p50 / p95.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import load  # bench/load.py: the server, the stream client, the stall meter

BACKLOGS = {"newest only (MMITF_STREAM_BACKLOG=1)": "1", "backlog 3 (the default)": "3"}
CONFIGS: dict[str, dict[str, Any] | None] = {"default hands": None, "max_hands 1": {"max_hands": 1}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--out", type=Path, default=load.ROOT / "bench/results/stream_backlog.json")
    args = parser.parse_args()
    os.sched_setaffinity(0, {load.CLIENT_CORE})
    jpeg, objects = load.frame_640x480()
    servers = {
        name: load.Server({**load.BATCHING_ON, "MMITF_STREAM_BACKLOG": value})
        for name, value in BACKLOGS.items()
    }
    runs: dict[str, dict[str, list[dict[str, Any]]]] = {
        name: {c: [] for c in CONFIGS} for name in BACKLOGS
    }
    stall_runs = []
    try:
        for _ in range(args.rounds):
            stall_runs.append(load.stalls(load.SERVER_CORE))
            print(f"server core, a busy loop for 3 s: {stall_runs[-1]}", flush=True)
            for name, server in servers.items():
                for config_name, config in CONFIGS.items():
                    r = asyncio.run(
                        load.stream(server.port, jpeg, objects, 30, args.seconds, config)
                    )
                    runs[name][config_name].append(r)
                    print(
                        f"{name:38} {config_name:14} {r['answered_fps']:5.1f} fps "
                        f"({r['answered_fps_after_1s']:5.1f} from 1 s), {r['dropped']:3d} dropped, "
                        f"lag p50 {r['lag_p50_ms']} / p95 {r['lag_p95_ms']} ms",
                        flush=True,
                    )
    finally:
        for server in servers.values():
            server.stop()

    def med(rs: list[dict[str, Any]], key: str) -> float:
        return round(statistics.median(r[key] for r in rs), 1)

    print(f"\n{'median over rounds':52} fps   from 1 s   dropped   lag p50   lag p95")
    summary: dict[str, dict[str, dict[str, float]]] = {}
    for name, by_config in runs.items():
        for config_name, rs in by_config.items():
            row = {
                key: med(rs, key)
                for key in ("answered_fps", "answered_fps_after_1s", "dropped", "lag_p50_ms",
                            "lag_p95_ms")
            }  # fmt: skip
            summary.setdefault(name, {})[config_name] = row
            print(
                f"{name + ', ' + config_name:52} {row['answered_fps']:4.1f}   "
                f"{row['answered_fps_after_1s']:8.1f}   {row['dropped']:7.0f}   "
                f"{row['lag_p50_ms']:7.1f}   {row['lag_p95_ms']:7.1f}"
            )
    result = {
        "rounds": args.rounds,
        "seconds": args.seconds,
        "server_core_stalls": stall_runs,
        "median": summary,
        "runs": runs,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

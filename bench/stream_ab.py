"""One websocket stream at 30 frames/s on servers that differ in one stream setting.

    python -m bench stream_ab [--vary backlog palm_every] [--rounds 4] [--seconds 8]
                              [--out bench/results/stream_ab.json]

Servers as in ``bench/load.py`` (pinned to core 0, this client on core 1), one per value, all
started at once and sent their streams in turn (interleaved), for each setting ``--vary`` names
(both by default):

- ``backlog``: ``MMITF_STREAM_BACKLOG=1`` (only the newest frame ever waits) against the default
  3 (a stream that keeps up keeps up to three waiting); streams tracking the default number of
  hands and then one (``{"type": "config", "max_hands": 1}``);
- ``palm_every``: ``MMITF_STREAM_PALM_EVERY`` 1 (MediaPipe's palm detector on every frame while
  fewer hands than ``max_hands`` are tracked, MediaPipe's own way), 2 and 3 (the default);
  streams tracking the default number of hands (with one, the palm detector never runs once
  the hand is tracked).

Each round streams the 640 x 480 tabletop JPEG (one pointing hand) to each server in turn; a busy
loop on the server's core says how much of it the machine took first. Reported per run (each
setting a section of the results file, the other kept): the answered frames per second over the
whole stream and from 1 s on (a one-hand stream's first frame waits for a new MediaPipe
instance), frames dropped, lag p50 / p95.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import load, write_results  # bench/load.py: the server, the stream client, the stalls

Config = dict[str, Any] | None  # the stream's config message, if any
VARIANTS: dict[str, tuple[dict[str, dict[str, str]], dict[str, Config]]] = {
    "backlog": (
        {"newest only (MMITF_STREAM_BACKLOG=1)": {"MMITF_STREAM_BACKLOG": "1"},
         "backlog 3 (the default)": {"MMITF_STREAM_BACKLOG": "3"}},
        {"default hands": None, "max_hands 1": {"max_hands": 1}},
    ),
    "palm_every": (
        {"palm every frame (MMITF_STREAM_PALM_EVERY=1)": {"MMITF_STREAM_PALM_EVERY": "1"},
         "palm every 2nd frame": {"MMITF_STREAM_PALM_EVERY": "2"},
         "palm every 3rd frame (the default)": {"MMITF_STREAM_PALM_EVERY": "3"}},
        {"default hands": None},
    ),
}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--vary", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--out", type=Path, default=load.ROOT / "bench/results/stream_ab.json")
    args = parser.parse_args()
    os.sched_setaffinity(0, {load.CLIENT_CORE})
    for vary in args.vary:
        write_results(args.out, measure(vary, args.rounds, args.seconds), section=vary)


def measure(vary: str, rounds: int, seconds: float) -> dict[str, Any]:
    """One setting's servers, interleaved over ``rounds``: the medians and every run."""
    jpeg, objects = load.frame_640x480()
    values, configs = VARIANTS[vary]
    servers = {name: load.Server({**load.BATCHING_ON, **env}) for name, env in values.items()}
    runs: dict[str, dict[str, list[dict[str, Any]]]] = {
        name: {c: [] for c in configs} for name in values
    }
    stall_runs = []
    try:
        for _ in range(rounds):
            stall_runs.append(load.stalls(load.SERVER_CORE))
            print(f"server core, a busy loop for 3 s: {stall_runs[-1]}", flush=True)
            for name, server in servers.items():
                for config_name, config in configs.items():
                    r = asyncio.run(load.stream(server.port, jpeg, objects, 30, seconds, config))
                    runs[name][config_name].append(r)
                    print(
                        f"{name:46} {config_name:14} {r['answered_fps']:5.1f} fps "
                        f"({r['answered_fps_after_1s']:5.1f} from 1 s), {r['dropped']:3d} dropped, "
                        f"lag p50 {r['lag_p50_ms']} / p95 {r['lag_p95_ms']} ms",
                        flush=True,
                    )
    finally:
        for server in servers.values():
            server.stop()

    def med(rs: list[dict[str, Any]], key: str) -> float:
        return round(statistics.median(r[key] for r in rs), 1)

    print(f"\n{'median over rounds':62} fps   from 1 s   dropped   lag p50   lag p95")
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
                f"{name + ', ' + config_name:62} {row['answered_fps']:4.1f}   "
                f"{row['answered_fps_after_1s']:8.1f}   {row['dropped']:7.0f}   "
                f"{row['lag_p50_ms']:7.1f}   {row['lag_p95_ms']:7.1f}"
            )
    return {
        "rounds": rounds,
        "seconds": seconds,
        "server_core_stalls": stall_runs,
        "median": summary,
        "runs": runs,
    }


if __name__ == "__main__":
    main()

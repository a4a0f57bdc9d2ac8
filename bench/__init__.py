"""mmitf's benchmark suite: ``python -m bench`` lists it, ``python -m bench NAME [args...]`` runs
one (``bench/README.md``). Each benchmark writes its figures to ``bench/results/NAME.json``,
stamped by :func:`write_results` with the command, the date and the machine."""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"


def name() -> str:
    """The benchmark this process runs: from ``python -m bench NAME`` or ``python
    bench/NAME.py``."""
    first = sys.argv[0]
    return first.split()[-1] if first.startswith("python -m bench ") else Path(first).stem


def machine() -> dict[str, Any]:
    """The machine, as the results files and docs/benchmarks.md name it."""
    model = "unknown"
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            model = line.split(":", 1)[1].strip()
            break
    memory_kb = next(
        int(line.split()[1])
        for line in Path("/proc/meminfo").read_text().splitlines()
        if line.startswith("MemTotal:")
    )
    return {"cpus": os.cpu_count(), "model": model, "memory_gb": round(memory_kb / 2**20)}


def stamp() -> dict[str, Any]:
    """The command that made a results file, when (UTC) and on what."""
    return {
        "command": " ".join(["python -m bench", name(), *sys.argv[1:]]),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": machine(),
    }


def write_results(out: Path, data: dict[str, Any], section: str | None = None) -> None:
    """Write ``data`` to ``out``, stamped; with ``section``, as that key of the file, the
    others kept as they were (a benchmark with modes keeps one file)."""
    stamped = stamp() | data
    if section is not None:
        whole = json.loads(out.read_text()) if out.exists() else {}
        whole[section] = stamped
        stamped = whole
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(stamped, indent=1) + "\n")
    print(f"wrote {out}")


def median_s(fn: Callable[[], Any], repeats: int, warmup: int | None = None) -> float:
    """``fn``'s median wall time over ``repeats`` calls, seconds, after ``warmup`` calls (a tenth
    of ``repeats`` unless given): the suite's one timer of a call in process."""
    import statistics

    for _ in range(repeats // 10 if warmup is None else warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)

"""What a benchmark reads of processes and of the machine from ``/proc`` (Linux): CPU time,
memory, the load. A helper of the suite, not a benchmark."""

from __future__ import annotations

import os
import resource
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """The process's CPU time, all its threads, user + system (``/proc/PID/stat``), seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def machine_cpu_s() -> float:
    """The CPU time all programs have used since boot, every core (``/proc/stat``), seconds."""
    values = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    # user nice system idle iowait irq softirq steal guest guest_nice: busy is all but idle,
    # iowait, and guest (already counted in user)
    return (sum(values[:8]) - values[3] - values[4]) / TICK


def memory_mb(pid: int) -> dict[str, float]:
    """RSS (``/proc/PID/status``) and PSS, its shared pages split among the processes that map
    them (``/proc/PID/smaps_rollup``), MB."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            out["rss_mb"] = round(int(line.split()[1]) / 1024, 1)
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
        key = line.split(":", 1)[0]
        if key in ("Pss", "Shared_Clean", "Shared_Dirty"):
            out[f"{key.lower()}_mb"] = round(int(line.split()[1]) / 1024, 1)
    return out


@dataclass
class Window:
    """CPU time over a measured window: each of ``pids``'s, this process's and its finished
    children's (wrk), and the rest of the machine's."""

    pids: list[int]
    wall_s: float = 0.0
    cpu: dict[int, float] = field(default_factory=dict)
    self_s: float = 0.0
    children_s: float = 0.0
    machine_s: float = 0.0

    @property
    def server_s(self) -> float:
        return sum(self.cpu.values())

    def summary(self) -> dict[str, Any]:
        wall = self.wall_s or 1e-9
        return {
            "wall_s": round(self.wall_s, 2),
            "server_cores": round(self.server_s / wall, 2),  # cores' worth the server used
            "per_process_cores": [round(v / wall, 2) for v in self.cpu.values()],
            "client_cores": round((self.self_s + self.children_s) / wall, 2),
            "others_cores": round(
                max(0.0, self.machine_s - self.server_s - self.self_s - self.children_s) / wall, 2
            ),
        }


def _usage() -> tuple[float, float]:
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime, kids.ru_utime + kids.ru_stime


@contextmanager
def window(pids: list[int]) -> Iterator[Window]:
    """Measure the CPU time of ``pids`` (and the load generators', and the machine's) over the
    block."""
    w = Window(pids)
    cpu0 = {p: cpu_s(p) for p in pids}
    self0, kids0 = _usage()
    machine0, t0 = machine_cpu_s(), time.perf_counter()
    yield w
    w.wall_s = time.perf_counter() - t0
    w.machine_s = machine_cpu_s() - machine0
    self1, kids1 = _usage()
    w.self_s, w.children_s = self1 - self0, kids1 - kids0
    w.cpu = {p: cpu_s(p) - cpu0[p] for p in pids}


def load_now() -> dict[str, float]:
    """The load averages, and the share of both cores busy over the last second."""
    one, five, _ = os.getloadavg()
    before, t = machine_cpu_s(), time.perf_counter()
    time.sleep(1.0)
    busy = (machine_cpu_s() - before) / (time.perf_counter() - t) / (os.cpu_count() or 1)
    return {"load1": round(one, 2), "load5": round(five, 2), "busy_share": round(busy, 2)}


def wait_quiet(limit: float = 0.25, patience_s: float = 120.0) -> dict[str, float]:
    """Wait (up to ``patience_s``) until the machine's cores are less than ``limit`` busy (a CI
    run shares them now and then); the load found."""
    deadline = time.monotonic() + patience_s
    while True:
        now = load_now()
        if now["busy_share"] < limit or time.monotonic() > deadline:
            return now
        print(f"  the machine is busy ({now}); waiting", flush=True)
        time.sleep(5)


def cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown"

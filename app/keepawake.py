"""Keep the service's cores from halting in the short gaps between a busy client's requests.

Opt-in (``MMITF_IDLE_SPIN_MS``, default 0: off), for a machine that runs the service alone and
needs its latency more than its power: a core that halts, even for a millisecond, runs the next
request slower, the more so on a VM (gain and cost: ``docs/operations.md``). ONNX Runtime's and
XNNPACK's thread pools spin for a while after their work for the same reason; this does it for
the whole service.

When the service goes idle (no request in flight, or a stream has sent its answer) and its last
idle gap was shorter than ``MMITF_IDLE_SPIN_MS`` (its client comes back that quickly), a process
per CPU the service may run on spins for that long at ``SCHED_IDLE``, the lowest priority there
is; the next request or stream message closes the window again (:meth:`KeepAwake.busy`,
:meth:`KeepAwake.idle`). Any thread that wakes on that CPU, the service's or another program's,
takes it over at once, so the spinner only ever has time nobody else wants. Once the window has
closed it blocks until the service goes idle again: a service under load, an idle one, or one
asked less often than the window costs nothing. The cost is power, and the gaps of a client that
comes back quickly show as busy CPU (``top`` counts them).

Linux only (``SCHED_IDLE``, ``memfd_create``); elsewhere, with more than :data:`MAX_CPUS` CPUs
to spin on (pin the service with ``taskset`` or a cpuset), or under a cgroup's cap on CPU time
(a Kubernetes CPU limit, ``docker run --cpus``: a spinner's time counts against the cap, and
spending it would get the service throttled; :func:`cpu_quota`), it is off and says so in the
log and in ``GET /info``. Each spinner is ``python -m app.keepawake``: it reads one shared
``time.monotonic()``, the window's end, and blocks on a pipe once that has passed; it exits when
the service closes the pipe, or dies.
"""

from __future__ import annotations

import logging
import math
import mmap
import os
import struct
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("mmitf")
MAX_CPUS = 8  # more CPUs than this to spin on: pin the service instead
_UNTIL = struct.Struct("d")  # the window's end, time.monotonic()


@dataclass(frozen=True)
class _Spinner:
    cpu: int
    proc: subprocess.Popen[bytes]
    wake: int  # its pipe, the service's end


class KeepAwake:
    """The service's side: :meth:`busy` when work comes, :meth:`idle` when it ends, which may
    open the window that the spinners, one per CPU of ``cpus``, fill. Call both from one thread
    (the event loop)."""

    def __init__(self, window_ms: float, cpus: set[int] | None = None) -> None:
        self.window = window_ms / 1e3
        if cpus is None:  # macOS has no affinity to read, nor SCHED_IDLE (start says so)
            cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set()
        self.cpus = sorted(cpus)
        self.spinners: list[_Spinner] = []
        self._mem: mmap.mmap | None = None
        self._until = 0.0  # the window's end, as last written
        self.in_flight = 0  # requests between their busy() and idle()
        self._idle_since: float | None = None  # when the service last went idle
        self._gap = math.inf  # how long it then stayed idle
        self.why_off: str | None = None

    @property
    def running(self) -> bool:
        return bool(self.spinners)

    @property
    def procs(self) -> list[subprocess.Popen[bytes]]:
        return [sp.proc for sp in self.spinners]

    @property
    def spinning_cpus(self) -> list[int]:
        """The CPUs with a spinner (one whose spinner was killed has none)."""
        return [sp.cpu for sp in self.spinners]

    def start(self) -> None:
        if self.window <= 0:
            self.why_off = "off by default; MMITF_IDLE_SPIN_MS=40 turns it on"
        elif not (hasattr(os, "SCHED_IDLE") and hasattr(os, "memfd_create")):
            self.why_off = "it needs Linux (SCHED_IDLE)"
        elif len(self.cpus) > MAX_CPUS:
            self.why_off = (
                f"the service may run on {len(self.cpus)} CPUs, more than {MAX_CPUS} to spin on; "
                "pin it to its cores (taskset, a cpuset) to have it"
            )
        elif (quota := cpu_quota()) is not None:
            self.why_off = (
                f"its cgroup caps its CPU time ({quota}): a spinner's time counts against that "
                "cap, and spending it would get the service throttled"
            )
        if self.why_off is not None:
            log.info("idle spinning is off: %s", self.why_off)
            return
        try:
            self._spawn()
        except OSError as exc:  # no memory or processes left, say: the service runs without
            self.why_off = f"its processes could not start ({exc})"
            log.warning("idle spinning is off: %s", self.why_off)
            return
        log.info(
            "idle spinning on CPU %s, for %.0f ms after work while clients come back within that",
            ", ".join(map(str, self.cpus)),
            self.window * 1e3,
        )

    def _spawn(self) -> None:
        fd = os.memfd_create("mmitf-keepawake")
        try:
            os.ftruncate(fd, _UNTIL.size)
            self._mem = mmap.mmap(fd, _UNTIL.size)
            for cpu in self.cpus:
                read_end, write_end = os.pipe()
                try:
                    proc = subprocess.Popen(
                        [sys.executable, "-m", "app.keepawake", str(cpu), str(fd), str(read_end)],
                        pass_fds=(fd, read_end),
                        stdin=subprocess.DEVNULL,
                    )
                except BaseException:
                    os.close(write_end)
                    raise
                finally:
                    os.close(read_end)
                os.set_blocking(write_end, False)
                self.spinners.append(_Spinner(cpu, proc, write_end))
        except BaseException:
            self.close()
            raise
        finally:
            os.close(fd)

    def busy(self, counted: bool = True) -> None:
        """Work has come (a request, ``counted`` until its :meth:`idle`; or a stream's message):
        the window closes, so that a spinner does not run in the moments the service waits
        inside its work (a busy service's micro-idles: a first version that spun in those, never
        committed, lost keypoints throughput at 32 clients), and the gap since the service went
        idle ends."""
        now = time.monotonic()
        if self._idle_since is not None:
            self._gap, self._idle_since = now - self._idle_since, None
        self.in_flight += counted
        if self._until > now:
            self._write(0.0, now)

    def idle(self, counted: bool = True) -> None:
        """Work has ended (``counted``: a request's, begun with :meth:`busy`). When nothing else
        is in flight, the service is idle: if its last idle gap was shorter than ``window``
        (its client comes back that quickly), keep its CPUs awake for ``window``; one that
        comes back later would find them halted anyway."""
        self.in_flight -= counted
        if self.in_flight > 0:
            return
        now = time.monotonic()
        self._idle_since = now
        if self._gap < self.window:
            self._write(now + self.window, now)

    def _write(self, until: float, now: float) -> None:
        mem = self._mem
        if mem is None:
            return
        _UNTIL.pack_into(mem, 0, until)
        if until > now and self._until <= now:  # it had closed: the spinners block on their pipes
            gone = []
            for sp in self.spinners:
                try:
                    os.write(sp.wake, b"\0")
                except BlockingIOError:  # a wake-up is already waiting
                    pass
                except OSError:  # its spinner was killed: the service goes on without it
                    gone.append(sp)
            if gone:
                self._forget(gone)
        self._until = until

    def _forget(self, gone: list[_Spinner]) -> None:
        for sp in gone:
            os.close(sp.wake)
            sp.proc.poll()  # reaped
            self.spinners.remove(sp)
            log.warning(
                "the idle spinner on CPU %d has gone (exit code %s); %d left",
                sp.cpu,
                sp.proc.returncode,
                len(self.spinners),
            )

    def close(self) -> None:
        """Stop the spinners: their pipes close (a blocked one exits at once, a spinning one
        when the window ends), and one still there after 2 s is killed."""
        spinners, self.spinners = self.spinners, []
        for sp in spinners:
            os.close(sp.wake)
        if self._mem is not None:
            _UNTIL.pack_into(self._mem, 0, 0.0)  # the window ends now
        for sp in spinners:
            try:
                sp.proc.wait(2.0)
            except subprocess.TimeoutExpired:
                sp.proc.kill()
                sp.proc.wait()
        if self._mem is not None:
            self._mem.close()
            self._mem = None


def cpu_quota(proc: Path = Path("/proc/self"), root: Path = Path("/")) -> str | None:
    """The CPU-time cap (CFS bandwidth) on this process's cgroup or one above it, as its file
    says it (``cpu.max 200000 100000``: two CPUs' worth), or ``None`` without one: a Kubernetes
    CPU limit, ``docker run --cpus``, systemd's ``CPUQuota``. cgroup v2 and v1 (``cpu``
    controller). ``root`` is where the mount points lie (tests)."""
    try:
        cgroups = (proc / "cgroup").read_text().splitlines()
        mounts = (proc / "mountinfo").read_text().splitlines()
    except OSError:
        return None
    paths: dict[str, str] = {}  # "v2", or "v1": the cgroup's path in that hierarchy
    for line in cgroups:
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        _, controllers, path = parts
        if controllers == "":
            paths.setdefault("v2", path)
        elif "cpu" in controllers.split(","):
            paths["v1"] = path
    for line in mounts:
        fields = line.split()
        after = line.split(" - ", 1)[1].split() if " - " in line else []
        if len(fields) < 5 or not after:
            continue
        kind, options = after[0], (after[2] if len(after) > 2 else "")
        if kind == "cgroup2":
            version, name = "v2", "cpu.max"
        elif kind == "cgroup" and "cpu" in options.split(","):
            version, name = "v1", "cpu.cfs_quota_us"
        else:
            continue
        if version not in paths:
            continue
        mount_root, mount_point = fields[3], root / fields[4].lstrip("/")
        here = Path(paths[version])
        try:  # the cgroup's folder under this mount (a container sees its own as the root)
            folder = mount_point / here.relative_to(mount_root)
        except ValueError:
            folder = mount_point
        while True:
            try:
                value = (folder / name).read_text().split()
            except OSError:
                value = []
            if value and value[0] not in ("max", "-1"):
                return f"{name} {' '.join(value)}"
            if folder == mount_point or folder.parent == folder:
                break
            folder = folder.parent
    return None


def spin(cpu: int, mem_fd: int, wake_fd: int) -> None:
    """A spinner's life: on ``cpu``, at ``SCHED_IDLE``, spin while the window is open, block on
    ``wake_fd`` while it is closed; return when the service closes its end of the pipe."""
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    mem = mmap.mmap(mem_fd, _UNTIL.size, access=mmap.ACCESS_READ)
    os.close(mem_fd)
    until, clock = _UNTIL.unpack_from, time.monotonic
    while True:
        if clock() < until(mem)[0]:
            continue
        if not os.read(wake_fd, 4096):  # the service closed the pipe, or died (EOF)
            return


if __name__ == "__main__":
    try:
        spin(*map(int, sys.argv[1:4]))
    except KeyboardInterrupt:  # a Ctrl-C meant for the service reaches its whole group
        pass
    except OSError as exc:  # a sandbox that refuses SCHED_IDLE or the affinity, say
        print(f"mmitf: no idle spinning on CPU {sys.argv[1]}: {exc}", file=sys.stderr)
        sys.exit(1)

"""The idle spinners (app/keepawake.py): when they spin, that they yield, that they end."""

from __future__ import annotations

import logging
import mmap
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app import keepawake
from app.keepawake import MAX_CPUS, KeepAwake, _Spinner
from app.main import create_app
from app.settings import Settings

from .conftest import ROOT

pytestmark = pytest.mark.skipif(
    not hasattr(os, "SCHED_IDLE"), reason="idle spinning needs Linux's SCHED_IDLE"
)
CPU = min(os.sched_getaffinity(0))
# where the service itself would spin (no CPU cap on this machine's cgroup, few enough CPUs)
SPINS = keepawake.cpu_quota() is None and len(os.sched_getaffinity(0)) <= MAX_CPUS
needs_spinning = pytest.mark.skipif(
    not SPINS, reason="this machine's cgroup caps CPU time, or it has too many CPUs to spin on"
)


def proc_state(pid: int) -> tuple[str, int]:
    """(state letter, CPU ticks used) of a process, from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(") ", 1)[1].split()
    return fields[0], int(fields[11]) + int(fields[12])


def alive(pid: int) -> bool:
    try:
        return proc_state(pid)[0] != "Z"
    except FileNotFoundError:
        return False


def eventually(check: Callable[[], bool], what: str, timeout: float = 20.0) -> None:
    end = time.monotonic() + timeout
    while not check():
        if time.monotonic() > end:
            raise AssertionError(f"not within {timeout} s: {what}")
        time.sleep(0.01)


@pytest.fixture
def spinner() -> Iterator[KeepAwake]:
    if keepawake.cpu_quota() is not None:
        pytest.skip("this machine's cgroup caps CPU time: the spinners stay off")
    spin = KeepAwake(300.0, {CPU})
    spin.start()
    assert spin.running, spin.why_off
    yield spin
    spin.close()


def test_a_spinner_runs_at_idle_priority_on_its_cpu_and_blocks_while_nothing_happens(
    spinner: KeepAwake,
) -> None:
    (proc,) = spinner.procs
    eventually(lambda: os.sched_getscheduler(proc.pid) == os.SCHED_IDLE, "SCHED_IDLE")
    assert os.sched_getaffinity(proc.pid) == {CPU}
    eventually(lambda: proc_state(proc.pid)[0] == "S", "blocked on its pipe")
    ticks = proc_state(proc.pid)[1]
    time.sleep(0.5)  # no touch: it stays blocked and uses no CPU
    assert proc_state(proc.pid) == ("S", ticks)


def test_it_spins_while_a_client_comes_back_quickly_and_stops_when_the_window_ends(
    spinner: KeepAwake,
) -> None:
    (proc,) = spinner.procs
    eventually(lambda: proc_state(proc.pid)[0] == "S", "blocked on its pipe")
    spinner.busy()  # the first request: no idle gap before it was measured
    spinner.idle()
    assert proc_state(proc.pid)[0] == "S"
    ticks = proc_state(proc.pid)[1]

    def spinning() -> bool:
        spinner.busy()  # the next request, at once
        spinner.idle()
        return proc_state(proc.pid)[1] > ticks + 5

    eventually(spinning, "the spinner used CPU while the window was open")
    eventually(lambda: proc_state(proc.pid)[0] == "S", "blocked again once the window ended")
    used = proc_state(proc.pid)[1]
    time.sleep(0.5)
    assert proc_state(proc.pid)[1] == used


def fake_spinner(window_ms: float) -> tuple[KeepAwake, int]:
    """A KeepAwake whose window and wake-up pipe the test reads instead of a spinner."""
    spin = KeepAwake(window_ms, {CPU})
    spin._mem = mmap.mmap(-1, 8)
    read_end, write_end = os.pipe()
    os.set_blocking(read_end, False)
    spin.spinners = [_Spinner(CPU, subprocess.Popen(["true"]), write_end)]
    return spin, read_end


def woken(read_end: int) -> int:
    try:
        return len(os.read(read_end, 64))
    except BlockingIOError:
        return 0


def window_end(spin: KeepAwake) -> float:
    assert spin._mem is not None
    return float(keepawake._UNTIL.unpack_from(spin._mem)[0])


def test_only_idle_gaps_shorter_than_the_window_open_it_and_work_closes_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    now = [1000.0]
    monkeypatch.setattr(keepawake.time, "monotonic", lambda: now[0])
    spin, read_end = fake_spinner(40.0)

    def at(t: float, event: Callable[[], None]) -> None:
        now[0] = 1000.0 + t
        event()

    try:
        # a client that asks every 100 ms for a 25 ms answer: idle gaps of 75 ms
        for t in (0.0, 0.1):
            at(t, spin.busy)
            at(t + 0.025, spin.idle)
        assert window_end(spin) == 0.0 and woken(read_end) == 0
        # one that sends its next request 1 ms after each answer
        at(0.126, spin.busy)
        at(0.151, spin.idle)
        assert window_end(spin) == pytest.approx(1000.191) and woken(read_end) == 1
        at(0.152, spin.busy)  # work closes the window: no spinning inside it
        assert window_end(spin) == 0.0
        at(0.177, spin.idle)
        assert window_end(spin) == pytest.approx(1000.217) and woken(read_end) == 1
        # two requests at once: idle only when both have ended
        at(0.200, spin.busy)
        at(0.210, spin.busy)
        at(0.220, spin.idle)
        assert window_end(spin) == 0.0 and spin.in_flight == 1
        at(0.230, spin.idle)
        assert window_end(spin) == pytest.approx(1000.270) and woken(read_end) == 1
        # a stream's messages (not counted): its frame closes the window, its answer opens it
        at(0.240, lambda: spin.busy(False))
        assert window_end(spin) == 0.0 and spin.in_flight == 0
        at(0.260, lambda: spin.idle(False))
        assert window_end(spin) == pytest.approx(1000.300) and woken(read_end) == 1
        # 240 ms without work: the next answer opens no window (the last one ended at 0.300)
        at(0.500, spin.busy)
        at(0.520, spin.idle)
        assert window_end(spin) < now[0] and woken(read_end) == 0
    finally:
        spin.close()
        os.close(read_end)


def test_it_is_off_with_a_clear_reason_when_it_cannot_or_should_not_spin() -> None:
    off = KeepAwake(0.0)
    off.start()
    assert not off.running and off.why_off == OFF_BY_DEFAULT
    many = KeepAwake(40.0, set(range(MAX_CPUS + 1)))
    many.start()
    assert not many.running and many.why_off is not None and "pin it" in many.why_off
    off.busy()  # no window, no spinner: nothing happens
    off.idle()
    off.close()


def test_a_killed_spinner_is_forgotten_and_the_service_goes_on(spinner: KeepAwake) -> None:
    (proc,) = spinner.procs
    eventually(lambda: proc_state(proc.pid)[0] == "S", "blocked on its pipe")
    proc.kill()
    proc.wait()
    for _ in range(3):  # the window opens: the wake-up finds the pipe broken (EPIPE)
        spinner.busy()
        spinner.idle()
    assert not spinner.running and spinner.spinning_cpus == []


@needs_spinning
def test_the_spinners_end_when_the_service_is_killed() -> None:
    parent = subprocess.Popen(
        [sys.executable, "-c",
         "import os, sys, time\n"
         "from app.keepawake import KeepAwake\n"
         f"spin = KeepAwake(300.0, {{{CPU}}})\n"
         "spin.start()\n"
         "print(*(p.pid for p in spin.procs), flush=True)\n"
         "for _ in range(2): spin.busy(); spin.idle()\n"
         "time.sleep(60)\n"],
        cwd=ROOT, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert parent.stdout is not None
    with parent.stdout:
        pids = [int(p) for p in parent.stdout.readline().split()]
    assert pids and all(alive(p) for p in pids)
    parent.send_signal(signal.SIGKILL)  # no close(): the pipes close with the process
    parent.wait()
    eventually(lambda: not any(alive(p) for p in pids), "the spinners exited")


@needs_spinning
def test_the_service_starts_its_spinners_reports_them_and_stops_them() -> None:
    weights = ROOT / "weights"
    app = create_app(Settings(weights_dir=weights, idle_spin_ms=40.0))
    with TestClient(app) as client:
        info = client.get("/info").json()["idle_spin"]
        state = app.state.service
        assert info == {"window_ms": 40.0, "cpus": sorted(os.sched_getaffinity(0)), "off": None}
        pids = [p.pid for p in state.keep_awake.procs]
        assert pids and all(alive(p) for p in pids)
        for _ in range(3):  # requests one after another open its window
            assert client.get("/healthz").status_code == 200
        assert state.keep_awake.in_flight == 0
        assert state.keep_awake._until > time.monotonic() - 0.04
    assert not any(alive(p) for p in pids)
    with TestClient(create_app(Settings(weights_dir=weights, idle_spin_ms=0))) as client:
        info = client.get("/info").json()["idle_spin"]
        assert info == {"window_ms": 0.0, "cpus": [], "off": OFF_BY_DEFAULT}


OFF_BY_DEFAULT = "off by default; MMITF_IDLE_SPIN_MS=40 turns it on"


def test_idle_spinning_is_off_unless_asked_for(caplog) -> None:  # type: ignore[no-untyped-def]
    """A service started with no setting spins nowhere, and says so in the log and in /info."""
    assert Settings.model_fields["idle_spin_ms"].default == 0
    app = create_app(Settings(weights_dir=ROOT / "weights"))
    with caplog.at_level(logging.INFO, logger="mmitf"), TestClient(app) as client:
        info = client.get("/info").json()["idle_spin"]
        assert info == {"window_ms": 0.0, "cpus": [], "off": OFF_BY_DEFAULT}
        assert app.state.service.keep_awake.procs == []
    assert any(f"idle spinning is off: {OFF_BY_DEFAULT}" in r.getMessage() for r in caplog.records)


def cgroup_tree(tmp: Path, cgroup: str, mount: str, files: dict[str, str]) -> Path:
    """A /proc/self and a /sys of one cgroup hierarchy, as cpu_quota reads them."""
    proc = tmp / "proc"
    proc.mkdir()
    (proc / "cgroup").write_text(cgroup + "\n")
    (proc / "mountinfo").write_text(
        "22 1 0:21 / /proc rw,nosuid - proc proc rw\n" + mount + "\n"
    )  # fmt: skip
    for name, text in files.items():
        path = tmp / "root" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")
    return proc


@pytest.mark.parametrize(
    ("cgroup", "mount", "files", "found"),
    [
        # a container on cgroup v2 (`docker run --cpus 2`): its own cgroup is the mount's root
        ("0::/", "30 23 0:26 / /sys/fs/cgroup rw shared:4 - cgroup2 cgroup2 rw",
         {"sys/fs/cgroup/cpu.max": "200000 100000"}, "cpu.max 200000 100000"),
        ("0::/", "30 23 0:26 / /sys/fs/cgroup rw - cgroup2 cgroup2 rw",
         {"sys/fs/cgroup/cpu.max": "max 100000"}, None),
        # a pod's limit on the cgroup above the container's
        ("0::/kubepods/pod1/c1", "30 23 0:26 / /sys/fs/cgroup rw - cgroup2 cgroup2 rw",
         {"sys/fs/cgroup/kubepods/pod1/cpu.max": "50000 100000",
          "sys/fs/cgroup/kubepods/pod1/c1/cpu.max": "max 100000"}, "cpu.max 50000 100000"),
        # cgroup v1 without a cgroup namespace: the mount's root is the container's cgroup
        ("4:cpu,cpuacct:/docker/abc\n0::/",
         "33 32 0:30 /docker/abc /sys/fs/cgroup/cpu,cpuacct rw - cgroup cgroup rw,cpu,cpuacct",
         {"sys/fs/cgroup/cpu,cpuacct/cpu.cfs_quota_us": "150000"}, "cpu.cfs_quota_us 150000"),
        ("1:cpu:/\n0::/", "33 32 0:30 / /sys/fs/cgroup/cpu rw - cgroup cgroup rw,cpu",
         {"sys/fs/cgroup/cpu/cpu.cfs_quota_us": "-1"}, None),
        ("0::/", "30 23 0:26 / /sys/fs/cgroup rw - cgroup2 cgroup2 rw", {}, None),  # no file
        ("garbage\n0::/", "garbage -\n30 23 0:26 / /sys/fs/cgroup rw - cgroup2 cgroup2 rw",
         {"sys/fs/cgroup/cpu.max": "100000 100000"}, "cpu.max 100000 100000"),  # odd lines
    ],
)  # fmt: skip
def test_a_cgroup_cpu_cap_is_found(
    tmp_path: Path, cgroup: str, mount: str, files: dict[str, str], found: str | None
) -> None:
    proc = cgroup_tree(tmp_path, cgroup, mount, files)
    assert keepawake.cpu_quota(proc, tmp_path / "root") == found


def test_under_a_cpu_cap_it_is_off(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(keepawake, "cpu_quota", lambda: "cpu.max 100000 100000")
    spin = KeepAwake(40.0, {CPU})
    spin.start()
    assert not spin.running and spin.why_off is not None and "throttled" in spin.why_off

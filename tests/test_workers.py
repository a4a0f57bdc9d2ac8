"""`mmitf serve --workers N`: each worker listens on a socket of its own (SO_REUSEPORT), so that
the kernel spreads connections over them (app/server.py; measured in bench/workers.py)."""

from __future__ import annotations

import os
import pickle
import signal
import socket
import sys
import time
from pathlib import Path

import httpx
import pytest

from app.server import WorkerSocket, reuse_port_socket
from bench.workers import children, connections

from .test_serve import running_service

linux_only = pytest.mark.skipif(sys.platform != "linux", reason="SO_REUSEPORT spreads on Linux")


def _listening(pid: int, port: int) -> set[int]:
    """The inodes of the TCP sockets listening on ``port`` that ``pid`` holds."""
    inodes = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        f = line.split()
        if f[3] == "0A" and int(f[1].split(":")[1], 16) == port:  # 0A: LISTEN
            inodes.add(int(f[9]))
    held = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = str(fd.readlink())
        except OSError:
            continue
        if target.startswith("socket:[") and int(target[8:-1]) in inodes:
            held.add(int(target[8:-1]))
    return held


def _workers(supervisor: int, count: int, timeout: float = 60.0) -> list[int]:
    deadline = time.monotonic() + timeout
    while True:
        pids = [pid for pid, cmd in children(supervisor) if "spawn_main" in cmd]
        if len(pids) == count or time.monotonic() > deadline:
            return pids
        time.sleep(0.1)


@linux_only
def test_a_worker_socket_unpickles_as_a_socket_of_its_own() -> None:
    """What the supervisor hands each worker becomes, in each, a new socket on the held
    address, with SO_REUSEPORT; both listen, and a connection reaches one of them."""
    with reuse_port_socket(socket.AF_INET, "127.0.0.1", 0) as held:
        port = held.getsockname()[1]
        stand_in = WorkerSocket(socket.AF_INET, "127.0.0.1", port)
        a, b = (pickle.loads(pickle.dumps(stand_in)) for _ in range(2))
        with a, b:
            assert isinstance(a, socket.socket) and a.fileno() != b.fileno()
            for s in (a, b):
                assert s.getsockname() == ("127.0.0.1", port)
                assert s.getsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT) == 1
                s.listen(8)
                s.settimeout(5)
            with socket.create_connection(("127.0.0.1", port), timeout=5):
                # held never listens: the connection is in a's or b's queue
                got = []
                for s in (a, b):
                    s.setblocking(False)
                    try:
                        conn, _ = s.accept()
                    except BlockingIOError:
                        continue
                    conn.close()
                    got.append(s)
                assert len(got) == 1


@linux_only
@pytest.mark.slow
def test_workers_listen_apart_spread_connections_and_survive_a_worker_killed(
    tmp_path: Path,
) -> None:
    """Two workers: each listens on its own socket (uvicorn's supervisor would share one,
    whose connections mostly went to one worker), connections opened one at a time land on
    both, and once a worker is killed and replaced every new connection is answered (none
    waits on a socket nobody accepts from)."""
    with running_service(tmp_path, MMITF_WORKERS="2", MMITF_LOG_LEVEL="warning") as (proc, port):
        workers = _workers(proc.pid, 2)
        assert len(workers) == 2, children(proc.pid)
        deadline = time.monotonic() + 60  # both loaded: the first answer came from one only
        while not all(_listening(w, port) for w in workers):
            assert time.monotonic() < deadline, "a worker never listened"
            time.sleep(0.2)
        listening = [_listening(w, port) for w in workers]
        assert all(len(s) == 1 for s in listening) and listening[0] != listening[1]
        assert not _listening(proc.pid, port)  # the supervisor's holds the port, never listens

        opened = []
        try:
            for _ in range(32):  # apart, as robots connect: each to an idle service
                s = socket.create_connection(("127.0.0.1", port), timeout=10)
                s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
                assert b" 200 " in s.recv(4096)
                opened.append(s)
                time.sleep(0.02)
            held = connections(workers, port)
            # the kernel's hash: binomial(32, 1/2), at most 5 on a side once in ~8,000 runs
            assert sum(len(v) for v in held.values()) == 32
            assert all(len(v) >= 6 for v in held.values()), held
        finally:
            for s in opened:
                s.close()

        os.kill(workers[0], signal.SIGKILL)
        deadline = time.monotonic() + 90
        while True:  # the supervisor starts another, which listens once it is ready
            now = _workers(proc.pid, 2, timeout=1)
            fresh = [w for w in now if w not in workers]
            if fresh and _listening(fresh[0], port):
                break
            assert time.monotonic() < deadline, "the killed worker was not replaced"
            time.sleep(0.2)
        for _ in range(16):
            answer = httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=5)
            assert answer.status_code == 200

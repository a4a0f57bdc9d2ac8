"""Running the app under uvicorn, with a drain on SIGTERM.

On the first SIGTERM (or SIGINT) the service turns not-ready and refuses new work with 503 while
the listener stays open, so clients get an answer instead of a refused connection; every response
then carries ``Connection: close``. Once the queues are empty and the HTTP connections have closed
(or ``drain_s`` has passed) uvicorn stops as usual, finishing the requests in flight, and the
lifespan's shutdown closes streams and stops the queues. A second signal exits at
once.

With ``--workers`` above 1 uvicorn's supervisor runs the workers. On Linux each worker listens on
a socket of its own, bound to the same address with ``SO_REUSEPORT``, so that the kernel spreads
new connections over the workers; uvicorn's own way, one socket shared by all, gives each
connection to whichever worker wakes first, and that is mostly the same one (``bench/workers.py``
saw 7 of 8 streams, and 7 of 8 HTTP connections, go to one of two workers).
"""

from __future__ import annotations

import asyncio
import copy
import logging
import os
import signal
import socket
import sys
import time
from dataclasses import dataclass
from types import FrameType
from typing import Any

import uvicorn

from app.settings import Settings
from app.state import ServiceState


class DrainingServer(uvicorn.Server):
    def __init__(self, config: uvicorn.Config, state: ServiceState) -> None:
        super().__init__(config)
        self.state = state
        self._draining = False

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        if self._draining or not self.state.ready:
            super().handle_exit(sig, frame)
            return
        self._draining = True
        self.state.draining = True
        self.state.ready = False
        loop = asyncio.get_event_loop()
        loop.call_soon_threadsafe(lambda: loop.create_task(self._drain(sig, frame)))

    def _drained(self) -> bool:
        """The queues are empty and no HTTP connection is open (websockets are closed later by the
        lifespan's shutdown). While draining every response says ``Connection: close``, so a
        connection closes after its next answer; an idle one closes at uvicorn's keep-alive
        timeout."""
        predictor = self.state.predictor
        if predictor is not None and any(q.queued_units or q.busy for q in predictor.all_queues()):
            return False
        return not any(
            "websockets" not in type(c).__module__ for c in self.server_state.connections
        )

    async def _drain(self, sig: int, frame: FrameType | None) -> None:
        until = time.monotonic() + self.state.settings.drain_s
        while time.monotonic() < until and not self._drained():
            await asyncio.sleep(0.02)
        # stop accepting, then give the connections already accepted their last answers (each
        # says Connection: close) before uvicorn's shutdown closes whatever is left: a request
        # already read or in flight is answered, not reset
        for server in self.servers:
            server.close()
        until = min(until, time.monotonic() + 0.2) + 1.0
        while time.monotonic() < until and not self._drained():
            await asyncio.sleep(0.02)
        # streams get 1001 (going away) here: uvicorn's own shutdown, before the lifespan's,
        # would close them with 1012 (service restart)
        await self.state.close_streams()
        # stop as asked, without uvicorn re-raising the signal afterwards: a drained service
        # exits 0
        self.should_exit = True


def ws_max_size(settings: Settings) -> int:
    """The largest websocket message uvicorn takes: one over ``max_body_bytes`` is answered with
    an error and the stream goes on (``app.http.stream``); one over twice that, or over
    uvicorn's own 16 MiB, whichever is more, closes the connection with 1009 (too big)."""
    return max(16 * 1024 * 1024, 2 * settings.max_body_bytes)


def log_config(settings: Settings) -> dict[str, Any]:
    """uvicorn's logging, with the service's own logger (``mmitf``: start-up, idle spinning,
    the detector, failed batches) on its handler at ``MMITF_LOG_LEVEL`` (without one, Python
    drops its info lines); every line carries the running request's id, and
    ``MMITF_LOG_FORMAT=json`` makes each line one JSON object (``app/logs.py``)."""
    from app.logs import ACCESS_FORMAT, TEXT_FORMAT

    config = copy.deepcopy(uvicorn.config.LOGGING_CONFIG)
    level = uvicorn.config.LOG_LEVELS.get(settings.log_level.lower(), logging.INFO)
    config["loggers"]["mmitf"] = {"handlers": ["default"], "level": level, "propagate": False}
    config["filters"] = {"request_id": {"()": "app.logs.RequestIdFilter"}}
    for handler in config["handlers"].values():
        handler["filters"] = ["request_id"]
    if settings.log_format == "json":
        config["formatters"] = {"json": {"()": "app.logs.JsonFormatter"}}
        for handler in config["handlers"].values():
            handler["formatter"] = "json"
    else:
        config["formatters"]["default"]["fmt"] = TEXT_FORMAT
        config["formatters"]["access"]["fmt"] = ACCESS_FORMAT
    return config


_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(sig: int = signal.SIGTERM) -> None:
    """Have the kernel send this process ``sig`` when its parent dies (Linux): a worker whose
    supervisor is killed outright (SIGKILL: it cannot stop its workers) then drains and exits
    instead of serving on as an orphan. Elsewhere a no-op."""
    import ctypes
    import ctypes.util

    parent = os.getppid()
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, sig, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # it died before the request took hold
        os.kill(os.getpid(), sig)


def worker_app() -> Any:
    """The app of one of uvicorn's worker processes (``--workers`` above 1), bound to the life of
    its supervisor."""
    from app.main import create_app

    die_with_parent()
    return create_app()


def reuse_port_socket(family: int, host: str, port: int) -> socket.socket:
    """A TCP socket bound to ``host:port`` with ``SO_REUSEPORT``: several such sockets of one
    user share the address, and the kernel hands each new connection to one of those that listen
    (by a hash of the connection's addresses)."""
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.bind((host, port))
    except BaseException:
        sock.close()
        raise
    return sock


@dataclass(frozen=True)
class WorkerSocket:
    """Stands for the listening socket in what uvicorn's supervisor hands each worker it starts
    (or restarts): pickled into the worker (multiprocessing's spawn), it becomes a socket of that
    worker's own (:func:`reuse_port_socket`), which closes when the worker exits."""

    family: int
    host: str
    port: int

    def __reduce__(self) -> tuple[Any, tuple[int, str, int]]:
        return reuse_port_socket, (self.family, self.host, self.port)


def supervise(config: uvicorn.Config) -> None:
    """What ``uvicorn.run`` does with workers, each worker with a socket of its own (see the
    module). The supervisor holds the address with one more such socket that never listens (the
    kernel hands connections only to listening ones): a port in use fails here, at once, and a
    port 0 becomes one port for every worker."""
    from uvicorn.config import STARTUP_FAILURE
    from uvicorn.supervisors import Multiprocess

    log = logging.getLogger("uvicorn.error")
    family = socket.AF_INET6 if ":" in config.host else socket.AF_INET
    try:
        held = reuse_port_socket(family, config.host, config.port)
    except OSError as exc:
        log.error(exc)
        sys.exit(STARTUP_FAILURE)
    with held:
        port = held.getsockname()[1]
        os.environ["MMITF_PORT"] = str(port)
        log.info("Uvicorn running on http://%s:%d (Press CTRL+C to quit)", config.host, port)
        sockets: list[Any] = [WorkerSocket(family, config.host, port)]
        Multiprocess(config, sockets=sockets).run()


def serve(settings: Settings) -> None:
    from app.shed import SheddingProtocol

    if settings.workers > 1:
        # each worker process builds its own app from the MMITF_* environment
        for key, value in {"HOST": settings.host, "PORT": settings.port}.items():
            os.environ[f"MMITF_{key}"] = str(value)
        options: dict[str, Any] = dict(
            factory=True, host=settings.host, port=settings.port,
            http=SheddingProtocol,
            workers=settings.workers, log_level=settings.log_level, log_config=log_config(settings),
            timeout_graceful_shutdown=int(settings.drain_s) + 5, ws_max_size=ws_max_size(settings),
            ws_ping_interval=settings.stream_ping_s, ws_ping_timeout=settings.stream_ping_s,
        )  # fmt: skip
        if sys.platform == "linux" and hasattr(socket, "SO_REUSEPORT"):
            supervise(uvicorn.Config("app.server:worker_app", **options))
        else:  # elsewhere SO_REUSEPORT does not spread connections: uvicorn's one shared socket
            uvicorn.run("app.server:worker_app", **options)
        return
    from app.main import create_app

    app = create_app(settings)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        log_config=log_config(settings),
        lifespan="on",
        http=SheddingProtocol,  # POST /predict refused from its head (app/shed.py)
        timeout_graceful_shutdown=int(settings.drain_s) + 5,
        ws_max_size=ws_max_size(settings),
        ws_ping_interval=settings.stream_ping_s,
        ws_ping_timeout=settings.stream_ping_s,
    )
    DrainingServer(config, app.state.service).run()

"""Running the app under uvicorn, with a drain on SIGTERM.

On the first SIGTERM (or SIGINT) the service turns not-ready and refuses new work with 503 while
the listener stays open, so clients get an answer instead of a refused connection; every response
then carries ``Connection: close``. The streams end at once, each after the frame it serves (a
websocket with 1001, going away; a gRPC stream with ``UNAVAILABLE``), so their clients reconnect
to a pod that is not going away instead of having their frames refused. Once the queues are
empty and no HTTP request is in flight (or ``drain_s`` has passed) uvicorn stops as usual: it
stops listening, closes the idle connections, finishes the requests in flight within its
graceful timeout, and the lifespan's shutdown stops the queues. A second signal exits at once.

One process serves; a deployment scales by running more of them (pods, ``deploy/``). What
uvicorn offers for the connections is used as it is: ``MMITF_BACKLOG`` (its ``backlog``),
``MMITF_KEEP_ALIVE_S`` (``timeout_keep_alive``) and ``MMITF_LIMIT_CONCURRENCY``
(``limit_concurrency``: past it uvicorn itself answers 503, in plain text, without
``Retry-After``; off by default, the batching queue's admission refuses first, with one).
"""

from __future__ import annotations

import asyncio
import copy
import logging
import time
from types import FrameType
from typing import Any

import uvicorn

from app.settings import Settings
from app.state import ServiceState


class DrainingServer(uvicorn.Server):
    """uvicorn's server, whose first exit signal drains the service first (see the module)."""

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
        loop.call_soon_threadsafe(lambda: loop.create_task(self._drain()))

    def _drained(self) -> bool:
        """The queues are empty, no HTTP request is in flight (the request metrics count them:
        ``app/http/request_metrics.py``) and no HTTP connection is open: uvicorn's connections
        (``Server.server_state``) are the streams' (ended as the drain began) or none. While
        draining every response says ``Connection: close``, so a connection closes after its
        next answer; an idle one closes at the keep-alive timeout."""
        predictor = self.state.predictor
        if predictor is not None and any(q.queued_units or q.busy for q in predictor.all_queues()):
            return False
        if self.state.requests_in_flight:
            return False
        websockets = sum(s.transport == "websocket" for s in self.state.streams)
        return len(self.server_state.connections) <= websockets

    async def _drain(self) -> None:
        until = time.monotonic() + self.state.settings.drain_s
        # streams end first (a websocket with 1001, going away: uvicorn's own shutdown would
        # close it with 1012, service restart), each after the frame it serves
        await self.state.close_streams()
        while time.monotonic() < until and not self._drained():
            await asyncio.sleep(0.02)
        # stop accepting first (the listening sockets uvicorn made, closed as asyncio's servers
        # close), then let the connections accepted meanwhile have their last answers (each says
        # Connection: close) before uvicorn's shutdown closes what is left: a request already
        # sent on an accepted connection is answered, not reset
        for server in self.servers:
            server.close()
        quiet_since, until = time.monotonic(), min(until, time.monotonic() + 0.2) + 1.0
        while time.monotonic() < until and time.monotonic() - quiet_since < 0.2:
            if not self._drained():
                quiet_since = time.monotonic()
            await asyncio.sleep(0.02)
        # stop as asked, without uvicorn re-raising the signal afterwards: a drained service
        # exits 0
        self.should_exit = True


def ws_max_size(settings: Settings) -> int:
    """The largest websocket message uvicorn takes: one over ``max_body_bytes`` is answered with
    an error and the stream goes on (:mod:`app.http.stream`); one over twice that, or over
    uvicorn's own 16 MiB, whichever is more, closes the connection with 1009 (too big)."""
    return max(16 * 1024 * 1024, 2 * settings.max_body_bytes)


def log_config(settings: Settings) -> dict[str, Any]:
    """uvicorn's logging, with the service's own logger (``mmitf``: start-up, the detector,
    failed batches) on its handler at ``MMITF_LOG_LEVEL`` (without one, Python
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


def serve(settings: Settings) -> None:
    from app.main import create_app

    app = create_app(settings, grpc=True)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        log_config=log_config(settings),
        lifespan="on",
        backlog=settings.backlog,
        timeout_keep_alive=settings.keep_alive_s,
        limit_concurrency=settings.limit_concurrency,
        timeout_graceful_shutdown=int(settings.drain_s) + 5,
        ws_max_size=ws_max_size(settings),
        ws_ping_interval=settings.stream_ping_s,
        ws_ping_timeout=settings.stream_ping_s,
        # who a client is behind a proxy is the access policy's (MMITF_TRUSTED_PROXIES), the
        # same for gRPC: uvicorn does not rewrite the client's address from X-Forwarded-For
        proxy_headers=False,
    )
    DrainingServer(config, app.state.service).run()

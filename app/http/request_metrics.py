"""Every HTTP request counted and timed by its route and status (``mmitf_requests_total``,
``mmitf_request_seconds``, and ``mmitf_rejected_total`` by the reason its status gives), and no
keep-alive while the service drains; the requests in flight, which the drain waits for."""

from __future__ import annotations

import time

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.state import ServiceState

CLOSE = (b"connection", b"close")


class RequestMetrics:
    """The outermost middleware: it sees every answer, a refusal by the keys or rate limits
    included (those are counted by their path when it is a route's, else as ``unmatched``)."""

    def __init__(self, app: ASGIApp, state: ServiceState, paths: frozenset[str]) -> None:
        self.app = app
        self.state = state
        self.paths = paths

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500
        self.state.requests_in_flight += 1

        async def capture(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                if self.state.draining:
                    # no keep-alive while draining: a client's next request opens a new
                    # connection (answered 503, or refused once the listener closes) instead of
                    # racing the server closing an idle one
                    message = {**message, "headers": [*message.get("headers", []), CLOSE]}
            await send(message)

        try:
            await self.app(scope, receive, capture)
        finally:
            self.state.requests_in_flight -= 1
            route = scope.get("route")
            path = getattr(route, "path", None) or (
                scope["path"] if scope["path"] in self.paths else "unmatched"
            )
            self.state.metrics.request(path, status, time.perf_counter() - start)

"""Refusing ``POST /predict`` in uvicorn's HTTP protocol, from the request's head, before an ASGI
request exists.

Under overload most requests are refused, and on one core the refusals themselves took the CPU
the admitted requests needed: refused in the ASGI front (``app/http/front.py``) a refusal cost
0.2 of a served keypoints request, uvicorn's request cycle and task, the framework's and the
service's middleware most of it (``bench/profile.py --refused``), so at four times the capacity
the core could not even refuse what came (``tests/test_faults.py``). Here the decision is the
same function's (:func:`app.http.requests.shed_early`: the batching queue's admission, the
deadline), taken once the head is parsed, and the answer the same bytes the front would send
(the error body with the request's id, ``Retry-After``, uvicorn's default headers), written
straight to the socket; the body that follows is read and dropped. A refusal costs about a
quarter of what it did (``bench/overload.py --refusals``).

Only where the front would refuse the same request before anything else could answer it: not
with a rate limit (the limit's 429 and its count come first), not with API keys unless the
request carries a valid one (else its 401), not behind a request in flight on the connection
(pipelined answers keep their order), not for ``?model=`` (the route names unknown models).
With ``Expect: 100-continue`` or without keep-alive the connection closes after the answer.
"""

from __future__ import annotations

import time
from http import HTTPStatus
from typing import Any, cast

import orjson
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from app.errors import ServiceError, request_id
from app.http.auth import Guard, presented_key
from app.http.requests import shed_early


class SheddingProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol that refuses ``POST /predict`` from its head (see the module).
    The service's state is found once, through the app's middleware chain."""

    _refused = False
    _state: Any = None  # the connection's: looked up on its first request

    def _service(self) -> Any:
        """The service's state (``app.state.service``), through the middleware uvicorn wraps
        around the app; ``None`` for an app that is not the service's."""
        if self._state is None:
            app = self.app
            while app is not None and not hasattr(getattr(app, "state", None), "service"):
                app = getattr(app, "app", None)
            self._state = False if app is None else app.state.service
        return self._state or None

    def on_headers_complete(self) -> None:
        if (
            self.url == b"/predict"
            and self.parser.get_method() == b"POST"
            and (self.cycle is None or self.cycle.response_complete)
            and not self.pipeline
            and (state := self._service()) is not None
        ):
            guard: Guard | None = getattr(state, "guard", None)
            if guard is not None and guard.sheds_before_keys(presented_key(self.headers)):
                self.scope["method"] = "POST"
                self.scope["query_string"] = b""
                refused = shed_early(cast(Any, self.scope), state)
                if refused is not None:
                    self._refuse(state, guard, refused)
                    return
        super().on_headers_complete()

    def _refuse(self, state: Any, guard: Guard, err: ServiceError) -> None:
        start = time.perf_counter()
        rid = guard.request_id(self.headers)
        token = request_id.set(rid)
        try:
            body = err.body()
        finally:
            request_id.reset(token)
        payload = orjson.dumps(body)
        keep_alive = self.parser.should_keep_alive() and not self.expect_100_continue
        head = [
            f"HTTP/1.1 {err.status} {HTTPStatus(err.status).phrase}\r\n".encode(),
            *(b"%s: %s\r\n" % (k, v) for k, v in self.server_state.default_headers),
            b"content-type: application/json\r\n",
            b"content-length: %d\r\n" % len(payload),
            *(f"{k.lower()}: {v}\r\n".encode() for k, v in err.headers().items()),
            b"x-request-id: %s\r\n" % rid.encode(),
            b"" if keep_alive else b"connection: close\r\n",
            b"\r\n",
        ]
        self.transport.write(b"".join(head) + payload)
        self._refused = True
        self.server_state.total_requests += 1
        state.metrics.request("/predict", err.status, time.perf_counter() - start)
        if not keep_alive:
            self.transport.close()
        elif self.timeout_keep_alive_task is None:
            self.timeout_keep_alive_task = self.loop.call_later(
                self.timeout_keep_alive, self.timeout_keep_alive_handler
            )

    def on_body(self, body: bytes) -> None:
        if not self._refused:
            super().on_body(body)

    def on_message_complete(self) -> None:
        if self._refused:
            self._refused = False
            return
        super().on_message_complete()

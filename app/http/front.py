"""What is served before the routing, behind the keys and rate limits (``app/http/auth.py``):
``POST /predict`` (refused from its head when the batching queue would refuse it, a JSON body
served straight off the ASGI connection: ``app/http/requests.py``; a frame by the route's own
function, :func:`app.http.predict.frame_answer`, on a bare request) and the Open Inference
Protocol's ``POST /v2/models/{name}/infer`` (``app/http/v2.py``). Both are the requests a
robot sends at video rates, and for both the framework's routing and request objects cost more
than the work (``docs/benchmarks.md``); every other request goes on to the routes, and what a
client sees is the same either way, but for a 500 from a bug of ours: answered here, it carries
the request id and the CORS headers, and the connection stays open (the framework's own 500
comes from outside those middlewares and closes it). FastAPI's native OpenTelemetry
(``MMITF_OTEL``) names the spans of these requests by their method alone: only its routing
knows the route."""

from __future__ import annotations

import logging
from typing import Any

from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import Request
from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.errors import ClientGone, HTTPError, ServiceError, send_error
from app.http import v2
from app.http.predict import FRAME_TYPES, frame_answer
from app.http.requests import _JSON_HEADERS, content_type, keypoints_answer, shed_early

log = logging.getLogger("mmitf")


class PredictFront:
    """``POST /predict`` and ``POST /v2/models/{name}/infer`` ahead of the routing, behind the
    keys and rate limits. ``/predict``: refused from its head when the batching queue would
    refuse it (:func:`shed_early`; a refusal costs a fraction of a served request only when it
    skips the routing and the body), a JSON body served from here (:func:`keypoints_answer`),
    a frame (multipart, JPEG or PNG) by :func:`~app.http.predict.frame_answer` (FastAPI's
    routing took ≈0.15 ms of a frame's request, ``bench/frame_stages.py``); an infer request:
    :func:`app.http.v2.answer_infer`. Anything else goes on to the routes."""

    def __init__(self, app: ASGIApp, state: Any) -> None:
        self.app = app
        self.state = state

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] != "/predict":
            target = v2.infer_target(scope["path"]) if scope["type"] == "http" else None
            if target is None or scope["method"] != "POST":
                await self.app(scope, receive, send)
                return
            scope["mmitf.route"] = v2.INFER_ROUTE  # the metrics' route label
            status, body, headers = await v2.answer_infer(self.state, scope, receive, *target)
            length = (b"content-length", str(len(body)).encode())
            await _send(send, status, body, [*headers, length])
            return
        if refused := shed_early(scope, self.state):
            await send_error(send, refused)
            return
        kind = content_type(scope) if scope["method"] == "POST" else None
        if kind != "application/json" and kind not in FRAME_TYPES:
            await self.app(scope, receive, send)  # another method (405), another type (415)
            return
        response: Response | None = None
        try:
            if kind != "application/json":  # a frame: the route's own function, unrouted
                response = await frame_answer(Request(scope, receive))
            else:
                payload = await keypoints_answer(self.state, scope, receive)
        except ServiceError as err:
            await send_error(send, err)
            return
        except StarletteHTTPException as exc:  # as the routes' handler answers one
            await send_error(send, HTTPError(exc))
            return
        except ClientGone:
            await _send(send, 499, b"", [(b"content-length", b"0")])
            return
        except Exception as exc:  # a bug of ours: the documented 500, and its traceback logged
            log.exception("POST /predict failed")
            await send_error(send, ServiceError(f"internal error: {type(exc).__name__}"))
            return
        if response is not None:  # outside the try: no error answer after one has started
            await response(scope, receive, send)
            return
        length = (b"content-length", str(len(payload)).encode())
        await _send(send, 200, payload, [length, _JSON_HEADERS])


async def _send(send: Send, status: int, body: bytes, headers: list[tuple[bytes, bytes]]) -> None:
    start: Message = {"type": "http.response.start", "status": status, "headers": headers}
    await send(start)
    await send({"type": "http.response.body", "body": body})

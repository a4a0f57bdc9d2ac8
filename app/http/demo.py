"""``GET /demo``: the live demo page, served from the package's ``app/demo/`` as it is (no build
step, no CDN, nothing fetched from outside). The page takes the camera (getUserMedia), sends its
frames as JPEG over ``WS /stream``, and draws each answer: the hands' skeletons, the objects (placed
by clicking on the picture when no detector is loaded), each hand's ranking with probabilities,
the ``selected`` target of the stream's events, and the service's timings.

The three files need no API key even when keys are set (they hold nothing but the page; a browser
could not send a key to load them): the page sends the key a person types in as the stream's first
message and as a header to ``/info``. ``MMITF_DEMO=false`` takes the page away (404).
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import orjson
from fastapi import APIRouter, Response

from app.access import DEMO_FILES
from app.errors import ServiceError
from app.hands.topology import BONES
from app.http.deps import StateDep

DEMO_DIR = Path(__file__).resolve().parent.parent / "demo"
# path -> (file, media type)
FILES = dict(zip(DEMO_FILES, [
    ("index.html", "text/html; charset=utf-8"),
    ("demo.js", "text/javascript; charset=utf-8"),
    ("demo.css", "text/css; charset=utf-8"),
], strict=True))  # fmt: skip
# only the page's own files, and its own origin to talk to (the stream included)
POLICY = (
    "default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; "
    "img-src 'self' blob: data:; media-src 'self' blob: mediastream:; base-uri 'none'; "
    "form-action 'none'; frame-ancestors 'none'"
)

router = APIRouter(tags=["demo"], include_in_schema=False)


class NotFound(ServiceError):
    status = 404
    code = "not_found"


@cache
def _body(path: str) -> bytes:
    name, _ = FILES[path]
    data = (DEMO_DIR / name).read_bytes()
    if name == "index.html":  # the bones the page draws, from the one list the service has
        data = data.replace(b"{{BONES}}", orjson.dumps(BONES))
    return data


def _serve(path: str, state: StateDep) -> Response:
    if not state.settings.demo:
        raise NotFound("the demo page is off (MMITF_DEMO=false)")
    return Response(
        _body(path),
        media_type=FILES[path][1],
        headers={
            "Content-Security-Policy": POLICY,
            "X-Content-Type-Options": "nosniff",
            "Cache-Control": "no-cache",
        },
    )


@router.get("/demo")
async def demo(state: StateDep) -> Response:
    return _serve("/demo", state)


@router.get("/demo/demo.js")
async def demo_js(state: StateDep) -> Response:
    return _serve("/demo/demo.js", state)


@router.get("/demo/demo.css")
async def demo_css(state: StateDep) -> Response:
    return _serve("/demo/demo.css", state)

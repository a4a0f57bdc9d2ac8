"""Where a frame's ``POST /predict`` spends the time its pipeline does not, stage by stage.

    python -m bench frame_stages [--seconds 16] [--out bench/results/frame_stages.json]

One server (``bench/load.py``'s ``Server``, pinned to the server's core) as the service runs,
with a middleware added outside the service's own that stamps every ``POST /predict`` from its
outermost ASGI call: when the form's parse begins and ends, when the pipeline
(``Pipeline.predict_image``) begins and ends, when the answer starts and is sent. One connection
from the client's core sends bench/load.py's 640 x 480 JPEG with its objects (multipart) for
``--seconds``. The table gives each stage's median in ms after the request reached the app (the
first 20 requests left out) and the client's median: what is left of it beside the pipeline is
HTTP, the routing, admission, the multipart parse and the answer.
"""

from __future__ import annotations

import argparse
import asyncio
import contextvars
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import load, write_results  # noqa: E402

STAGES = ("form_start", "form_end", "pipe_start", "pipe_end", "answer_start", "answer_end")
SKIP = 20  # each server's first requests (its warm-up)


# -- the server side: `python bench/frame_stages.py --serve STAMPS serve ...`


def serve(stamps_path: str, cli_args: list[str]) -> int:
    from starlette.requests import Request

    import app.main
    from app.pipeline import Pipeline
    from mmitf_cli.main import main

    current: contextvars.ContextVar[dict[str, float]] = contextvars.ContextVar("stamps")
    records: list[dict[str, float]] = []

    def stamp(name: str) -> None:
        if (d := current.get(None)) is not None:
            d[name] = time.perf_counter()

    class Stamps:  # the outermost middleware
        def __init__(self, app: Any) -> None:
            self.app = app

        async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
            if scope["type"] != "http" or scope["path"] != "/predict":
                await self.app(scope, receive, send)
                return
            d = {"t0": time.perf_counter()}
            current.set(d)

            async def timed_send(message: Any) -> None:
                if message["type"] == "http.response.start":
                    d["answer_start"] = time.perf_counter()
                await send(message)
                if message["type"] == "http.response.body" and not message.get("more_body"):
                    d["answer_end"] = time.perf_counter()

            await self.app(scope, receive, timed_send)
            records.append({k: (v - d["t0"]) * 1e3 for k, v in d.items() if k != "t0"})
            if len(records) % 25 == 0:  # after the answer is sent
                Path(stamps_path).write_text(json.dumps(records))

    create = app.main.create_app

    def create_app(*args: Any, **kwargs: Any) -> Any:
        made = create(*args, **kwargs)
        made.add_middleware(Stamps)
        return made

    app.main.create_app = create_app  # app.server imports it when it runs

    form = Request.form

    def timed_form(self: Request, *args: Any, **kwargs: Any) -> Any:
        stamp("form_start")
        parsing = form(self, *args, **kwargs)

        class Awaited:
            def __await__(self) -> Any:
                result = yield from parsing.__await__()
                stamp("form_end")
                return result

        return Awaited()

    Request.form = timed_form  # type: ignore[assignment]

    predict_image = Pipeline.predict_image

    async def timed_predict_image(self: Pipeline, *args: Any, **kwargs: Any) -> Any:
        stamp("pipe_start")
        try:
            return await predict_image(self, *args, **kwargs)
        finally:
            stamp("pipe_end")

    Pipeline.predict_image = timed_predict_image  # type: ignore[method-assign]
    return main(cli_args)


# -- the client side


def _median(values: list[float]) -> float | None:
    return round(statistics.median(values), 3) if values else None


def summary(records: list[dict[str, float]], latencies: list[float]) -> dict[str, Any]:
    kept = records[SKIP:]
    out: dict[str, Any] = {"requests": len(latencies), "stamped": len(kept)}
    for name in STAGES:
        out[name] = _median([r[name] for r in kept if name in r])
    out["form_parse"] = _median([r["form_end"] - r["form_start"] for r in kept if "form_end" in r])
    out["pipeline"] = _median([r["pipe_end"] - r["pipe_start"] for r in kept if "pipe_end" in r])
    missing = [k for k in (*STAGES, "form_parse", "pipeline") if out[k] is None]
    if missing:  # a stamp's hook no longer meets the code it wraps
        raise SystemExit(f"no request was stamped with {', '.join(missing)}")
    out["client_p50"] = _median([x * 1e3 for x in latencies[SKIP:]])
    if out["client_p50"] is not None and out["pipeline"] is not None:
        out["client_p50_minus_pipeline"] = round(out["client_p50"] - out["pipeline"], 3)
    return out


ROWS = [
    ("the form's parse begins", "form_start"),
    ("the form's parse", "form_parse"),
    ("the pipeline begins", "pipe_start"),
    ("the pipeline (decode, MediaPipe, model)", "pipeline"),
    ("the answer starts", "answer_start"),
    ("the answer is sent", "answer_end"),
    ("the client's median", "client_p50"),
    ("the client's median less the pipeline", "client_p50_minus_pipeline"),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=16.0)
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/frame_stages.json")
    args = parser.parse_args()
    os.sched_setaffinity(0, {load.CLIENT_CORE})
    jpeg, objects = load.frame_640x480()
    body, content_type = load.multipart(jpeg, objects)
    request = load.http_request("/predict", body, content_type)
    with tempfile.TemporaryDirectory() as tmp:
        stamps = str(Path(tmp) / "stamps.json")
        argv = [__file__, "--serve", stamps, "serve", "--host", "127.0.0.1", "--port", "{port}"]
        server = load.Server({}, argv=argv)
        latencies: list[float] = []
        answers: list[bytes] = []
        try:
            asyncio.run(load.closed_loop(server.port, request, 1, args.seconds, answers,
                                         latencies))  # fmt: skip
            time.sleep(0.5)
        finally:
            server.stop()
        if not answers or not json.loads(answers[-1])["hands"]:
            raise SystemExit("the frame was not answered with its hand")
        records = json.loads(Path(stamps).read_text())
    table = summary(records, latencies)
    result = {
        "seconds": args.seconds,
        "jpeg_bytes": len(jpeg),
        "ms_after_the_request_reached_the_app": table,
    }
    print(f"{'ms (medians)':45s} {'':>9s}")
    for label, key in ROWS:
        print(f"{label:45s} {table[key]!s:>9s}")
    print(f"requests: {table['requests']}")
    write_results(args.out, result)


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--serve":
        sys.exit(serve(sys.argv[2], sys.argv[3:]))
    main()

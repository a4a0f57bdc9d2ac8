"""Where a frame's ``POST /predict`` spends the time its pipeline does not: served before the
routing (``PredictFront``, as the service runs) against through FastAPI's routing (the route
calls the same ``frame_answer``), side by side.

    python bench/frame_stages.py [--pairs 8] [--slice 2.0] [--out bench/results/frame_stages.json]

Two servers (``bench/load.py``'s ``Server``, both pinned to the server's core, each idle while
the other is measured): one as the service runs, one with frames passed on to the routing. One
connection from the client's core sends bench/load.py's 640 x 480 JPEG with its objects
(multipart) to each in turn, in slices of ``--slice`` seconds, the order turned every pair.
Each server stamps every request from its outermost ASGI call (a middleware added outside the
service's own): when the form's parse begins and ends, when the pipeline
(``Pipeline.predict_image``) begins and ends, when the answer starts and is sent. The table gives
each stage's median in ms (the first 20 requests of each server left out) and the client's
median; both servers must give the same answer.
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

from bench import load  # noqa: E402

STAGES = ("form_start", "form_end", "pipe_start", "pipe_end", "answer_start", "answer_end")
SKIP = 20  # each server's first requests (its warm-up)


# -- the server side: `python bench/frame_stages.py --serve STAMPS [--routed] serve ...`


def serve(stamps_path: str, routed: bool, cli_args: list[str]) -> int:
    from starlette.requests import Request

    import app.main
    from app.cli import main
    from app.http import front
    from app.pipeline import Pipeline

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
    if routed:  # frames go on to the routing, whose route calls the same frame_answer
        front.FRAME_TYPES = frozenset()  # type: ignore[attr-defined]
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
    parser.add_argument("--pairs", type=int, default=8)
    parser.add_argument("--slice", type=float, default=2.0, help="seconds per slice")
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/frame_stages.json")
    args = parser.parse_args()
    os.sched_setaffinity(0, {load.CLIENT_CORE})
    jpeg, objects = load.frame_640x480()
    body, content_type = load.multipart(jpeg, objects)
    request = load.http_request("/predict", body, content_type)
    names = ("front", "routed")
    with tempfile.TemporaryDirectory() as tmp:
        paths = {n: str(Path(tmp) / f"{n}.json") for n in names}
        servers: dict[str, load.Server] = {}
        try:
            for n in names:
                argv = [__file__, "--serve", paths[n], *(["--routed"] if n == "routed" else []),
                        "serve", "--host", "127.0.0.1", "--port", "{port}"]  # fmt: skip
                # one process: with MMITF_WORKERS > 1 the workers would not carry the hooks
                servers[n] = load.Server({"MMITF_WORKERS": "1"}, argv=argv)
            latencies: dict[str, list[float]] = {n: [] for n in names}
            answers: dict[str, list[bytes]] = {n: [] for n in names}
            for pair in range(args.pairs):
                for n in names if pair % 2 == 0 else names[::-1]:
                    asyncio.run(load.closed_loop(servers[n].port, request, 1, args.slice,
                                                 answers[n], latencies[n]))  # fmt: skip
            time.sleep(0.5)
        finally:
            for s in servers.values():
                s.stop()
        hands = {n: [json.loads(a)["hands"] for a in answers[n][-3:]] for n in names}
        if hands["front"] != hands["routed"]:
            raise SystemExit(f"the two servers answered differently: {hands}")
        records = {n: json.loads(Path(paths[n]).read_text()) for n in names}
    table = {n: summary(records[n], latencies[n]) for n in names}
    result = {
        "command": "python " + " ".join(["bench/frame_stages.py", *sys.argv[1:]]),
        "pairs": args.pairs,
        "slice_s": args.slice,
        "jpeg_bytes": len(jpeg),
        "ms_after_the_request_reached_the_app": table,
    }
    print(f"{'ms (medians)':45s} {'front':>9s} {'routed':>9s}")
    for label, key in ROWS:
        print(f"{label:45s} {table['front'][key]!s:>9s} {table['routed'][key]!s:>9s}")
    print(f"requests: front {table['front']['requests']}, routed {table['routed']['requests']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--serve":
        routed = sys.argv[3:4] == ["--routed"]
        sys.exit(serve(sys.argv[2], routed, sys.argv[4 if routed else 3 :]))
    main()

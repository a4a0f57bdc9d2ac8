"""Whether a request is taken, decided once, from its head, before its body is read.

Under overload most requests are refused, and a refusal must cost a fraction of a served
request, or refusing them would itself take the CPU the admitted ones need: so the routes that
feed a batching queue (``POST /predict``, the Open Inference Protocol's infer) ask here first,
before the body, its validation or its features. :func:`admit` checks that the service serves
(starting or draining: 503), reads the deadline (the header, else ``MMITF_DEADLINE_MS``) and asks
the model's queue whether the request would be served within it (``Predictor.admit``: a full
queue or a longer expected wait than the deadline leaves, 503 with ``Retry-After``; a deadline
already past, 504). What it admits is queued later without that question asked again: the queue
then only holds to its bound (``Batcher.submit(..., admitted=True)``).
"""

from __future__ import annotations

from dataclasses import dataclass

from starlette.types import Scope

from app.http.requests import deadline_ms
from app.pipeline import Pipeline
from app.state import ServiceState


@dataclass(frozen=True)
class Admitted:
    """An admitted request: the pipeline that serves it, its deadline (``time.monotonic()``)
    and, when the client sent one, its own deadline header in ms (a V2 request without it may
    take its ``parameters.timeout`` instead)."""

    pipeline: Pipeline
    deadline: float
    header_ms: float | None


def admit(
    state: ServiceState, scope: Scope, model: str | None, *, tensors: bool = False
) -> Admitted:
    """Admit a request for ``model`` (``None``: the default; ``tensors``: its graph's own queue)
    from its head, or raise the 503, 504 or 422 (a malformed deadline) it gets; an unknown model
    is left to the request's own check, which names the models served."""
    pipeline = state.serving()
    header_ms = deadline_ms(scope)
    deadline = pipeline.deadline(header_ms)
    pipeline.predictor.admit(model, 1, deadline, tensors=tensors)
    return Admitted(pipeline, deadline, header_ms)

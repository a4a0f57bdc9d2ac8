"""Whether a request is taken, and by when it must be served: decided once, from its head, for
every kind of request (``POST /predict``, the Open Inference Protocol's infer over HTTP and
gRPC, each frame of a stream), before its body or tensors are parsed.

Under overload most requests are refused, and a refusal must cost a fraction of a served
request, or refusing them would itself take the CPU the admitted ones need. :func:`admit` checks
that the service serves (starting or draining: 503), sets the deadline, and asks the model's
queue whether the request would be served within it (``Predictor.admit``: a full queue or a
longer expected wait than the deadline leaves, 503 with ``Retry-After``; a deadline already
past, 504). What it admits is queued later without that question asked again: the queue then
only holds to its bound.

The deadline (one rule, :func:`deadline_of`): the request's own from its transport (HTTP's
``X-Request-Deadline-Ms``, a gRPC call's deadline); else its body's (the Open Inference
Protocol's ``parameters.timeout``, known only once the body is parsed: the request is then
admitted again against it, :meth:`Admitted.with_timeout`, so the deadline that admitted it is
the one that serves it); else ``MMITF_DEADLINE_MS``. A stream's frame has no deadline of its own;
it takes the default from when its turn comes, and never one past the end of its stream (a gRPC
stream's deadline).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

from app.pipeline import Pipeline
from app.state import ServiceState


def deadline_of(
    default_ms: float,
    own_ms: float | None,
    body_ms: float | None = None,
    until: float | None = None,
) -> float:
    """The deadline (``time.monotonic()``) by the rule above; ``until`` bounds it."""
    budget = own_ms if own_ms is not None else body_ms if body_ms is not None else default_ms
    deadline = time.monotonic() + budget / 1000.0
    return deadline if until is None else min(deadline, until)


@dataclass(frozen=True)
class Admitted:
    """An admitted request: the pipeline that serves it and its deadline (``time.monotonic()``);
    what it was admitted for (its model, or its graph's own queue with ``tensors``), whether the
    deadline is its transport's own (``own``), and what bounds it (``until``)."""

    pipeline: Pipeline
    deadline: float
    model: str | None
    tensors: bool
    own: bool
    until: float | None

    def with_timeout(self, timeout_ms: float | None) -> Admitted:
        """The request admitted again against its body's timeout, where its transport set no
        deadline of its own (the rule above); itself otherwise."""
        if self.own or timeout_ms is None:
            return self
        deadline = deadline_of(self.pipeline.settings.deadline_ms, None, timeout_ms, self.until)
        self.pipeline.predictor.admit(self.model, 1, deadline, tensors=self.tensors)
        return replace(self, deadline=deadline)


def admit(
    state: ServiceState,
    model: str | None,
    *,
    tensors: bool = False,
    own_ms: float | None = None,
    until: float | None = None,
) -> Admitted:
    """Admit a request for ``model`` (``None``: the default; ``tensors``: its graph's own queue)
    with its transport's deadline ``own_ms`` (``None``: it has none), or raise the 503 or 504 it
    gets; an unknown model is left to the request's own check, which names the models served."""
    pipeline = state.serving()
    deadline = deadline_of(state.settings.deadline_ms, own_ms, None, until)
    pipeline.predictor.admit(model, 1, deadline, tensors=tensors)
    return Admitted(pipeline, deadline, model, tensors, own_ms is not None, until)

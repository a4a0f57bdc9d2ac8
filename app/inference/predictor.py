""":class:`Predictor`, which owns the models and their batching queues (one per model for
scenes, one per graph for the Open Inference Protocol's tensors; the batch functions they run
are ``app/inference/batches.py``).

The queue's own errors become the service's here: a full queue or a draining service is a 503,
a passed deadline a 504."""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from typing import Any, cast

import numpy as np
import numpy.typing as npt

from app.errors import ClientGone, DeadlineExceeded, InvalidInput, ServiceError, Unavailable
from app.gone import Gone, unless_gone
from app.inference import batcher
from app.inference import queue_contract as contract
from app.inference.batches import (
    Job,
    Scored,
    TensorJob,
    TensorResult,
    batch_function,
    logged,
    tensor_batch,
)
from app.inference.engine import LoadedModel, manifest_default
from app.inference.faults import with_faults
from app.inference.tensors import Signature, graph_signature, token_axes
from app.inference.worker import Worker
from app.observation import Hand, Observation, ObservedObject, build_observation
from app.settings import Settings

log = logging.getLogger("mmitf")


class Predictor:
    """The models and their batching queues (one per model, so a batch runs one model)."""

    def __init__(
        self,
        models: dict[str, LoadedModel],
        settings: Settings,
        observer: Callable[[str], contract.BatchObserver] | None = None,
    ) -> None:
        self.models = models
        self.settings = settings
        # the model of requests that name none: the setting, else the weights' manifest's
        self.default = settings.default_model or manifest_default(settings.weights_dir)
        self.queues: dict[str, batcher.Batcher[Job, Scored]] = {}
        # each graph's own tensors (the Open Inference Protocol), on the same thread and limits
        self.signatures: dict[str, Signature] = {}
        self.tensor_queues: dict[str, batcher.Batcher[TensorJob, TensorResult]] = {}
        self._rechecked = 0.0  # when recheck last ran
        self._worker = Worker("inference")  # one thread: one batch at a time, any model
        for name, m in models.items():
            self.queues[name] = batcher.Batcher(
                logged(name, with_faults(name, batch_function(m))),
                max_batch_size=settings.max_batch_size,
                max_wait_ms=settings.max_wait_ms,
                max_queue=settings.max_queue,
                max_queue_wait_ms=settings.max_queue_wait_ms or None,
                stall_s=settings.stall_s,
                size_of=lambda job: max(1, len(job.observation.hands)),
                worker=self._worker,
                observer=observer(name) if observer else None,
            )
            self.signatures[name] = sig = graph_signature(m.engine.session)
            self.tensor_queues[name] = batcher.Batcher(
                logged(name, with_faults(name, tensor_batch(m.engine.session, sig))),
                max_batch_size=settings.max_batch_size,
                max_wait_ms=settings.max_wait_ms,
                max_queue=settings.max_queue,
                max_queue_wait_ms=settings.max_queue_wait_ms or None,
                stall_s=settings.stall_s,
                size_of=lambda job: job.rows,
                worker=self._worker,
                observer=observer(f"{name}/tensors") if observer else None,
            )

    def all_queues(self) -> list[batcher.Batcher[Any, Any]]:
        return [*self.queues.values(), *self.tensor_queues.values()]

    async def start(self) -> None:
        for q in self.all_queues():
            await q.start()

    async def stop(self, drain_s: float) -> None:
        await asyncio.gather(*(q.stop(drain_s) for q in self.all_queues()))
        self._worker.close()

    def _probe(self) -> Observation:
        lm = np.tile([[100.0, 100.0]], (21, 1)) + np.arange(21, dtype=np.float64)[:, None]
        return build_observation(
            640,
            480,
            [ObservedObject(0, None, (320.0, 240.0), None, None, "client")],
            [Hand(lm, None)],
            self.settings,
        )

    def warm_up(self) -> None:
        """One inference per model, so the first request does not pay for lazy initialisation."""
        observation = self._probe()
        for m in self.models.values():
            batch_function(m)([Job(observation)])

    async def recheck(self, timeout_s: float = 1.0) -> None:
        """Run one small batch through each model whose last batch raised, so that a service
        taken out of rotation for it (no requests come) sees when it can serve again."""
        failing = [q for q in self.queues.values() if q.failures_in_row]
        now = time.monotonic()
        if not failing or now - self._rechecked < 1.0:  # /readyz is open: no more than this
            return
        self._rechecked = now
        observation = self._probe()
        deadline = time.monotonic() + timeout_s
        for q in failing:
            try:
                await q.submit(Job(observation), deadline=deadline)
            except Exception:  # still failing (or refused): the trouble stays
                continue

    @property
    def trouble(self) -> str | None:
        """Why inference cannot serve now, if it cannot: a batch that has run for longer than
        ``stall_s`` (every model shares the one inference thread), or a model whose last batch
        raised. ``/readyz`` answers 503 with it."""
        for q in self.all_queues():  # one thread: a stalled batch stalls every queue
            if q.stalled:
                return f"inference stalled: a batch has run for {q.running_for_s:.1f} s"
        failing = [n for n, q in self.queues.items()
                   if q.failures_in_row or self.tensor_queues[n].failures_in_row]  # fmt: skip
        if failing:
            return f"inference failing: the last batch of {', '.join(failing)} raised"
        return None

    def admit(
        self, name: str | None, units: int, deadline: float, *, tensors: bool = False
    ) -> None:
        """The admission decision (``Batcher.admit``) of ``name``'s queue, or of its graph's
        own with ``tensors``: a 503 or 504 at once, before any work is spent on the request.
        An unknown model is left to the request's own check, which names the models."""
        queues = self.tensor_queues if tensors else self.queues
        q = queues.get(name or self.default or "")
        try:
            if q is not None:
                q.admit(units, deadline)
        except contract.BatcherError as exc:
            raise _unavailable(exc) from exc

    def model(self, name: str | None) -> LoadedModel:
        key = name or self.default
        if key is None or key not in self.models:
            raise InvalidInput(
                f"no model {key!r}; served: {', '.join(sorted(self.models))}", code="unknown_model"
            )
        return self.models[key]

    async def score(
        self, name: str, observation: Observation, deadline: float, gone: Gone | None = None
    ) -> Scored:
        """Every hand's scores (objects, then the non-object token), and the inference time.

        ``gone`` resolves when the client disconnects: the request is then withdrawn from the
        queue (never run) and :class:`ClientGone` raised, for there is nobody to answer."""
        if not observation.hands:
            return [], 0.0
        return cast(Scored, await queued(self.queues[name], Job(observation), deadline, gone))

    async def infer_tensors(
        self, name: str, tensors: dict[str, npt.NDArray[Any]], deadline: float,
        gone: Gone | None = None,
    ) -> TensorResult:  # fmt: skip
        """A graph's outputs for its inputs as a client sent them (checked against its
        signature by :func:`app.inference.tensors.parse`), through the graph's own batching
        queue: the limits of a request are the service's (rows per batch, objects per frame),
        and every row must have a token that is not padding."""
        sig = self.signatures[name]
        first = sig.inputs[0]
        rows = int(tensors[first.name].shape[0]) if first.dims[:1] == ("B",) else 1
        if not 1 <= rows <= self.settings.max_batch_size:
            raise InvalidInput(f"{rows} rows; a request takes 1 to {self.settings.max_batch_size} "
                               "(MMITF_MAX_BATCH_SIZE)", code="too_many_rows")  # fmt: skip
        axes = token_axes(sig.inputs)
        tokens = next((int(tensors[n].shape[a]) for n, a in axes.items()), None)
        most = self.settings.max_objects + 1
        if tokens is not None and not 1 <= tokens <= most:
            raise InvalidInput(f"{tokens} tokens; a request takes 1 to {most} (objects + 1, "
                               "MMITF_MAX_OBJECTS)", code="too_many_objects")  # fmt: skip
        mask = tensors.get("mask")
        if mask is not None and mask.all(axis=-1).any():
            raise InvalidInput("a row of mask is all padding (True): it has no token to score")
        job = TensorJob(tensors, rows, tokens)
        return cast(TensorResult, await queued(self.tensor_queues[name], job, deadline, gone))


async def queued(
    q: batcher.Batcher[Any, Any], item: Any, deadline: float | None, gone: Gone | None
) -> Any:
    """``item`` through its queue; the queue's refusals and failures as the service's errors
    (the transformer's queues and the hand models', :mod:`app.hands.batched`)."""
    try:
        waits = q.busy or q.queued_units > 0  # an idle queue runs it at once: nothing to watch
        future = q.submit(item, deadline=deadline)
        if gone is None or not waits:
            return await future
        # the client going away cancels the future, and the queue drops it before inference
        return await unless_gone(future, gone, "while its request waited")
    except contract.BatcherError as exc:
        raise _unavailable(exc) from exc
    except (ServiceError, ClientGone, asyncio.CancelledError):
        raise
    except Exception as exc:  # the batch function raised (logged once, by _logged)
        raise Unavailable(
            f"inference failed ({type(exc).__name__}); retry shortly", code="inference_failed"
        ) from exc


def _unavailable(exc: contract.BatcherError) -> ServiceError:
    """The queue's refusals as the service's errors."""
    if isinstance(exc, contract.Expired):
        return DeadlineExceeded(str(exc))
    if isinstance(exc, contract.Overloaded):
        return Unavailable(
            f"overloaded: {exc}; retry shortly or elsewhere",
            code="overloaded",
            retry_after_s=max(1, math.ceil(exc.expected_wait_s)),
        )
    if isinstance(exc, contract.QueueFull):
        return Unavailable(f"overloaded: {exc}; retry shortly", code="queue_full")
    if isinstance(exc, contract.Stalled):
        return Unavailable(f"inference stalled: {exc}; retry elsewhere", code="inference_stalled")
    return Unavailable(str(exc), code="draining")

"""The model side: a request's hands as one job of a model's batching queue, the batch
functions that run an engine on many jobs at once, and :class:`Predictor`, which owns the models
and their queues.

The queue's own errors become the service's here: a full queue or a draining service is a 503,
a passed deadline a 504."""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar, cast

import numpy as np
import numpy.typing as npt

from app.errors import ClientGone, DeadlineExceeded, InvalidInput, ServiceError, Unavailable
from app.features import FeatureBatch, encode_batch
from app.gone import Gone, unless_gone
from app.inference import batcher
from app.inference import queue_contract as contract
from app.inference.calibration import baseline_logits, batch_probabilities, probabilities
from app.inference.engine import BaselineEngine, LoadedModel, MMITFEngine, manifest_default
from app.inference.faults import with_faults
from app.inference.tensors import Signature, graph_signature, token_axes
from app.inference.worker import Worker
from app.scene import HandScores, Scene, SceneObject, build_scene
from app.settings import Settings

log = logging.getLogger("mmitf")


@dataclass
class Job:
    """One request's hands for one model: the batching queue's item (its size: the hands)."""

    scene: Scene


_I = TypeVar("_I")
_R = TypeVar("_R")
Scored = tuple[list[HandScores], float]  # each hand's answer, and the batch's inference seconds


@dataclass
class TensorJob:
    """One Open Inference Protocol request's tensors for a model's graph
    (``app/inference/tensors.py``): the
    graph's own queue's item (its size: the batch rows)."""

    tensors: dict[str, npt.NDArray[Any]]
    rows: int
    tokens: int | None  # its token axis' length, where the graph has one


TensorResult = tuple[dict[str, npt.NDArray[Any]], float]  # the outputs, the inference seconds


def batch_features(jobs: Sequence[Job]) -> FeatureBatch:
    """Every hand of the jobs as one padded batch: ``encode_batch`` once for all of them."""
    pairs = [(job.scene, h) for job in jobs for h in job.scene.hands]
    n_max = max(len(scene.objects) for scene, _ in pairs)
    landmarks = np.stack([h.landmarks for _, h in pairs])
    centroids = np.zeros((len(pairs), n_max, 2))
    counts = np.zeros(len(pairs), dtype=np.int64)
    sizes = np.empty((len(pairs), 2))
    for k, (scene, _) in enumerate(pairs):
        n = len(scene.objects)
        centroids[k, :n] = scene.centroids
        counts[k] = n
        sizes[k] = (scene.width, scene.height)
    return encode_batch(landmarks, centroids, counts, sizes, margin=None)  # checked already


def _mmitf_batch(engine: MMITFEngine, temperature: float) -> Callable[[list[Job]], list[Scored]]:
    def run(jobs: list[Job]) -> list[Scored]:
        t = time.perf_counter()
        scores, logits = engine.run(batch_features(jobs))
        took = time.perf_counter() - t
        counts = [len(job.scene.objects) + 1 for job in jobs for _ in job.scene.hands]
        # one pass over the batch, each hand's row then cut to its own tokens
        scores64 = scores.astype(np.float64)
        probs = batch_probabilities(logits, counts, temperature)
        out: list[Scored] = []
        k = 0
        for job in jobs:
            tokens = len(job.scene.objects) + 1
            per = [HandScores(scores64[r, :tokens], probs[r, :tokens])
                   for r in range(k, k + len(job.scene.hands))]  # fmt: skip
            k += len(job.scene.hands)
            out.append((per, took))
        return out

    return run


def _baseline_batch(
    engine: BaselineEngine, temperature: float
) -> Callable[[list[Job]], list[Scored]]:
    def run(jobs: list[Job]) -> list[Scored]:
        t = time.perf_counter()
        landmarks = [h.landmarks for job in jobs for h in job.scene.hands]
        centroids = [job.scene.centroids for job in jobs for _ in job.scene.hands]
        scores = engine.scores(np.stack(landmarks), centroids)
        took = time.perf_counter() - t
        out: list[Scored] = []
        k = 0
        for job in jobs:
            per = [HandScores(s, probabilities(baseline_logits(s), temperature))
                   for s in scores[k : k + len(job.scene.hands)]]  # fmt: skip
            out.append((per, took))
            k += len(job.scene.hands)
        return out

    return run


def tensor_batch(
    session: Any, signature: Signature
) -> Callable[[list[TensorJob]], list[TensorResult]]:
    """A graph's tensors from many requests in one run: stacked on the batch axis, those with a
    token axis padded to the longest (zeros; a BOOL token input is the mask, padded with True,
    as :func:`app.features.encode_batch` pads), each request's outputs cut back to its own."""
    ins, outs = token_axes(signature.inputs), token_axes(signature.outputs)
    names = signature.output_names()

    def run(jobs: list[TensorJob]) -> list[TensorResult]:
        t = time.perf_counter()
        width = max(job.tokens or 0 for job in jobs)
        feeds = {}
        for spec in signature.inputs:
            parts = [job.tensors[spec.name] for job in jobs]
            if (axis := ins.get(spec.name)) is not None:
                parts = [_pad(a, axis, width, spec.datatype == "BOOL") for a in parts]
            feeds[spec.name] = parts[0] if len(parts) == 1 else np.concatenate(parts)
        results = session.run(names, feeds)
        took = time.perf_counter() - t
        out: list[TensorResult] = []
        row = 0
        for job in jobs:
            mine = {}
            for name, value in zip(names, results, strict=True):
                v = value[row : row + job.rows]
                if (axis := outs.get(name)) is not None and job.tokens is not None:
                    v = v[(slice(None),) * axis + (slice(0, job.tokens),)]
                mine[name] = v
            out.append((mine, took))
            row += job.rows
        return out

    return run


def _pad(a: npt.NDArray[Any], axis: int, width: int, fill: bool) -> npt.NDArray[Any]:
    if a.shape[axis] == width:
        return a
    pad = [(0, 0)] * a.ndim
    pad[axis] = (0, width - a.shape[axis])
    return np.pad(a, pad, constant_values=fill)


def batch_function(model: LoadedModel) -> Callable[[list[Job]], list[Scored]]:
    """The batching queue's function for ``model``: jobs in, each hand's scores and
    probabilities out (one model run for the whole batch)."""
    if isinstance(model.engine, BaselineEngine):
        return _baseline_batch(model.engine, model.temperature)
    return _mmitf_batch(model.engine, model.temperature)


def _logged(
    name: str, fn: Callable[[list[_I]], Sequence[_R]]
) -> Callable[[list[_I]], Sequence[_R]]:
    """``fn``, its exceptions logged once per batch (its callers each get a 503)."""

    def run(jobs: list[_I]) -> Sequence[_R]:
        try:
            return fn(jobs)
        except Exception:
            log.exception("inference failed: %s, a batch of %d requests", name, len(jobs))
            raise

    return run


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
                _logged(name, with_faults(name, batch_function(m))),
                max_batch_size=settings.max_batch_size,
                max_wait_ms=settings.max_wait_ms,
                max_queue=settings.max_queue,
                max_queue_wait_ms=settings.max_queue_wait_ms or None,
                stall_s=settings.stall_s,
                size_of=lambda job: max(1, len(job.scene.hands)),
                worker=self._worker,
                observer=observer(name) if observer else None,
            )
            self.signatures[name] = sig = graph_signature(m.engine.session)
            self.tensor_queues[name] = batcher.Batcher(
                _logged(name, with_faults(name, tensor_batch(m.engine.session, sig))),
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

    def _probe_scene(self) -> Scene:
        lm = np.tile([[100.0, 100.0]], (21, 1)) + np.arange(21)[:, None]
        return build_scene(
            640,
            480,
            [SceneObject(0, None, (320.0, 240.0), None, None, "client")],
            [(lm, None)],
            self.settings,
        )

    def warm_up(self) -> None:
        """One inference per model, so the first request does not pay for lazy initialisation."""
        scene = self._probe_scene()
        for m in self.models.values():
            batch_function(m)([Job(scene)])

    async def recheck(self, timeout_s: float = 1.0) -> None:
        """Run one small batch through each model whose last batch raised, so that a service
        taken out of rotation for it (no requests come) sees when it can serve again."""
        failing = [q for q in self.queues.values() if q.failures_in_row]
        now = time.monotonic()
        if not failing or now - self._rechecked < 1.0:  # /readyz is open: no more than this
            return
        self._rechecked = now
        scene = self._probe_scene()
        deadline = time.monotonic() + timeout_s
        for q in failing:
            try:
                await q.submit(Job(scene), deadline=deadline)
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
        self, name: str, scene: Scene, deadline: float, gone: Gone | None = None
    ) -> Scored:
        """Every hand's scores (objects, then the non-object token), and the inference time.

        ``gone`` resolves when the client disconnects: the request is then withdrawn from the
        queue (never run) and :class:`ClientGone` raised, for there is nobody to answer."""
        if not scene.hands:
            return [], 0.0
        return cast(Scored, await _queued(self.queues[name], Job(scene), deadline, gone))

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
        return cast(TensorResult, await _queued(self.tensor_queues[name], job, deadline, gone))


async def _queued(
    q: batcher.Batcher[Any, Any], item: Any, deadline: float, gone: Gone | None
) -> Any:
    """``item`` through its queue; the queue's refusals and failures as the service's errors."""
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

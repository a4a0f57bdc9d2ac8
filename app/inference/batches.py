"""What a batching queue runs: a request's hands as one job of a model's queue (or a V2 request's
tensors as one job of its graph's), and the batch functions that run an engine on many jobs at
once, each job's answer cut back out of the batch."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from app.features import FeatureBatch, encode_batch
from app.inference.calibration import baseline_logits, batch_probabilities, probabilities
from app.inference.engine import BaselineEngine, LoadedModel, MMITFEngine
from app.inference.tensors import Signature, token_axes
from app.observation import HandScores, Observation

log = logging.getLogger("mmitf")


@dataclass
class Job:
    """One request's hands for one model: the batching queue's item (its size: the hands)."""

    observation: Observation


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
    pairs = [(job.observation, h) for job in jobs for h in job.observation.hands]
    n_max = max(len(observation.objects) for observation, _ in pairs)
    landmarks = np.stack([h.landmarks for _, h in pairs])
    centroids = np.zeros((len(pairs), n_max, 2))
    counts = np.zeros(len(pairs), dtype=np.int64)
    sizes = np.empty((len(pairs), 2))
    for k, (observation, _) in enumerate(pairs):
        n = len(observation.objects)
        centroids[k, :n] = observation.centroids
        counts[k] = n
        sizes[k] = (observation.width, observation.height)
    return encode_batch(landmarks, centroids, counts, sizes, margin=None)  # checked already


def _mmitf_batch(engine: MMITFEngine, temperature: float) -> Callable[[list[Job]], list[Scored]]:
    def run(jobs: list[Job]) -> list[Scored]:
        t = time.perf_counter()
        scores, logits = engine.run(batch_features(jobs))
        took = time.perf_counter() - t
        counts = [len(job.observation.objects) + 1 for job in jobs for _ in job.observation.hands]
        # one pass over the batch, each hand's row then cut to its own tokens
        scores64 = scores.astype(np.float64)
        probs = batch_probabilities(logits, counts, temperature)
        out: list[Scored] = []
        k = 0
        for job in jobs:
            tokens = len(job.observation.objects) + 1
            per = [HandScores(scores64[r, :tokens], probs[r, :tokens])
                   for r in range(k, k + len(job.observation.hands))]  # fmt: skip
            k += len(job.observation.hands)
            out.append((per, took))
        return out

    return run


def _baseline_batch(
    engine: BaselineEngine, temperature: float
) -> Callable[[list[Job]], list[Scored]]:
    def run(jobs: list[Job]) -> list[Scored]:
        t = time.perf_counter()
        landmarks = [h.landmarks for job in jobs for h in job.observation.hands]
        centroids = [job.observation.centroids for job in jobs for _ in job.observation.hands]
        scores = engine.scores(np.stack(landmarks), centroids)
        took = time.perf_counter() - t
        out: list[Scored] = []
        k = 0
        for job in jobs:
            per = [HandScores(s, probabilities(baseline_logits(s), temperature))
                   for s in scores[k : k + len(job.observation.hands)]]  # fmt: skip
            out.append((per, took))
            k += len(job.observation.hands)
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


def logged(name: str, fn: Callable[[list[_I]], Sequence[_R]]) -> Callable[[list[_I]], Sequence[_R]]:
    """``fn``, its exceptions logged once per batch (its callers each get a 503)."""

    def run(jobs: list[_I]) -> Sequence[_R]:
        try:
            return fn(jobs)
        except Exception:
            log.exception("inference failed: %s, a batch of %d requests", name, len(jobs))
            raise

    return run

"""Calibrated probabilities from a model's scores: one temperature per model, fitted on the
validation scenes after training (``model_export/calibrate.py``) and stored in
``weights/manifest.json`` (``calibration.temperature``).

Every hand's tokens (its objects, then the non-object token) get probabilities that sum to 1:
``softmax(logits / T)``, where the logits are MM-ITF's raw token scores before the sigmoid (the
ONNX graph's ``logits`` output) and, for the baseline, whose scores are no sigmoids, the logs of
its scores. ``T`` > 1 softens an over-confident model, < 1 sharpens a timid one; the ranking is
the same at every ``T``. A controller can threshold these: of the hands that a calibrated model
answers with probability 0.9, about nine in ten are answered right.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
# scores are clipped this far from 0 and 1 before a logit or a log is taken
_EPS = 1e-7


def score_logits(scores: npt.ArrayLike) -> FloatArray:
    """The logits of sigmoid scores in [0, 1] (clipped to stay finite)."""
    s = np.clip(np.asarray(scores, dtype=np.float64), _EPS, 1.0 - _EPS)
    out: FloatArray = np.log(s) - np.log1p(-s)
    return out


def baseline_logits(scores: npt.ArrayLike) -> FloatArray:
    """The baseline's scores (each in [0, 1], no sigmoid behind them) as log scores."""
    out: FloatArray = np.log(np.clip(np.asarray(scores, dtype=np.float64), _EPS, None))
    return out


def batch_probabilities(
    logits: npt.ArrayLike, counts: Sequence[int], temperature: float
) -> FloatArray:
    """:func:`probabilities` of a padded batch (B, T) in one pass: row ``b``'s first
    ``counts[b]`` tokens sum to 1, its padding gets 0 (no mask when no row is padded: one hand,
    or the hands of one frame)."""
    z: FloatArray = np.array(logits, dtype=np.float64)  # a copy: the input stays as it was
    if len(counts) != z.shape[0]:
        raise ValueError(f"{len(counts)} counts for a batch of {z.shape[0]} rows")
    if len(counts) and min(counts) < z.shape[-1]:
        z[np.arange(z.shape[-1]) >= np.asarray(counts)[:, None]] = -np.inf  # exp(-inf) = 0
    return _softmax(z, temperature)


def probabilities(logits: npt.ArrayLike, temperature: float) -> FloatArray:
    """softmax(logits / temperature) over the last axis: one hand's tokens sum to 1."""
    return _softmax(np.array(logits, dtype=np.float64), temperature)


def _softmax(z: FloatArray, temperature: float) -> FloatArray:
    """softmax(z / temperature) over the last axis, in ``z`` itself (a copy of the caller's):
    on the request's path, one allocation instead of one per step."""
    if not temperature > 0:
        raise ValueError(f"a temperature must be positive, got {temperature}")
    z /= temperature
    z -= z.max(axis=-1, keepdims=True)
    np.exp(z, out=z)
    z /= z.sum(axis=-1, keepdims=True)
    return z

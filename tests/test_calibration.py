"""Calibrated probabilities: the service's softmax at a temperature, the fit, the ECE, and the
shipped temperatures against a fit on the regenerated validation scenes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.inference.calibration import (
    baseline_logits,
    batch_probabilities,
    probabilities,
    score_logits,
)
from model_export.calibrate import fit_temperature, nll, reliability, top_confidence

from .helpers import HAND_SHAPES, ROOT, need


def test_probabilities_sum_to_one_and_keep_the_ranking() -> None:
    logits = np.array([[2.0, -1.0, 0.5, 4.0], [0.0, 0.0, 0.0, 0.0]])
    for t in (0.3, 1.0, 2.5):
        p = probabilities(logits, t)
        np.testing.assert_allclose(p.sum(-1), 1.0)
        assert (np.argsort(p[0]) == np.argsort(logits[0])).all()
    np.testing.assert_allclose(probabilities(logits, 1.0)[1], 0.25)
    # a higher temperature softens, a lower one sharpens
    assert probabilities(logits, 2.5)[0].max() < probabilities(logits, 1.0)[0].max()
    assert probabilities(logits, 0.3)[0].max() > probabilities(logits, 1.0)[0].max()
    # worked by hand: softmax([ln 3, 0]) = (3/4, 1/4)
    np.testing.assert_allclose(probabilities([np.log(3.0), 0.0], 1.0), [0.75, 0.25])
    np.testing.assert_allclose(probabilities([np.log(9.0), 0.0], 2.0), [0.75, 0.25])
    with pytest.raises(ValueError, match="positive"):
        probabilities(logits, 0.0)
    assert np.isfinite(probabilities([1e6, -1e6, 0.0], 0.05)).all()


def test_logits_of_scores() -> None:
    np.testing.assert_allclose(score_logits([0.5, 0.75]), [0.0, np.log(3.0)])
    assert np.isfinite(score_logits([0.0, 1.0])).all()  # clipped
    np.testing.assert_allclose(baseline_logits([1.0, 0.25]), [0.0, np.log(0.25)])
    assert np.isfinite(baseline_logits([0.0])).all()


@pytest.mark.slow
def test_fit_recovers_a_known_temperature() -> None:
    rng = np.random.default_rng(0)
    true_t = 2.5
    logits = [rng.normal(0, 3, size=int(rng.integers(2, 8))) for _ in range(4000)]
    labels = [int(rng.choice(len(z), p=probabilities(z, true_t))) for z in logits]
    t = fit_temperature(logits, labels)
    assert t == pytest.approx(true_t, rel=0.08)
    # it is the minimum: nearby temperatures fit worse
    assert nll(logits, labels, t) < min(nll(logits, labels, t * 0.8), nll(logits, labels, t * 1.25))


def test_expected_calibration_error_worked_by_hand() -> None:
    # two hands at 0.95 of which one is right, two at 0.55 both right: |0.5 - 0.95| and |1 - 0.55|
    rel = reliability([0.95, 0.95, 0.55, 0.55], [True, False, True, True])
    assert rel.ece == pytest.approx(0.45)
    assert [(b["n"], b["accuracy"]) for b in rel.bins] == [(2, 1.0), (2, 0.5)]
    assert reliability([0.8, 0.8], [True, False]).ece == pytest.approx(0.3)
    conf, right = top_confidence([np.array([0.1, 0.7, 0.2]), np.array([0.6, 0.4])], [1, 1])
    np.testing.assert_allclose(conf, [0.7, 0.6])
    assert right.tolist() == [True, False]


MANIFEST = json.loads((ROOT / "weights" / "manifest.json").read_text())


VALIDATION_FIT = sorted(n for n, e in MANIFEST["files"].items()
                        if e["calibration"].get("source") != "recorder_folds")  # fmt: skip


@pytest.mark.parametrize("name", VALIDATION_FIT)
@pytest.mark.slow
def test_the_shipped_temperature_is_the_fit_on_the_validation_scenes(name: str) -> None:
    """Regenerate the shipped models' validation scenes from the manifest's data configuration
    and fit again, on the ONNX file's own logits: the temperature the service applies is that
    fit (training fitted it on the PyTorch model, which agrees with the file to 1e-4)."""
    need(HAND_SHAPES)
    from model_export.calibrate import calibration_set, onnx_logits_of, set_logits
    from model_export.dataset import Sample, hand_items
    from model_export.shapes import HandShapes
    from model_export.synth import SimConfig, generate

    entry = MANIFEST["files"][name]
    calibration = entry["calibration"]
    cfg = SimConfig.from_json(entry["training"]["data_config"])
    _, _, split = generate(cfg, None, only=[])
    val_ids = split.folds[entry["training"]["fold"]][1]
    _, val, _ = generate(cfg, HandShapes.load(HAND_SHAPES), only=val_ids)
    val = [Sample.from_json(s.to_json()) for s in val]  # as written to disk: 0.01 px
    cs = calibration_set(hand_items(val), seed=entry["training"]["seed"])
    assert len(cs.items) == calibration["hands"]
    logits = set_logits(cs, onnx_logits_of(entry["kind"], ROOT / "weights" / name))
    t = fit_temperature(logits, cs.items.label_index())
    assert t == pytest.approx(calibration["temperature"], rel=2e-3)


def test_a_padded_batch_gets_each_hands_own_probabilities() -> None:
    """The batch function's one-pass softmax: each row's tokens as ``probabilities`` gives them
    alone, its padding 0."""
    rng = np.random.default_rng(3)
    logits = rng.normal(0, 3, size=(4, 7))
    counts = [7, 3, 1, 5]
    out = batch_probabilities(logits, counts, 1.7)
    for b, n in enumerate(counts):
        np.testing.assert_allclose(out[b, :n], probabilities(logits[b, :n], 1.7), rtol=1e-12)
        assert (out[b, n:] == 0).all()  # exp(-inf): exactly 0
    assert np.isfinite(logits).all()  # the input is not changed in place


def test_batch_probabilities_of_unpadded_rows_and_edge_cases() -> None:
    logits = np.random.default_rng(4).normal(0, 3, size=(3, 5)).astype(np.float32)
    before = logits.copy()
    out = batch_probabilities(logits, np.array([5, 5, 5]), 0.8)  # no row padded: no mask
    np.testing.assert_allclose(out, probabilities(logits, 0.8), rtol=1e-12)
    assert out.dtype == np.float64 and (logits == before).all()
    assert batch_probabilities(np.zeros((0, 5)), [], 1.0).shape == (0, 5)
    with pytest.raises(ValueError, match="2 counts for a batch of 3"):
        batch_probabilities(logits, [5, 5], 1.0)
    with pytest.raises(ValueError, match="positive"):
        batch_probabilities(logits, [5, 5, 5], 0.0)

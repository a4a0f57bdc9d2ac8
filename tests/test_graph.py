"""The serving graph written from a model's parameters (model_export/graph.py) computes what the
PyTorch model computes, for every configuration the model takes."""

from __future__ import annotations

import pytest

# the training side: a serving install (no train extra) skips these
pytest.importorskip("torch", reason="needs the train extra")
pytest.importorskip("onnx", reason="needs the train extra")

from collections import Counter

import numpy as np
import onnx
import torch

from app.inference.engine import MMITFEngine
from model_export.export import padding_check, parity_mmitf
from model_export.graph import OPSET, build_graph, write_graph
from model_export.model import MMITF, MMITFConfig
from model_export.variants import MODELS

CONFIGS = {
    "mmitf3": MMITFConfig(),
    "mmitf2": MMITFConfig(modalities=2),
    "relation_location": MMITFConfig(relation_location=True),
    "other_shape": MMITFConfig(
        d_model=32, heads=2, encoder_layers=1, decoder_layers=3, ffn=40, pe_scale=250.0
    ),
    "hand_channel": MMITFConfig(hand_shape="channel"),
    "hand_token": MMITFConfig(hand_shape="token"),
    "hand_both_2": MMITFConfig(modalities=2, hand_shape="both"),
    "finger_angles": MMITFConfig(finger_angles=True),
    **{name: MMITFConfig(**fields) for name, fields in MODELS.items()},  # the shipped variants
}


def _model(cfg: MMITFConfig, seed: int = 0) -> MMITF:
    """A model with every parameter away from its initial value (LayerNorm's ones and zeros
    would hide a wrong scale or shift)."""
    torch.manual_seed(seed)
    model = MMITF(cfg).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.2 * torch.randn_like(p))
    return model


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_the_graph_agrees_with_pytorch(name: str, tmp_path) -> None:
    model = _model(CONFIGS[name])
    path = tmp_path / f"{name}.onnx"
    write_graph(model, path)
    engine = MMITFEngine(path)
    cfg = CONFIGS[name]
    expected = ["pose", "objects", "angles" if cfg.finger_angles else "relation", "mask"]
    if cfg.modalities == 2:  # two modalities: no relationship tokens
        expected.pop(2)
    if cfg.reads_hand:
        expected.append("hand")
    assert engine.input_names == expected
    assert engine.has_logits
    assert parity_mmitf(model, engine).max_abs_diff <= 1e-4  # B in {1, 7, 64}, T in {2, 5, 13, 65}
    assert padding_check(engine).max_abs_diff <= 1e-5


def test_the_graph_reads_the_batch_size_once_and_the_mask_once() -> None:
    graph = build_graph(_model(CONFIGS["mmitf3"]))
    ops = Counter(node.op_type for node in graph.graph.node)
    assert graph.opset_import[0].version == OPSET
    assert ops["Shape"] == 1 and ops["Where"] == 1
    # every linear layer is one Gemm with its bias: 5 per encoder block, 7 per decoder block
    # (the self-attention's queries, keys and values in one), 2 in the head, 3 embeddings
    assert ops["Gemm"] == 2 * 5 + 2 * 7 + 2 + 3
    onnx.checker.check_model(graph, full_check=True)


def test_the_graph_outputs_the_logits_behind_the_scores(tmp_path) -> None:
    import numpy as np

    from model_export.export import random_batch

    model = _model(CONFIGS["mmitf3-hand-loc"])
    write_graph(model, tmp_path / "m.onnx")
    scores, logits = MMITFEngine(tmp_path / "m.onnx").run(
        random_batch(5, 7, np.random.default_rng(0))
    )
    np.testing.assert_allclose(scores, 1 / (1 + np.exp(-logits)), rtol=1e-6, atol=1e-7)


def test_a_graph_without_a_logits_output_still_gets_its_logits(tmp_path) -> None:
    """A file exported before graphs had their ``logits`` output (the previous release's) is
    still served: ``MMITFEngine.run`` takes the logits from the scores, the same to within the
    scores' float32 rounding."""
    from model_export.export import random_batch

    model = _model(CONFIGS["mmitf3"])
    graph = build_graph(model)
    with_logits = tmp_path / "new.onnx"
    onnx.save(graph, str(with_logits))
    kept = [o for o in graph.graph.output if o.name != "logits"]
    del graph.graph.output[:]
    graph.graph.output.extend(kept)
    without = tmp_path / "old.onnx"
    onnx.save(graph, str(without))
    old, new = MMITFEngine(without), MMITFEngine(with_logits)
    assert not old.has_logits and new.has_logits
    batch = random_batch(7, 5, np.random.default_rng(0))
    scores_old, logits_old = old.run(batch)
    scores_new, logits_new = new.run(batch)
    np.testing.assert_allclose(scores_old, scores_new, atol=1e-6)
    real = ~batch.mask
    np.testing.assert_allclose(logits_old[real], logits_new[real], atol=2e-3, rtol=1e-3)

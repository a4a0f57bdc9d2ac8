"""The export's graph rewrites (model_export/hand_models.py) on small stand-in graphs, and what
the shipped hand models were exported with. The conversion itself (tf2onnx, tensorflow) runs in
its own environment (`mmitf hands export`, the hands-export extra) and is checked against TFLite
there; its figures are in weights/hands/manifest.json."""

from __future__ import annotations

import json

import numpy as np
import pytest

from .helpers import ROOT

onnx = pytest.importorskip("onnx", reason="needs the train or hands-export extra")
ort = pytest.importorskip("onnxruntime")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from model_export.hand_models import dynamic_batch, prelu_as_convs  # noqa: E402

HANDS = ROOT / "weights" / "hands"


def _run(model, x: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return session.run(None, {"x": x})[0]


def _conv_prelu(slope_shape: tuple[int, ...]):  # type: ignore[no-untyped-def]
    """x (1, 4, 5, 5) -> a 3 x 3 convolution -> PRelu with per-channel slopes of both signs."""
    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.normal(size=(4, 4, 3, 3)).astype(np.float32), "w")
    slope = np.array([-1.5, 0.0, 0.25, 3.0], dtype=np.float32).reshape(slope_shape)
    graph = helper.make_graph(
        [
            helper.make_node("Conv", ["x", "w"], ["c"], pads=[1, 1, 1, 1]),
            helper.make_node("PRelu", ["c", "slope"], ["y"]),
        ],
        "stand-in",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4, 5, 5])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4, 5, 5])],
        [w, numpy_helper.from_array(slope, "slope")],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


@pytest.mark.parametrize("slope_shape", [(1, 4, 1, 1), (4, 1, 1)])
def test_prelu_becomes_two_depthwise_convolutions_with_the_same_answers(slope_shape) -> None:  # type: ignore[no-untyped-def]
    x = np.random.default_rng(1).normal(size=(1, 4, 5, 5)).astype(np.float32)
    before = _conv_prelu(slope_shape)
    want = _run(before, x)
    after = prelu_as_convs(_conv_prelu(slope_shape))
    ops = [n.op_type for n in after.graph.node]
    assert "PRelu" not in ops and ops.count("Conv") == 3
    assert {i.name for i in after.graph.initializer} == {"w", "prelu1_a", "prelu1_b"}
    np.testing.assert_allclose(_run(after, x), want, rtol=1e-5, atol=1e-5)


def test_a_prelu_with_one_slope_for_all_is_left_as_it_is() -> None:
    model = _conv_prelu((1, 4, 1, 1))
    model.graph.initializer[1].CopyFrom(numpy_helper.from_array(np.float32([0.5]), "slope"))
    assert "PRelu" in [n.op_type for n in prelu_as_convs(model).graph.node]


def test_dynamic_batch_names_the_batch_and_lets_reshapes_copy_it() -> None:
    shape = numpy_helper.from_array(np.array([1, -1], dtype=np.int64), "shape")
    graph = helper.make_graph(
        [helper.make_node("Reshape", ["x", "shape"], ["y"])],
        "stand-in",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, 3])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 6])],
        [shape],
    )
    model = dynamic_batch(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]))
    assert model.graph.input[0].type.tensor_type.shape.dim[0].dim_param == "N"
    x = np.arange(4 * 6, dtype=np.float32).reshape(4, 2, 3)
    np.testing.assert_array_equal(_run(model, x), x.reshape(4, 6))


def test_the_shipped_palm_detectors_carry_no_prelu() -> None:
    manifest = json.loads((HANDS / "manifest.json").read_text())
    for name, entry in manifest["files"].items():
        ops = {n.op_type for n in onnx.load(str(HANDS / name)).graph.node}
        assert "PRelu" not in ops, name
        assert entry["checks"]["against"].startswith("TFLite")

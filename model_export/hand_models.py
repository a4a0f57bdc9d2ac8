"""MediaPipe's hand models, from the pinned mediapipe wheel to ONNX (``mmitf hands export``).

The palm detector (``palm_detection_*.tflite``: one 192 × 192 RGB image in [0, 1], letterboxed;
out 2016 anchors' boxes and 7 keypoints, and their scores) and the hand landmark model
(``hand_landmark_*.tflite``: one 224 × 224 RGB crop in [0, 1]; out 21 landmarks in the crop's
pixels, the hand's presence, its handedness and world landmarks) are converted with tf2onnx
(opset 17), given a dynamic batch, their PRelu activations rewritten as depthwise convolutions
(:func:`prelu_as_convs`), checked against the TFLite originals on fixed inputs, and
written to ``weights/hands/`` with the wheel's licence (Apache-2.0) and a manifest of their hashes,
which the service checks when it loads them (:mod:`app.hands.models`).

This is export-time only: it needs ``tensorflow-cpu`` and ``tf2onnx`` (the ``hands-export``
extra), which pull protobuf 6+, so it runs in its own environment, never the service's. The
models are read from the mediapipe 0.10.21 wheel itself (``--wheel``, a file ``pip download
mediapipe==0.10.21 --no-deps`` fetches) or from an installed mediapipe 0.10.21: the wheel is
where they ship, and newer mediapipe releases carry none (``shared/FACTS.md``).
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.util
import json
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

MEDIAPIPE = "mediapipe==0.10.21"  # the release whose wheel ships the hand models
OPSET = 17
# the models of each set, as (role, name); their paths inside the wheel
SETS = {
    "full": (("palm", "palm_detection_full"), ("landmark", "hand_landmark_full")),
    "lite": (("palm", "palm_detection_lite"), ("landmark", "hand_landmark_lite")),
}
_WHEEL_PATHS = {
    "palm_detection_full": "mediapipe/modules/palm_detection/palm_detection_full.tflite",
    "palm_detection_lite": "mediapipe/modules/palm_detection/palm_detection_lite.tflite",
    "hand_landmark_full": "mediapipe/modules/hand_landmark/hand_landmark_full.tflite",
    "hand_landmark_lite": "mediapipe/modules/hand_landmark/hand_landmark_lite.tflite",
}
INPUT_SIZE = {"palm": 192, "landmark": 224}
# What each graph's outputs are, in order (the names tf2onnx gives them are Identity, Identity_1..)
OUTPUTS = {
    "palm": ["boxes", "scores"],  # (N, 2016, 18) raw box + keypoint offsets; (N, 2016, 1) logits
    "landmark": ["landmarks", "presence", "handedness", "world_landmarks"],
}
# The ONNX graph must answer the TFLite original within this, on every output, for fixed inputs:
# |onnx - tflite| <= ATOL + RTOL * |tflite| (the landmarks are in the crop's pixels, 0..224; the
# TFLite files hold float16 weights, dequantized the same way by both runtimes)
ATOL, RTOL = 2e-3, 1e-3
CHECK_SEED, CHECK_INPUTS = 0, 4


class ExportError(RuntimeError):
    """The models cannot be read, converted or checked; the message says what to do."""


def read_tflite(name: str, wheel: Path | None = None) -> bytes:
    """A model's TFLite bytes: from ``wheel`` (a mediapipe 0.10.21 wheel file), else from the
    installed mediapipe package's files (found without importing it)."""
    inner = _WHEEL_PATHS[name]
    if wheel is not None:
        try:
            with zipfile.ZipFile(wheel) as zf:
                return zf.read(inner)
        except (OSError, KeyError, zipfile.BadZipFile) as exc:
            raise ExportError(f"{wheel} has no {inner} ({exc}); pass a {MEDIAPIPE} wheel") from exc
    spec = importlib.util.find_spec("mediapipe")
    if spec is None or spec.origin is None:
        raise ExportError(
            f"no mediapipe installed to read {name} from: pass --wheel with a {MEDIAPIPE} wheel "
            f"(`pip download {MEDIAPIPE} --no-deps --only-binary=:all: --python-version 3.11`)"
        )
    path = Path(spec.origin).parents[1] / inner
    if not path.is_file():
        raise ExportError(f"{path} is missing: this mediapipe has no hand models; use {MEDIAPIPE}")
    return path.read_bytes()


def licence_text(wheel: Path | None = None) -> str:
    """The licence file of the mediapipe distribution the models come from."""
    if wheel is not None:
        with zipfile.ZipFile(wheel) as zf:
            names = [n for n in zf.namelist() if n.endswith(".dist-info/LICENSE")]
            if names:
                return zf.read(names[0]).decode()
    else:
        dist = importlib.metadata.distribution("mediapipe")
        for f in dist.files or []:
            if f.name == "LICENSE":
                return Path(str(dist.locate_file(f))).read_text()
    raise ExportError("the mediapipe distribution has no LICENSE file")


def convert(tflite: bytes, opset: int = OPSET) -> Any:
    """The TFLite model as an ONNX ``ModelProto`` with a dynamic batch (:func:`dynamic_batch`)."""
    import tf2onnx

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.tflite"
        path.write_bytes(tflite)
        model, _ = tf2onnx.convert.from_tflite(str(path), opset=opset)
    return prelu_as_convs(dynamic_batch(model))


def dynamic_batch(model: Any) -> Any:
    """tf2onnx gives the graphs a fixed batch of 1: the inputs' and outputs' first dimension
    becomes ``N``, a Reshape to a constant shape that starts with that 1 keeps the input's first
    dimension instead (ONNX's 0), and the intermediate shapes recorded for batch 1 are dropped."""
    import onnx
    from onnx import numpy_helper

    graph = model.graph
    for value in [*graph.input, *graph.output]:
        dim = value.type.tensor_type.shape.dim[0]
        if dim.dim_value != 1:
            raise ExportError(f"{value.name} has first dimension {dim}, expected the batch of 1")
        dim.ClearField("dim_value")
        dim.dim_param = "N"
    inits = {init.name: init for init in graph.initializer}
    for node in graph.node:
        if node.op_type != "Reshape" or node.input[1] not in inits:
            continue
        shape = numpy_helper.to_array(inits[node.input[1]]).copy()
        if shape.size and shape[0] == 1:
            shape[0] = 0  # copy the input's batch
            inits[node.input[1]].CopyFrom(numpy_helper.from_array(shape, node.input[1]))
    del graph.value_info[:]
    onnx.checker.check_model(model)
    return model


def prelu_as_convs(model: Any) -> Any:
    """Each PRelu with a per-channel constant slope ``a`` (the palm detector's 31), as
    ``a * x + (1 - a) * relu(x)``: two depthwise 1 x 1 convolutions and their sum, the same
    function (exactly, for either sign of ``x``; up to float rounding).

    ONNX Runtime's CPU provider runs convolutions in a blocked channel layout (NCHWc) that has no
    PRelu: each one costs a reorder out of the layout and back, and a broadcast multiply, 38 %
    of the palm detector's time on this project's machine. Rewritten, its convolutions and adds
    stay in the layout (the add fused into the second convolution): the palm detector ran in 0.6
    of the time, as fast as TFLite's XNNPACK (docs/benchmarks.md). The landmark models have no
    PRelu (their activations are Clip, which ONNX Runtime fuses)."""
    import onnx
    from onnx import helper, numpy_helper

    graph = model.graph
    inits = {init.name: init for init in graph.initializer}
    nodes = []
    for i, node in enumerate(graph.node):
        slope = inits.get(node.input[1]) if node.op_type == "PRelu" else None
        a = numpy_helper.to_array(slope) if slope is not None else None
        if a is None or a.ndim not in (3, 4) or a.size != max(a.shape) or a.shape[-3] != a.size:
            nodes.append(node)  # not a per-channel slope of an NCHW tensor: left as it is
            continue
        x, (y,) = node.input[0], node.output
        c, p = a.size, f"prelu{i}"
        graph.initializer.extend(
            [
                numpy_helper.from_array(a.reshape(c, 1, 1, 1).astype(np.float32), f"{p}_a"),
                numpy_helper.from_array((1 - a).reshape(c, 1, 1, 1).astype(np.float32), f"{p}_b"),
            ]
        )
        nodes += [
            helper.make_node("Relu", [x], [f"{p}_relu"]),
            helper.make_node("Conv", [x, f"{p}_a"], [f"{p}_ax"], group=c, kernel_shape=[1, 1]),
            helper.make_node(
                "Conv", [f"{p}_relu", f"{p}_b"], [f"{p}_br"], group=c, kernel_shape=[1, 1]
            ),
            helper.make_node("Add", [f"{p}_ax", f"{p}_br"], [y]),
        ]
    del graph.node[:]
    graph.node.extend(nodes)
    used = {name for node in graph.node for name in node.input}
    kept = [init for init in graph.initializer if init.name in used]
    del graph.initializer[:]
    graph.initializer.extend(kept)
    onnx.checker.check_model(model)
    return model


def fixed_inputs(
    size: int, n: int = CHECK_INPUTS, seed: int = CHECK_SEED
) -> npt.NDArray[np.float32]:
    """The check's inputs: smooth random images (a low-resolution noise field scaled up, so the
    models see edges and flat regions as in a photo), a black one and a white one."""
    rng = np.random.default_rng(seed)
    coarse = rng.uniform(0.0, 1.0, size=(n, 12, 12, 3))
    idx = np.arange(size) * 12 // size
    images = coarse[:, idx][:, :, idx]
    images = np.concatenate([images, np.zeros((1, size, size, 3)), np.ones((1, size, size, 3))])
    return images.astype(np.float32)


@dataclass(frozen=True)
class Check:
    max_abs_diff: dict[str, float]  # per output, ONNX (one by one) vs TFLite
    batch_abs_diff: float  # ONNX on the whole batch vs one by one
    inputs: int

    def to_json(self) -> dict[str, Any]:
        return {
            "against": "TFLite (tensorflow's interpreter)",
            "inputs": self.inputs,
            "seed": CHECK_SEED,
            "tolerance": {"atol": ATOL, "rtol": RTOL},
            "max_abs_diff": {k: round(v, 7) for k, v in self.max_abs_diff.items()},
            "batch_abs_diff": round(self.batch_abs_diff, 7),
        }


def check(tflite: bytes, onnx_bytes: bytes, role: str) -> Check:
    """The ONNX graph against the TFLite original on :func:`fixed_inputs`, one input at a time
    and as one batch; raises :class:`ExportError` beyond the tolerance."""
    import onnxruntime as ort
    import tensorflow as tf

    images = fixed_inputs(INPUT_SIZE[role])
    interpreter = tf.lite.Interpreter(model_content=tflite)
    interpreter.allocate_tensors()
    (inp,) = interpreter.get_input_details()
    tflite_out = {o["name"]: o["index"] for o in interpreter.get_output_details()}
    session = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    onnx_in = session.get_inputs()[0].name
    onnx_names = [o.name for o in session.get_outputs()]  # the TFLite tensors' names
    if sorted(onnx_names) != sorted(tflite_out) or len(onnx_names) != len(OUTPUTS[role]):
        raise ExportError(f"{role} model: ONNX outputs {onnx_names}, TFLite {sorted(tflite_out)}")
    worst = dict.fromkeys(OUTPUTS[role], 0.0)
    singles: list[list[npt.NDArray[np.float32]]] = []
    for image in images:
        interpreter.set_tensor(inp["index"], image[None])
        interpreter.invoke()
        got = session.run(None, {onnx_in: image[None]})
        singles.append(got)
        for name, onnx_name, value in zip(OUTPUTS[role], onnx_names, got, strict=True):
            expected = interpreter.get_tensor(tflite_out[onnx_name])
            diff = np.abs(value - expected)
            if np.any(diff > ATOL + RTOL * np.abs(expected)):
                raise ExportError(
                    f"{role} model output {name} differs from TFLite by {diff.max():.2e}, over "
                    f"the tolerance (atol {ATOL}, rtol {RTOL})"
                )
            worst[name] = max(worst[name], float(diff.max()))
    batch = session.run(None, {onnx_in: images})
    batch_diff = max(
        float(np.abs(batch[k] - np.concatenate([s[k] for s in singles])).max())
        for k in range(len(onnx_names))
    )
    if batch_diff > ATOL:
        raise ExportError(f"{role} model: a batch answers {batch_diff:.2e} off one by one")
    return Check(worst, batch_diff, len(images))


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def export(
    out: Path, wheel: Path | None = None, sets: tuple[str, ...] = ("full",)
) -> dict[str, Any]:
    """Convert, check and write the models of ``sets`` to ``out`` with ``LICENSE`` and
    ``manifest.json``; the manifest, which is also returned."""
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Any] = {}
    for set_name in sets:
        for role, name in SETS[set_name]:
            tflite = read_tflite(name, wheel)
            model = convert(tflite)
            data = model.SerializeToString()
            result = check(tflite, data, role)
            (out / f"{name}.onnx").write_bytes(data)
            files[f"{name}.onnx"] = {
                "role": role,
                "set": set_name,
                "sha256": sha256(data),
                "bytes": len(data),
                "opset": OPSET,
                "input": {
                    "shape": ["N", INPUT_SIZE[role], INPUT_SIZE[role], 3],
                    "dtype": "float32",
                    "layout": "NHWC",
                    "range": [0.0, 1.0],
                    "colour": "RGB",
                },
                "outputs": OUTPUTS[role],
                "source": {
                    "distribution": MEDIAPIPE,
                    "path": _WHEEL_PATHS[name],
                    "sha256": sha256(tflite),
                },
                "checks": result.to_json(),
            }
    (out / "LICENSE").write_text(licence_text(wheel))
    manifest = {
        "format": 1,
        "licence": "Apache-2.0 (LICENSE, the mediapipe distribution's)",
        "converted_with": _versions(),
        "default_set": sets[0],
        "files": files,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def _versions() -> dict[str, str]:
    found = {}
    for dist in ("tf2onnx", "tensorflow-cpu", "onnx", "onnxruntime"):
        try:
            found[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
    return found

"""The Open Inference Protocol's tensors, whatever carries them (HTTP/REST: ``app/http/v2_body.py``;
gRPC: ``app/grpc/tensors.py``): the datatypes served, a model's signature (each input and output
named, typed and shaped), the checks every transport's parse ends with, and a parsed request.

Three kinds of model are served for every model the service loads (their names and signatures:
``app/openinference.py``):

- ``{name}``: the ONNX graph itself, its inputs and outputs named, typed and shaped as the graph
  has them (``pose``, ``objects``, ``mask``, ... -> ``scores``, ``logits``; the baseline's
  ``hand`` -> ``pointing``); a client sends the features :mod:`app.features` computes.
- ``{name}-image``: one encoded frame, ``image`` [1] BYTES (a JPEG or PNG, sent raw), and the
  objects as ``centroids`` [N, 2] or ``boxes`` [N, 4] FP32 (pixels; neither: the detector finds
  them, where one is installed), to ``scores`` and ``probabilities`` [H, N + 1], the hands'
  ``landmarks`` [H, 21, 2] FP32 and ``handedness`` [H] BYTES, and ``answer`` [1] BYTES, the
  whole ``POST /predict`` answer as JSON: the frame answered as ``POST /predict`` answers it;
- ``{name}-keypoints``: what a controller has, ``landmarks`` [H, 21, 2] FP32 (pixels),
  ``centroids`` [N, 2] FP32 (pixels) and ``image_size`` [2] INT32 (width, height), to
  ``scores`` and ``probabilities`` [H, N + 1] FP32 (the objects in order, then "not pointing"):
  the same checks, features and answer as ``POST /predict``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from app.errors import BadRequest, InvalidInput

# the protocol's datatypes we serve, and ONNX Runtime's names of them
DTYPES: dict[str, np.dtype[Any]] = {
    "FP32": np.dtype("<f4"),
    "BOOL": np.dtype("?"),
    "INT32": np.dtype("<i4"),
    "INT64": np.dtype("<i8"),
}
BYTES = "BYTES"  # each element a byte string: on the wire a 4-byte little-endian length, then it


def pack_bytes(values: Sequence[bytes]) -> bytes:
    """A BYTES tensor's raw form (row-major)."""
    return b"".join(len(v).to_bytes(4, "little") + v for v in values)


def unpack_bytes(raw: bytes | memoryview, count: int, what: str) -> npt.NDArray[Any]:
    """``count`` elements of a BYTES tensor's raw form, as an object array of bytes; the raw
    data must hold exactly them."""
    out, i, n = [], 0, len(raw)
    for _ in range(count):
        if i + 4 > n:
            raise BadRequest(f"{what}: the BYTES data ends before its {count} elements")
        size = int.from_bytes(raw[i : i + 4], "little")
        if i + 4 + size > n:
            raise BadRequest(f"{what}: a BYTES element of {size} bytes runs past the data")
        out.append(bytes(raw[i + 4 : i + 4 + size]))
        i += 4 + size
    if i != n:
        raise BadRequest(f"{what}: {n - i} bytes after its {count} BYTES elements")
    array = np.empty(count, dtype=object)
    array[:] = out
    return array


def as_bytes_array(values: Sequence[bytes]) -> npt.NDArray[Any]:
    array = np.empty(len(values), dtype=object)
    array[:] = list(values)
    return array


_ORT_TYPES = {"tensor(float)": "FP32", "tensor(bool)": "BOOL", "tensor(int32)": "INT32",
              "tensor(int64)": "INT64"}  # fmt: skip


@dataclass(frozen=True)
class TensorSpec:
    """One input or output: its name, datatype and shape (-1 where it varies); ``dims`` names
    each axis (``B`` the batch, ``T`` the tokens: objects + 1, or a fixed size)."""

    name: str
    datatype: str
    dims: tuple[str | int, ...]
    optional: bool = False  # an input a request may leave out
    finite: bool = True  # its numbers must be finite (a depth's NaN is "no reading")

    @property
    def shape(self) -> list[int]:
        return [d if isinstance(d, int) else -1 for d in self.dims]

    def metadata(self) -> dict[str, Any]:
        return {"name": self.name, "datatype": self.datatype, "shape": self.shape}


@dataclass(frozen=True)
class Signature:
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    def output_names(self) -> list[str]:
        return [o.name for o in self.outputs]


def graph_signature(session: Any) -> Signature:
    """An ONNX Runtime session's inputs and outputs as the protocol names them."""

    def spec(arg: Any) -> TensorSpec:
        if arg.type not in _ORT_TYPES:
            raise ValueError(f"{arg.name}: {arg.type} has no Open Inference Protocol datatype")
        dims = tuple(d if isinstance(d, int) else str(d) for d in arg.shape)
        return TensorSpec(arg.name, _ORT_TYPES[arg.type], dims)

    return Signature(
        tuple(spec(i) for i in session.get_inputs()),
        tuple(spec(o) for o in session.get_outputs()),
    )


@dataclass
class InferRequest:
    id: str | None
    tensors: dict[str, npt.NDArray[Any]]
    outputs: list[str]  # the outputs asked for, in order
    binary: set[str]  # those to send raw
    timeout_ms: float | None  # the request's ``parameters.timeout`` (µs, as Triton's)


def input_spec(
    k: int, name: object, datatype: object, signature: Signature, given: Mapping[str, Any]
) -> TensorSpec:
    """The spec of a request's ``k``-th input, as its transport names and types it: a 400 for one
    the model does not take, one given twice, or one of another datatype. What every transport's
    parse checks first, input by input."""
    expected = {s.name: s for s in signature.inputs}
    if not isinstance(name, str) or name not in expected:
        raise BadRequest(f"inputs[{k}]: {name!r} is not an input; the model takes "
                         f"{', '.join(expected)}")  # fmt: skip
    if name in given:
        raise BadRequest(f"input {name!r} is given twice")
    spec = expected[name]
    if datatype != spec.datatype:
        raise BadRequest(f"input {name!r} is {spec.datatype}, not {datatype!r}")
    return spec


def check_inputs(tensors: dict[str, npt.NDArray[Any]], signature: Signature) -> None:
    """Every input there, each of its rank, fixed axes as the signature has them, one size for
    each named axis across the inputs, finite numbers: what any transport's parse ends with."""
    missing = [s.name for s in signature.inputs if s.name not in tensors and not s.optional]
    if missing:
        raise BadRequest(f"missing input(s) {', '.join(missing)}")
    sizes: dict[str, tuple[int, str]] = {}
    for spec in signature.inputs:
        if spec.name not in tensors:
            continue
        a = tensors[spec.name]
        if a.ndim != len(spec.dims):
            raise BadRequest(f"input {spec.name!r} has shape {list(a.shape)}; it takes "
                             f"{spec.shape} (-1: any)")  # fmt: skip
        for axis, (dim, n) in enumerate(zip(spec.dims, a.shape, strict=True)):
            if isinstance(dim, int):
                if n != dim:
                    raise BadRequest(f"input {spec.name!r}: axis {axis} is {n}, must be {dim}")
            elif dim in sizes and sizes[dim][0] != n:
                other = sizes[dim][1]
                raise BadRequest(f"input {spec.name!r}: axis {axis} ({dim}) is {n}, but "
                                 f"{other!r} has {sizes[dim][0]}")  # fmt: skip
            else:
                sizes[dim] = (n, spec.name)
        if spec.finite and a.dtype.kind == "f" and not np.isfinite(a).all():
            raise InvalidInput(f"input {spec.name!r} holds NaN or infinity")


def output_names(asked: Sequence[str], signature: Signature) -> list[str]:
    """The outputs asked for by name (all of them when none is), each once, in order."""
    names = signature.output_names()
    chosen: list[str] = []
    for k, name in enumerate(asked):
        if name not in names:
            raise BadRequest(f"outputs[{k}]: {name!r} is not an output; the model gives "
                             f"{', '.join(names)}")  # fmt: skip
        if name not in chosen:
            chosen.append(name)
    return chosen or names


def model_metadata(name: str, version: str, platform: str, signature: Signature) -> dict[str, Any]:
    return {
        "name": name,
        "versions": [version],
        "platform": platform,
        "inputs": [s.metadata() for s in signature.inputs],
        "outputs": [s.metadata() for s in signature.outputs],
    }


def token_axes(specs: Sequence[TensorSpec]) -> dict[str, int]:
    """The inputs or outputs with a token axis (``T``), and which axis it is."""
    return {s.name: s.dims.index("T") for s in specs if "T" in s.dims}

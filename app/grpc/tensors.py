"""gRPC's tensors: a ``ModelInferRequest`` checked against a model's signature into the tensors
:mod:`app.openinference` serves, and their results into a ``ModelInferResponse``. The checks
after parsing are :func:`app.inference.tensors.check_inputs`, the HTTP side's own.

An input comes either typed in ``contents`` (``fp32_contents``, ``int_contents``, ...) or raw in
``raw_input_contents`` (one bytes entry per input, in the order of ``inputs``: row-major,
little-endian), never both; the answer is always raw, as Triton's is (``tritonclient``'s
``as_numpy`` reads either). A request's ``parameters["timeout"]`` (µs, as Triton's clients set
it) bounds it when the call brings no gRPC deadline.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from app.errors import BadRequest
from app.grpc import inference_pb2 as pb
from app.inference import tensors as oip

# each datatype served, and the field of InferTensorContents that carries it
CONTENTS = {"FP32": "fp32_contents", "BOOL": "bool_contents", "INT32": "int_contents",
            "INT64": "int64_contents", oip.BYTES: "bytes_contents"}  # fmt: skip


def parameter(params: Any, name: str) -> Any:
    """A request parameter's value (bool, int, str or float), or None when absent."""
    if name not in params:
        return None
    which = params[name].WhichOneof("parameter_choice")
    return getattr(params[name], which) if which else None


def parse(msg: Any, signature: oip.Signature) -> oip.InferRequest:
    """The request's tensors, checked: each input of the signature once, of its datatype, its
    size matching its shape, then :func:`~app.inference.tensors.check_inputs`."""
    if not msg.inputs:
        raise BadRequest("the request has no inputs")
    raw = list(msg.raw_input_contents)
    if raw and len(raw) != len(msg.inputs):
        raise BadRequest(f"{len(raw)} raw_input_contents for {len(msg.inputs)} inputs: give "
                         "one for each input, in order, or none")  # fmt: skip
    tensors: dict[str, np.ndarray[Any, Any]] = {}
    for k, item in enumerate(msg.inputs):
        spec = oip.input_spec(k, item.name, item.datatype, signature, tensors)
        tensors[spec.name] = _array(item, raw[k] if raw else None, spec)
    oip.check_inputs(tensors, signature)
    outputs = oip.output_names([o.name for o in msg.outputs], signature)
    timeout = parameter(msg.parameters, "timeout")
    if timeout is not None and (isinstance(timeout, bool | str) or timeout <= 0):
        raise BadRequest('parameters["timeout"] must be a positive number of microseconds')
    timeout_ms = None if timeout is None else float(timeout) / 1e3
    return oip.InferRequest(msg.id or None, tensors, outputs, set(), timeout_ms)


def _array(item: Any, raw: bytes | None, spec: oip.TensorSpec) -> np.ndarray[Any, Any]:
    """One input's values, raw or from its contents, as many as its shape holds."""
    name, shape = item.name, list(item.shape)
    if any(d < 0 for d in shape):
        raise BadRequest(f"input {name!r}: shape must be integers >= 0")
    size = math.prod(shape)
    if raw is not None and item.HasField("contents"):
        raise BadRequest(f"input {name!r} has contents beside raw_input_contents")
    if spec.datatype == oip.BYTES:
        if raw is not None:
            return oip.unpack_bytes(raw, size, f"input {name!r}").reshape(shape)
        values = item.contents.bytes_contents
        if len(values) != size:
            raise BadRequest(f"input {name!r}: {len(values)} values in contents.bytes_contents "
                             f"for a shape of {size}")  # fmt: skip
        return oip.as_bytes_array(list(values)).reshape(shape)
    dtype = oip.DTYPES[spec.datatype]
    if raw is not None:
        if len(raw) != size * dtype.itemsize:
            raise BadRequest(f"input {name!r}: {len(raw)} raw bytes, not "
                             f"{size * dtype.itemsize} ({shape} {spec.datatype})")  # fmt: skip
        return np.frombuffer(raw, dtype=dtype, count=size).reshape(shape)
    field = CONTENTS[spec.datatype]
    values = getattr(item.contents, field)
    if len(values) != size:
        raise BadRequest(f"input {name!r}: {len(values)} values in contents.{field} for a "
                         f"shape of {size}")  # fmt: skip
    try:
        return np.asarray(values, dtype=dtype).reshape(shape)
    except OverflowError as exc:
        raise BadRequest(f"input {name!r}: a value is out of {spec.datatype}'s range") from exc


def encode(
    name: str,
    version: str,
    request: oip.InferRequest,
    results: dict[str, np.ndarray[Any, Any]],
    signature: oip.Signature,
) -> Any:
    """The ``ModelInferResponse``: the outputs asked for, raw, in order."""
    types = {o.name: o.datatype for o in signature.outputs}
    response = pb.ModelInferResponse(model_name=name, model_version=version, id=request.id or "")
    for out in request.outputs:
        if types[out] == oip.BYTES:
            values = np.asarray(results[out], dtype=object)
            response.outputs.add(name=out, datatype=oip.BYTES, shape=list(values.shape))
            response.raw_output_contents.append(oip.pack_bytes(list(values.reshape(-1))))
            continue
        a = np.ascontiguousarray(results[out], dtype=oip.DTYPES[types[out]])
        response.outputs.add(name=out, datatype=types[out], shape=list(a.shape))
        response.raw_output_contents.append(a.tobytes())
    return response

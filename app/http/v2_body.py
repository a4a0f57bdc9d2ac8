"""The Open Inference Protocol's HTTP/REST bodies (``/v2/.../infer``, served by
``app/http/v2.py``): a request parsed into the tensors :mod:`app.inference.tensors` checks, and
the answer encoded.

Requests are JSON, or JSON followed by raw tensors (the binary tensor extension: the header
``Inference-Header-Content-Length`` gives the JSON's length, an input's
``parameters.binary_data_size`` its bytes, little-endian; a BYTES tensor's elements each a 4-byte
length and its bytes); an output is sent raw when asked for (``parameters.binary_data`` on it,
or ``binary_data_output`` on the request). Its errors are :class:`~app.errors.ServiceError` s,
which the routes render in the protocol's own ``{"error": "..."}``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt
import orjson

from app.errors import BadRequest
from app.inference.tensors import (
    BYTES,
    DTYPES,
    InferRequest,
    Signature,
    TensorSpec,
    as_bytes_array,
    check_inputs,
    input_spec,
    pack_bytes,
    unpack_bytes,
)

HEADER_LENGTH = "inference-header-content-length"


def parse(body: bytes, header_length: str | None, signature: Signature) -> InferRequest:
    """A request body (JSON, or JSON then raw tensors) checked against ``signature``: every
    input given once with its datatype and rank, fixed axes as the signature has them, one size
    for each named axis across the inputs, finite numbers."""
    head, raw = _split(body, header_length)
    try:
        doc = orjson.loads(head)
    except orjson.JSONDecodeError as exc:
        raise BadRequest(f"the request is not JSON: {exc}") from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("inputs"), list) or not doc["inputs"]:
        raise BadRequest('the request must be a JSON object with a non-empty list "inputs"')
    params = _object(doc.get("parameters"), "parameters")
    tensors: dict[str, npt.NDArray[Any]] = {}
    offset = 0
    for k, item in enumerate(doc["inputs"]):
        item = _object(item, f"inputs[{k}]")
        spec = input_spec(k, item.get("name"), item.get("datatype"), signature, tensors)
        name = spec.name
        shape = item.get("shape")
        if not isinstance(shape, list) or not all(
            isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape
        ):
            raise BadRequest(f"input {name!r}: shape must be a list of integers >= 0")
        size = math.prod(shape)
        binary_size = _object(item.get("parameters"), f"{name}.parameters").get("binary_data_size")
        if binary_size is not None and spec.datatype == BYTES:
            if not isinstance(binary_size, int) or not 0 <= binary_size <= len(raw) - offset:
                raise BadRequest(f"input {name!r}: binary_data_size {binary_size!r} is not a "
                                 "length within the body's binary data")  # fmt: skip
            chunk = memoryview(raw)[offset : offset + binary_size]
            array = unpack_bytes(chunk, size, f"input {name!r}")
            offset += binary_size
        elif binary_size is not None:
            dtype = DTYPES[spec.datatype]
            if not isinstance(binary_size, int) or binary_size != size * dtype.itemsize:
                raise BadRequest(f"input {name!r}: binary_data_size {binary_size!r} is not "
                                 f"{size * dtype.itemsize} ({shape} {spec.datatype})")  # fmt: skip
            if offset + binary_size > len(raw):
                raise BadRequest(f"input {name!r}: the body ends before its {binary_size} bytes")
            array = np.frombuffer(raw, dtype=dtype, count=size, offset=offset)
            offset += binary_size
        elif "data" in item:
            array = _from_json(item["data"], size, spec, name)
        else:
            raise BadRequest(f"input {name!r} has neither data nor binary_data_size")
        tensors[name] = array.reshape(shape)
    if offset != len(raw):
        raise BadRequest(f"{len(raw) - offset} bytes after the inputs' binary data")
    check_inputs(tensors, signature)
    outputs, binary = _outputs(doc.get("outputs"), signature, params)
    timeout = params.get("timeout")
    if timeout is not None and (not isinstance(timeout, int | float) or timeout <= 0):
        raise BadRequest("parameters.timeout must be a positive number of microseconds")
    rid = doc.get("id")
    if rid is not None and not isinstance(rid, str):
        raise BadRequest("id must be a string")
    return InferRequest(rid, tensors, outputs, binary, None if timeout is None else timeout / 1e3)


def _split(body: bytes, header_length: str | None) -> tuple[bytes, bytes]:
    if header_length is None:
        return body, b""
    try:
        n = int(header_length)
    except ValueError:
        n = -1
    if not 0 < n <= len(body):
        raise BadRequest(f"Inference-Header-Content-Length {header_length!r} is not a length "
                         f"within the {len(body)}-byte body")  # fmt: skip
    return body[:n], body[n:]


def _object(value: Any, what: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise BadRequest(f"{what} must be a JSON object")
    return value


def _from_json(data: Any, size: int, spec: TensorSpec, name: str) -> npt.NDArray[Any]:
    """The protocol's JSON data (flat, or nested as the shape) as an array of ``size``."""
    flat = _flatten(data)
    if len(flat) != size:
        raise BadRequest(f"input {name!r}: {len(flat)} values for a shape of {size}")
    if spec.datatype == BYTES:  # JSON carries text: an image goes raw (binary_data_size)
        if not all(isinstance(v, str) for v in flat):
            raise BadRequest(f"input {name!r} is BYTES: its data must be strings")
        return as_bytes_array([v.encode() for v in flat])
    if spec.datatype == "BOOL":
        if not all(isinstance(v, bool) for v in flat):
            raise BadRequest(f"input {name!r} is BOOL: its data must be true or false")
    elif not all(isinstance(v, int | float) and not isinstance(v, bool) for v in flat):
        raise BadRequest(f"input {name!r} is {spec.datatype}: its data must be numbers")
    try:
        return np.asarray(flat, dtype=DTYPES[spec.datatype])
    except OverflowError as exc:
        raise BadRequest(f"input {name!r}: a value is out of {spec.datatype}'s range") from exc


def _flatten(data: Any) -> list[Any]:
    if not isinstance(data, list):
        return [data]
    out: list[Any] = []
    stack = [iter(data)]
    while stack:  # no recursion: a deep nesting is just long
        for v in stack[-1]:
            if isinstance(v, list):
                stack.append(iter(v))
                break
            out.append(v)
        else:
            stack.pop()
    return out


def _outputs(
    asked: Any, signature: Signature, params: dict[str, Any]
) -> tuple[list[str], set[str]]:
    names = signature.output_names()
    all_binary = params.get("binary_data_output") is True
    if asked is None:
        return names, set(names) if all_binary else set()
    if not isinstance(asked, list) or not asked:
        raise BadRequest('"outputs" must be a non-empty list of {"name": ...}')
    chosen: list[str] = []
    binary: set[str] = set()
    for k, item in enumerate(asked):
        item = _object(item, f"outputs[{k}]")
        name = item.get("name")
        if name not in names:
            raise BadRequest(f"outputs[{k}]: {name!r} is not an output; the model gives "
                             f"{', '.join(names)}")  # fmt: skip
        if name not in chosen:
            chosen.append(name)
        flag = _object(item.get("parameters"), f"outputs[{k}].parameters").get("binary_data")
        if flag is True or (flag is None and all_binary):
            binary.add(name)
    return chosen, binary


def encode(
    model: str,
    version: str,
    request: InferRequest,
    results: dict[str, npt.NDArray[Any]],
    signature: Signature,
) -> tuple[bytes, int | None]:
    """The answer's body, and the JSON header's length when raw tensors follow it."""
    types = {o.name: o.datatype for o in signature.outputs}
    outputs: list[dict[str, Any]] = []
    raw: list[bytes] = []
    for name in request.outputs:
        if types[name] == BYTES:
            values = np.asarray(results[name], dtype=object)
            out: dict[str, Any] = {"name": name, "datatype": BYTES, "shape": list(values.shape)}
            if name in request.binary:
                data = pack_bytes(list(values.reshape(-1)))
                out["parameters"] = {"binary_data_size": len(data)}
                raw.append(data)
            else:
                out["data"] = [v.decode("utf-8", "replace") for v in values.reshape(-1)]
            outputs.append(out)
            continue
        a = np.ascontiguousarray(results[name], dtype=DTYPES[types[name]])
        out = {"name": name, "datatype": types[name], "shape": list(a.shape)}
        if name in request.binary:
            data = a.tobytes()
            out["parameters"] = {"binary_data_size": len(data)}
            raw.append(data)
        else:
            out["data"] = a.reshape(-1).tolist()
        outputs.append(out)
    doc: dict[str, Any] = {"model_name": model, "model_version": version, "outputs": outputs}
    if request.id is not None:
        doc["id"] = request.id
    head = orjson.dumps(doc)
    if not raw:
        return head, None
    return head + b"".join(raw), len(head)

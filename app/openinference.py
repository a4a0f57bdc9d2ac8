"""The models the Open Inference Protocol serves, for both of its transports: HTTP/REST under
``/v2`` (``app/http/v2.py``) and gRPC (``app/grpc/``). Each transport parses its own wire format
into tensors; what a name means, what its model takes and gives, whether it is ready, and how
its tensors are answered is decided here once.

For every model the service loads there are three (``app/inference/tensors.py`` says what each
takes and gives): ``{name}``, the ONNX graph itself, served by the graph's own queue;
``{name}-keypoints``, a controller's landmarks and centroids answered as ``POST /predict``
answers them; and ``{name}-image``, one encoded frame and its objects, answered as
``POST /predict`` answers a frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import orjson

from app.errors import BadRequest, InvalidInput, ServiceError
from app.inference import tensors as oip
from app.inference.engine import LoadedModel
from app.observation import camera_in, objects_in
from app.observation import keypoints_request as checked_keypoints
from app.pipeline import ImageRequest, Pipeline
from app.schemas.requests import CameraIn, ObjectIn, PredictRequest
from app.state import ServiceState

SERVER_NAME = "mmitf"
EXTENSIONS = ["binary_tensor_data"]  # HTTP's; gRPC carries raw tensors in its messages


class NotFound(ServiceError):
    status = 404
    code = "not_found"


# the tensors of the keypoints and image kinds (the graphs' are the graphs' own)
KEYPOINTS_SIGNATURE = oip.Signature(
    (
        oip.TensorSpec("landmarks", "FP32", ("H", 21, 2)),
        oip.TensorSpec("centroids", "FP32", ("N", 2)),
        oip.TensorSpec("image_size", "INT32", (2,)),
    ),
    (
        oip.TensorSpec("scores", "FP32", ("H", "T")),
        oip.TensorSpec("probabilities", "FP32", ("H", "T")),
    ),
)


IMAGE_SIGNATURE = oip.Signature(
    (
        oip.TensorSpec("image", oip.BYTES, (1,)),  # one JPEG or PNG
        oip.TensorSpec("centroids", "FP32", ("N", 2), optional=True),  # these, or boxes, or
        oip.TensorSpec("boxes", "FP32", ("N", 4), optional=True),  # neither: the detector's
        # the 3D side (docs/depth.md): the camera (POST /predict's camera, as JSON), the depth
        # aligned with the image (metres, 0 or NaN: no reading; or a 16-bit PNG), and the
        # objects' positions (the answer's frame; with centroids or boxes, or alone)
        oip.TensorSpec("camera", oip.BYTES, (1,), optional=True),
        oip.TensorSpec("depth", "FP32", ("Y", "X"), optional=True, finite=False),
        oip.TensorSpec("depth_png", oip.BYTES, (1,), optional=True),
        oip.TensorSpec("positions", "FP32", ("N", 3), optional=True),
    ),
    (
        oip.TensorSpec("scores", "FP32", ("H", "T")),
        oip.TensorSpec("probabilities", "FP32", ("H", "T")),
        oip.TensorSpec("landmarks", "FP32", ("H", 21, 2)),  # each hand found, in pixels
        oip.TensorSpec("handedness", oip.BYTES, ("H",)),  # the person's own: Left or Right
        oip.TensorSpec("answer", oip.BYTES, (1,)),  # POST /predict's JSON answer, whole
        # with a camera, in the answer's frame (NaN where there is none, or without a camera):
        oip.TensorSpec("rays", "FP32", ("H", 6)),  # each hand's ray: origin, unit direction
        oip.TensorSpec("places", "FP32", ("H", 3)),  # where it meets the table
        oip.TensorSpec("positions", "FP32", ("N", 3)),  # each object's centre
    ),
)


Kind = Literal["graph", "keypoints", "image"]
SUFFIXES: dict[Kind, str] = {"keypoints": "-keypoints", "image": "-image"}
PLATFORMS: dict[Kind, str] = {"graph": "onnxruntime_onnx", "keypoints": "mmitf_keypoints",
                              "image": "mmitf_image"}  # fmt: skip
SIGNATURES = {"keypoints": KEYPOINTS_SIGNATURE, "image": IMAGE_SIGNATURE}


@dataclass(frozen=True)
class V2Model:
    """A name the protocol serves: the loaded model behind it, and which of its kinds."""

    name: str
    model: LoadedModel
    kind: Kind
    signature: oip.Signature

    @property
    def version(self) -> str:
        return self.model.version

    @property
    def platform(self) -> str:
        return PLATFORMS[self.kind]

    @property
    def tensors(self) -> bool:
        """Whether it is served by its graph's own queue (else by the scenes' queue)."""
        return self.kind == "graph"

    def metadata(self) -> dict[str, Any]:
        return oip.model_metadata(self.name, self.version, self.platform, self.signature)


def names(state: ServiceState) -> list[str]:
    """Every name served, sorted by model."""
    models = state.predictor.models if state.predictor is not None else {}
    return [n for m in sorted(models) for n in (m, *(m + s for s in SUFFIXES.values()))]


def resolve(state: ServiceState, name: str, version: str | None) -> V2Model:
    """What ``name`` (and ``version``, when given) means: 503 unless the service serves, 404
    for a name or version it does not."""
    predictor = state.serving().predictor
    kind: Kind = "graph"
    base = name
    if name not in predictor.models:
        for k, suffix in SUFFIXES.items():
            if name.endswith(suffix):
                base, kind = name[: -len(suffix)], k
    model = predictor.models.get(base)
    if model is None:
        raise NotFound(f"no model {name!r}; served: {', '.join(names(state))}")
    if version and version != model.version:
        raise NotFound(f"model {name!r} has version {model.version}, not {version!r}")
    sig = SIGNATURES[kind] if kind != "graph" else predictor.signatures[model.name]
    return V2Model(name, model, kind, sig)


async def infer(
    pipeline: Pipeline,
    target: V2Model,
    tensors: dict[str, np.ndarray[Any, Any]],
    deadline: float,
    gone: Any = None,
) -> tuple[dict[str, np.ndarray[Any, Any]], dict[str, Any] | None]:
    """The outputs for tensors already checked against ``target.signature``, and for the
    keypoints and image kinds ``POST /predict``'s answer they come from (a stream's events are
    made from it)."""
    if target.kind == "keypoints":
        req = keypoints_request(tensors)
        answer = await pipeline.predict_keypoints(req, target.model.name, deadline, gone)
        return outputs(target, answer, None), answer
    if target.kind == "image":
        data = tensors["image"].reshape(-1)[0]
        camera, depth = image_space(tensors)
        image = ImageRequest(data, image_objects(tensors), model=target.model.name,
                             camera=camera, depth=depth)  # fmt: skip
        answer = await pipeline.predict_image(image, deadline, gone)
        return outputs(target, answer, None), answer
    results, _ = await pipeline.predictor.infer_tensors(target.model.name, tensors, deadline, gone)
    return results, None


def outputs(
    target: V2Model, answer: dict[str, Any] | None, results: dict[str, np.ndarray[Any, Any]] | None
) -> dict[str, np.ndarray[Any, Any]]:
    """A model's outputs: a graph's ``results``; the keypoints and image kinds' from
    ``POST /predict``'s ``answer`` (the keypoints kind's are its first two)."""
    if target.kind == "graph":
        assert results is not None
        return results
    assert answer is not None
    made = answer_tensors(answer)
    return made if target.kind == "image" else {k: made[k] for k in ("scores", "probabilities")}


def keypoints_request(tensors: dict[str, np.ndarray[Any, Any]]) -> PredictRequest:
    """A controller's tensors as ``POST /predict``'s body, with its checks."""
    width, height = (int(v) for v in tensors["image_size"])
    doc = {
        "image": {"width": width, "height": height},
        "hands": [{"landmarks": lm} for lm in tensors["landmarks"].tolist()],
        "objects": [{"centroid": c} for c in tensors["centroids"].tolist()],
    }
    return checked_keypoints(doc)


def image_objects(tensors: dict[str, np.ndarray[Any, Any]]) -> list[ObjectIn] | None:
    """The objects an image request sends (its centroids or its boxes, and their positions; or
    positions alone), or ``None``: the detector's, where one is installed."""
    if "centroids" in tensors and "boxes" in tensors:
        raise BadRequest("give the objects as centroids or as boxes, not both")
    docs: list[dict[str, Any]] | None = None
    if "centroids" in tensors:
        docs = [{"centroid": c} for c in tensors["centroids"].tolist()]
    elif "boxes" in tensors:
        docs = [{"box": b} for b in tensors["boxes"].tolist()]
    if "positions" in tensors:
        at = tensors["positions"].tolist()
        docs = [{**d, "position": p} for d, p in zip(docs or [{}] * len(at), at, strict=True)]
    return None if docs is None else objects_in(docs)


def image_space(
    tensors: dict[str, np.ndarray[Any, Any]],
) -> tuple[CameraIn | None, bytes | np.ndarray[Any, Any] | None]:
    """An image request's camera (its JSON, checked) and depth (the PNG's bytes or the metres),
    where it sends them."""
    if "depth" in tensors and "depth_png" in tensors:
        raise BadRequest("give the depth as depth (metres) or as depth_png, not both")
    camera = None
    if "camera" in tensors:
        raw = tensors["camera"].reshape(-1)[0]
        try:
            doc = orjson.loads(raw)
        except orjson.JSONDecodeError as exc:
            raise InvalidInput(f"camera is not valid JSON: {exc}", code="invalid_camera") from exc
        camera = camera_in(doc)
    depth: bytes | np.ndarray[Any, Any] | None = None
    if "depth_png" in tensors:
        depth = bytes(tensors["depth_png"].reshape(-1)[0])
    elif "depth" in tensors:
        depth = tensors["depth"]
    return camera, depth


def answer_tensors(answer: dict[str, Any]) -> dict[str, np.ndarray[Any, Any]]:
    """``POST /predict``'s answer as the image model's outputs (the keypoints model's are the
    first two): each hand's scores and probabilities over the objects in their order, then "not
    pointing"; its landmarks and handedness; the answer itself, as JSON."""
    n, hands = len(answer["objects"]), answer["hands"]
    scores = np.zeros((len(hands), n + 1), dtype=np.float32)
    probs = np.zeros((len(hands), n + 1), dtype=np.float32)
    for h, hand in enumerate(hands):
        for ranked in hand["ranking"]:
            scores[h, ranked["index"]], probs[h, ranked["index"]] = (
                ranked["score"], ranked["probability"])  # fmt: skip
        scores[h, n], probs[h, n] = hand["no_object_score"], hand["no_object_probability"]
    landmarks = np.array([h["landmarks"] for h in hands], dtype=np.float32).reshape(-1, 21, 2)
    handedness = oip.as_bytes_array([(h["handedness"] or "").encode() for h in hands])
    rays = np.full((len(hands), 6), np.nan, dtype=np.float32)
    places = np.full((len(hands), 3), np.nan, dtype=np.float32)
    for h, hand in enumerate(hands):
        space = hand.get("space") or {}
        if (ray := space.get("ray")) is not None:
            rays[h] = [*ray["origin"], *ray["direction"]]
        if (place := space.get("pointed_place")) is not None:
            places[h] = place["point"]
    positions = np.full((n, 3), np.nan, dtype=np.float32)
    for i, o in enumerate(answer["objects"]):
        if o.get("position") is not None:
            positions[i] = o["position"]
    return {
        "scores": scores,
        "probabilities": probs,
        "landmarks": landmarks,
        "handedness": handedness,
        "answer": oip.as_bytes_array([orjson.dumps(answer)]),
        "rays": rays,
        "places": places,
        "positions": positions,
    }

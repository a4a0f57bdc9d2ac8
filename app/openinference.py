"""The models the Open Inference Protocol serves, for both of its transports: HTTP/REST under
``/v2`` (``app/http/v2.py``) and gRPC (``app/grpc/``). Each transport parses its own wire format
into tensors; what a name means, what its model takes and gives, whether it is ready, and how
its tensors are answered is decided here once.

For every model the service loads there are two (``app/inference/tensors.py`` says what each
takes and gives): ``{name}``, the ONNX graph itself, served by the graph's own queue, and
``{name}-keypoints``, a controller's landmarks and centroids answered as ``POST /predict``
answers them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import ValidationError

from app.errors import InvalidInput, ServiceError, _describe
from app.inference import tensors as oip
from app.inference.engine import LoadedModel
from app.pipeline import Pipeline
from app.schemas import PredictRequest
from app.state import ServiceState

SERVER_NAME = "mmitf"
EXTENSIONS = ["binary_tensor_data"]  # HTTP's; gRPC carries raw tensors in its messages


class NotFound(ServiceError):
    status = 404
    code = "not_found"


@dataclass(frozen=True)
class V2Model:
    """A name the protocol serves: the loaded model behind it, and which of its kinds."""

    name: str
    model: LoadedModel
    keypoints: bool
    signature: oip.Signature

    @property
    def version(self) -> str:
        return self.model.version

    @property
    def platform(self) -> str:
        return "mmitf_keypoints" if self.keypoints else "onnxruntime_onnx"

    def metadata(self) -> dict[str, Any]:
        return oip.model_metadata(self.name, self.version, self.platform, self.signature)


def names(state: ServiceState) -> list[str]:
    """Every name served, sorted by model."""
    models = state.predictor.models if state.predictor is not None else {}
    return [n for m in sorted(models) for n in (m, m + oip.KEYPOINTS_SUFFIX)]


def resolve(state: ServiceState, name: str, version: str | None) -> V2Model:
    """What ``name`` (and ``version``, when given) means: 503 unless the service serves, 404
    for a name or version it does not."""
    predictor = state.serving().predictor
    base, keypoints = name, False
    if name not in predictor.models and name.endswith(oip.KEYPOINTS_SUFFIX):
        base, keypoints = name[: -len(oip.KEYPOINTS_SUFFIX)], True
    model = predictor.models.get(base)
    if model is None:
        raise NotFound(f"no model {name!r}; served: {', '.join(names(state))}")
    if version and version != model.version:
        raise NotFound(f"model {name!r} has version {model.version}, not {version!r}")
    sig = oip.KEYPOINTS_SIGNATURE if keypoints else predictor.signatures[model.name]
    return V2Model(name, model, keypoints, sig)


async def infer(
    pipeline: Pipeline,
    target: V2Model,
    tensors: dict[str, np.ndarray[Any, Any]],
    deadline: float,
    gone: Any = None,
) -> dict[str, np.ndarray[Any, Any]]:
    """The outputs for tensors already checked against ``target.signature``."""
    if target.keypoints:
        return await _keypoints(pipeline, target.model, tensors, deadline, gone)
    results, _ = await pipeline.predictor.infer_tensors(target.model.name, tensors, deadline, gone)
    return results


async def _keypoints(
    pipeline: Pipeline,
    model: LoadedModel,
    tensors: dict[str, np.ndarray[Any, Any]],
    deadline: float,
    gone: Any,
) -> dict[str, np.ndarray[Any, Any]]:
    """``/predict``'s checks and answer for a controller's tensors: each hand's scores and
    probabilities over the objects in their order, then "not pointing"."""
    width, height = (int(v) for v in tensors["image_size"])
    doc = {
        "image": {"width": width, "height": height},
        "hands": [{"landmarks": lm} for lm in tensors["landmarks"].tolist()],
        "objects": [{"centroid": c} for c in tensors["centroids"].tolist()],
    }
    try:
        req = PredictRequest.model_validate(doc)
    except ValidationError as exc:
        raise InvalidInput(_describe(exc.errors())) from exc
    scene = pipeline.keypoints_scene(req)
    scored, _ = await pipeline.predictor.score(model.name, scene, deadline, gone)
    tokens = len(scene.objects) + 1
    scores = np.array([h.scores for h in scored], dtype=np.float32).reshape(-1, tokens)
    probs = np.array([h.probabilities for h in scored], dtype=np.float32).reshape(-1, tokens)
    return {"scores": scores, "probabilities": probs}

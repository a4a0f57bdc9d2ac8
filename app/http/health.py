"""Liveness, readiness and what the service serves."""

from __future__ import annotations

from fastapi import APIRouter, Response

from app.depth.camera import FOCAL_SHARE
from app.depth.depthmap import MAX_M, MIN_M
from app.depth.ray import DEFAULT_LINE, LINES
from app.depth.space import RAY_ERROR_DEG
from app.http.deps import StateDep
from app.schemas.info import (
    BatchingInfo,
    HandsInfo,
    InfoResponse,
    LimitsInfo,
    ObjectsInfo,
    ProvidersInfo,
    ServedModel,
    SpaceInfo,
    StreamInfo,
)
from app.state import ServiceState

router = APIRouter(tags=["health"])


@router.get("/healthz")
async def healthz() -> dict[str, str]:
    """Live: 200 while the process serves."""
    return {"status": "ok"}


@router.get(
    "/readyz", responses={503: {"description": "starting, degraded (see reason) or draining"}}
)
async def readyz(state: StateDep, response: Response) -> dict[str, str]:
    """Ready: 200 once the models are loaded and the queues run; 503 before, while draining,
    and while inference stalls or fails (``degraded``, with the ``reason``)."""
    if state.status == "degraded" and state.predictor is not None:
        await state.predictor.recheck()  # it may serve again (at most once a second)
    status = state.status
    if status != "ready":
        response.status_code = 503
        response.headers["Retry-After"] = "1"
    trouble = state.trouble if status == "degraded" else None
    return {"status": status, "reason": trouble} if trouble else {"status": status}


def _objects(state: ServiceState) -> ObjectsInfo:
    finder = state.objects
    detector = finder.detector if finder is not None else None
    if detector is None:
        return ObjectsInfo(
            detector=None,
            note=finder.status if finder is not None else "the service is starting",
        )
    return ObjectsInfo(
        detector=detector.name,
        note=finder.status if finder is not None else "",
        queries=list(detector.queries),
        threshold=detector.threshold,
        input_size=detector.size,
    )


@router.get("/info")
async def info(state: StateDep) -> InfoResponse:
    """The models (name, version, config, evaluation figures) and the limits a client meets."""
    s = state.settings
    models = {}
    if state.predictor is not None:
        for name, m in state.predictor.models.items():
            models[name] = ServedModel(
                file=m.file,
                version=m.version,
                sha256=m.entry["sha256"],
                inputs=[i["name"] for i in m.entry.get("inputs", [])],
                providers=m.engine.session.get_providers(),
                config=m.entry.get("config"),
                parameters=m.entry.get("parameters"),
                temperature=m.temperature,
                calibration=m.entry.get("calibration"),
                evaluation=m.entry.get("evaluation"),
            )
    import onnxruntime as ort

    return InfoResponse(
        status=state.status,
        execution_providers=ProvidersInfo(
            requested=s.execution_providers, available=ort.get_available_providers()
        ),
        default_model=s.default_model,
        models=models,
        hands=HandsInfo(
            models=state.hands.files if state.hands is not None else [],
            providers=state.hands.providers if state.hands is not None else [],
            max_hands=s.max_hands,
            handedness="the person's own hand, as they would name it",
        ),
        objects=_objects(state),
        # the settings of the same names
        limits=LimitsInfo.model_validate(s, from_attributes=True),
        batching=BatchingInfo.model_validate(s, from_attributes=True),
        stream=StreamInfo(
            max_streams=s.max_streams,
            tracking=s.stream_tracking,
            backlog=s.stream_backlog,
            palm_every=s.stream_palm_every,
        ),
        space=SpaceInfo(
            lines=list(LINES),
            default_line=DEFAULT_LINE,
            depth_range_m=(MIN_M, MAX_M),
            focal_share=FOCAL_SHARE,
            ray_error_deg=RAY_ERROR_DEG,
        ),
    )

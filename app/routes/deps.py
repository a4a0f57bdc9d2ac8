"""Dependencies shared by the routes (``Annotated`` aliases, as in FastAPI's project template)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from app.errors import Unavailable
from app.pipeline import Pipeline
from app.state import ServiceState


async def get_state(request: Request) -> ServiceState:
    state: ServiceState = request.app.state.service
    return state


StateDep = Annotated[ServiceState, Depends(get_state)]


def ready_pipeline(state: ServiceState) -> Pipeline:
    """The pipeline, or a 503 while the service starts or drains."""
    if state.draining:
        raise Unavailable("the service is shutting down", code="draining", retry_after_s=2)
    if not state.ready or state.pipeline is None:
        raise Unavailable("the service is starting: models are loading", code="not_ready")
    return state.pipeline


async def get_pipeline(state: StateDep) -> Pipeline:
    return ready_pipeline(state)


PipelineDep = Annotated[Pipeline, Depends(get_pipeline)]


def serving(request: Request) -> tuple[ServiceState, Pipeline]:
    """What ``get_state`` and ``get_pipeline`` give, called directly: for ``POST /predict`` (and
    the benchmark routes measured against it), where FastAPI's dependency resolution costs
    ≈28 µs a request (a bare ASGI call of the ceiling route: 254 against 226 µs)."""
    state: ServiceState = request.app.state.service
    return state, ready_pipeline(state)

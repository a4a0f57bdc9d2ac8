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


def serving(request: Request) -> tuple[ServiceState, Pipeline]:
    """The state and the ready pipeline, called directly rather than declared as dependencies:
    for ``POST /predict`` (and the benchmark routes measured against it), where FastAPI's
    dependency resolution is a measurable share of a request (``bench/overheads.py``)."""
    state: ServiceState = request.app.state.service
    return state, ready_pipeline(state)

"""Dependencies shared by the routes (``Annotated`` aliases, as in FastAPI's project template)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from app.state import ServiceState


async def get_state(request: Request) -> ServiceState:
    state: ServiceState = request.app.state.service
    return state


StateDep = Annotated[ServiceState, Depends(get_state)]


def state_of(request: Request) -> ServiceState:
    """The service's state, read directly rather than declared as a dependency: for the routes
    a robot calls at video rates (``POST /predict``, the V2 infer), where FastAPI's dependency
    resolution is a measurable share of a request (``bench/overheads.py``)."""
    state: ServiceState = request.app.state.service
    return state

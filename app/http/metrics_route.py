"""Prometheus text at /metrics itself (a mounted ASGI app would answer 307 to /metrics/)."""

from __future__ import annotations

from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST

from app.http.deps import StateDep

router = APIRouter(tags=["metrics"])


@router.get("/metrics", response_class=Response, responses={200: {"content": {"text/plain": {}}}})
async def metrics(state: StateDep) -> Response:
    """Request counts and latencies, queue depth and wait, batch sizes, inference and detector
    times, stream frames dropped, rejections by reason."""
    return Response(state.metrics.render(), media_type=CONTENT_TYPE_LATEST)

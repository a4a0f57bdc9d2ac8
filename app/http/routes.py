"""The HTTP and websocket routes, one module per resource, gathered here."""

from __future__ import annotations

from fastapi import APIRouter

from app.http import demo, health, metrics_route, predict, stream, v2

api_router = APIRouter()
api_router.include_router(predict.router)
api_router.include_router(stream.router)
api_router.include_router(health.router)
api_router.include_router(metrics_route.router)
api_router.include_router(demo.router)
api_router.include_router(v2.router)

"""The HTTP and websocket routes, one module per resource, gathered here."""

from __future__ import annotations

from fastapi import APIRouter

from app.routes import demo, health, metrics, predict, stream

api_router = APIRouter()
api_router.include_router(predict.router)
api_router.include_router(stream.router)
api_router.include_router(health.router)
api_router.include_router(metrics.router)
api_router.include_router(demo.router)

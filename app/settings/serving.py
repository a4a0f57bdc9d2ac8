"""The settings of serving itself: where it listens, its streams and drain, and who may call it."""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode


class ServingSettings(BaseSettings):
    # serving
    host: str = Field("0.0.0.0", description="address to listen on")
    port: int = Field(8000, ge=0, le=65535, description="port to listen on")
    grpc_port: int = Field(
        8001,
        ge=0,
        le=65535,
        description="the gRPC port (the Open Inference Protocol with streaming, health, "
        "reflection: docs/api.md; the grpc extra), on MMITF_HOST; 0: off. Without grpcio the "
        "default is off with a warning, and a port set on purpose stops the start",
    )
    backlog: int = Field(
        2048,
        ge=1,
        description="connections the listener holds before they are accepted (uvicorn's backlog)",
    )
    keep_alive_s: int = Field(
        5,
        ge=1,
        description="how long an idle HTTP connection stays open (uvicorn's timeout_keep_alive)",
    )
    limit_concurrency: int | None = Field(
        None,
        ge=1,
        description="connections and requests at once, past which uvicorn itself "
        "answers 503 (plain text, without Retry-After); unset, the default: no such limit, the "
        "batching queue's admission refuses first, with Retry-After",
    )
    log_level: str = Field("info", description="uvicorn's and the service's log level")
    log_format: Literal["text", "json"] = Field(
        "text",
        description="text, or json: one JSON object a line (time, level, logger, message, "
        "request_id), for log shippers",
    )
    otel: bool = Field(
        False,
        description="FastAPI's native OpenTelemetry spans, metrics and logs, through the global "
        "providers (FASTAPI_OTEL_AUTO_CONFIGURE=true sets them up from OTEL_* variables); off, "
        "a request does not look for them. Every request passes FastAPI's routing, so each "
        "span is named by its route",
    )

    # who may call it (app/access.py)
    api_keys: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="API keys, comma-separated or a JSON list (set, every path but the open "
        "ones needs one: `Authorization: Bearer <key>` or `X-API-Key`); empty: no keys",
    )
    api_keys_file: Path | None = Field(
        None,
        description="a file of accepted keys' sha256 digests, one a line as `name:hex` or "
        "`hex` (`printf %s KEY | sha256sum`), beside or instead of MMITF_API_KEYS",
    )
    open_probes: bool = Field(
        True,
        description="with keys set, the probes need none: /healthz, /readyz, /v2/health/*, and "
        "over gRPC the health service, ServerLive and ServerReady",
    )
    open_metrics: bool = Field(True, description="with keys set, /metrics needs none")
    demo: bool = Field(
        True, description="serve the live demo page at /demo (its files need no key)"
    )
    rate_limit: float = Field(
        0.0,
        ge=0,
        description="requests a second per client (its key; without keys its address, the same "
        "over HTTP and gRPC: docs/operations.md), every HTTP request, gRPC call and stream "
        "opened counted; beyond it: 429 (gRPC: RESOURCE_EXHAUSTED) with Retry-After (0: none)",
    )
    rate_burst: float = Field(
        20.0, ge=1, description="requests a key may send at once above MMITF_RATE_LIMIT"
    )
    trusted_proxies: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="addresses or networks (comma-separated or a JSON list) of proxies in front "
        "of the service; a request from one is the client's whose address it forwards in "
        "X-Forwarded-For, for the rate and stream limits (empty: none trusted, every client is "
        "the address it connects from)",
    )
    streams_per_key: int = Field(
        0,
        ge=0,
        description="streams open at once per client (its key, else its address), websockets "
        "and gRPC streams together; one more is refused with 429, a websocket closed with 1013 "
        "(0: only MMITF_MAX_STREAMS)",
    )
    cors_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="origins a browser page may call the service from (comma-separated or a "
        "JSON list; `*` any); empty, the default: no CORS headers",
    )

    @field_validator("trusted_proxies")
    @classmethod
    def _networks(cls, value: list[str]) -> list[str]:
        for entry in value:
            try:
                ipaddress.ip_network(entry, strict=False)
            except ValueError as exc:
                raise ValueError(f"{entry!r} is not an address or network: {exc}") from exc
        return value

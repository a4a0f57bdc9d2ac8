"""The service's settings: one class, every field also an ``MMITF_*`` environment variable."""

from __future__ import annotations

import ipaddress
import json
import sys
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from app.inference.engine import ModelName
from app.vision.decode import MAX_PIXELS_CAP
from app.vision.objects import DEFAULT_QUERIES


def default_weights_dir() -> Path:
    """The shipped weights: a checkout's ``weights/`` beside the package, else the installed copy.

    ``pip install .`` puts them into ``<prefix>/share/mmitf/weights`` (pyproject.toml's data-files);
    an editable install or a checkout reads the repository's own folder.
    """
    checkout = Path(__file__).resolve().parents[1] / "weights"
    installed = Path(sys.prefix) / "share" / "mmitf" / "weights"
    for folder in (checkout, installed):
        if (folder / "manifest.json").is_file():
            return folder
    return checkout


DEFAULT_WEIGHTS = default_weights_dir()


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="MMITF_", env_ignore_empty=True, extra="ignore")

    # models
    weights_dir: Path = Field(DEFAULT_WEIGHTS, description="folder of the ONNX files and manifest")
    default_model: ModelName | None = Field(
        None,
        description="the model of requests that name none (default: the weights' manifest's "
        "default)",
    )
    intra_op_threads: int = Field(1, ge=1, description="ONNX Runtime threads per session")
    graph_optimization: bool = Field(True, description="ONNX Runtime's graph optimisations")
    execution_providers: Annotated[list[str], NoDecode] = Field(
        ["auto"],
        description="ONNX Runtime's execution providers, in order, comma-separated: auto "
        "(TensorRT and CUDA where the installed onnxruntime has them), tensorrt, cuda, cpu, or "
        "ONNX Runtime's own names; the CPU always runs what the others do not take, and one "
        "that is not installed stops the start with what to install. /info reports those "
        "requested, those available and each model's session's own",
    )

    # the batching queue
    max_batch_size: int = Field(64, ge=1, description="hands per batch")
    max_wait_ms: float = Field(
        4.0,
        ge=0,
        description="under load (requests came while the last batch ran), a batch gives the "
        "event loop turns for more to join while they keep arriving, and stops after twelve "
        "turns that bring none, at MMITF_MAX_BATCH_SIZE, or this long after its first request "
        'came (docs/operations.md, "The batching queue"; 0: a batch is whatever waits when '
        "the engine frees)",
    )
    max_queue: int = Field(1024, ge=1, description="hands waiting; beyond this: 503")
    max_queue_wait_ms: float = Field(
        250,
        ge=0,
        description="admission: a request whose expected wait (the event loop's measured lag, "
        "and beyond one batch the hands ahead of it times the measured cost per hand) is longer "
        "than this, or than its own deadline, is refused at once with 503 and Retry-After, so "
        "that it can go elsewhere instead of waiting (0: only the deadline counts)",
    )
    stall_s: float = Field(
        5.0,
        gt=0,
        description="a model batch running longer than this makes /readyz answer 503 and new "
        "requests get 503 at once, until it ends",
    )
    max_image_queue: int = Field(
        64,
        ge=1,
        description="requests' images waiting to be decoded, and apart for the object "
        "detector; beyond this: 503 (the hand models' queues are bounded by MMITF_MAX_QUEUE)",
    )
    deadline_ms: float = Field(
        2000,
        gt=0,
        description="a request's deadline when it brings none (X-Request-Deadline-Ms, a gRPC "
        "deadline, the Open Inference Protocol's parameters.timeout): docs/api.md",
    )
    drain_s: float = Field(10.0, ge=0, description="how long queued work may take on shutdown")

    # input limits
    max_body_bytes: int = Field(
        10 * 1024 * 1024, ge=1024, description="bytes per request body or stream message"
    )
    max_image_pixels: int = Field(
        4096 * 4096, ge=1, le=MAX_PIXELS_CAP, description="pixels per image (width x height)"
    )
    max_image_side: int = Field(8192, ge=16, description="pixels per image side")
    max_hands: int = Field(4, ge=1, le=16, description="hands per frame, found or sent")
    max_objects: int = Field(63, ge=1, le=255, description="objects per frame (T = objects + 1)")
    coordinate_margin: float = Field(
        0.25,
        ge=0,
        description="how far outside the image (share of its size) a point sent by the client, "
        "or an object's centroid, may lie (the landmarks MediaPipe finds in a frame may lie "
        "further out: a hand partly out of the frame)",
    )

    # hands in images (MediaPipe's hand models, exported to ONNX: app/hands/)
    hands_dir: Path = Field(
        DEFAULT_WEIGHTS / "hands",
        description="folder of the hand models and their manifest (`mmitf hands export`)",
    )
    hand_max_batch_size: int = Field(
        16,
        ge=1,
        le=256,
        description="frames per palm detector run, hand crops per landmark model run",
    )
    decode_threads: int = Field(
        2, ge=1, le=64, description="threads that decode requests' and streams' frames"
    )
    hand_min_confidence: float = Field(
        0.3, ge=0, le=1, description="the palm detector's lowest score kept"
    )
    hand_model_complexity: int = Field(
        1,
        ge=0,
        le=1,
        description="MediaPipe's hand models: 1 full, 0 lite (faster, its finger direction a "
        "few degrees off the full model's; docs/benchmarks.md)",
    )
    stream_tracking: bool = Field(
        True,
        description="a stream follows its hands from frame to frame (the landmark model on the "
        "region of the last frame's landmarks)",
    )
    stream_palm_every: int = Field(
        3,
        ge=1,
        le=30,
        description="while a stream tracks a hand, MediaPipe's palm detector looks for more on "
        "every this-many-th frame only, and with none tracked on every frame (1: every frame, "
        "MediaPipe's own way); a hand that joins a tracked one is found up to this minus one "
        "frames late",
    )
    max_streams: int = Field(
        16,
        ge=1,
        le=1024,
        description="streams open at once, websockets and gRPC ModelStreamInfer calls together; "
        "a websocket beyond is closed with 1013 (try again later), a gRPC stream refused with "
        "RESOURCE_EXHAUSTED",
    )
    stream_backlog: int = Field(
        3,
        ge=1,
        le=30,
        description="frames a stream keeps waiting while it keeps up with its client on average, "
        "so that a burst or a stall of the machine costs no frame (1: only the newest ever waits; "
        "a stream that falls behind always keeps only the newest)",
    )
    stream_max_rate: float = Field(
        240.0,
        gt=0,
        description="messages a second a stream may send, in bursts of a quarter second's; "
        "those beyond are dropped unread (counted in the next answer's `dropped`), and a "
        "stream that sends over twice this for a second is ended (a websocket closed with "
        "1008, a gRPC stream with RESOURCE_EXHAUSTED): one client cannot take the event loop "
        "from the others",
    )
    stream_ping_s: float = Field(
        20.0,
        gt=0,
        description="a websocket is pinged this often, and closed (1011) when its pong takes "
        "longer than this: a half-open connection (a client gone without a close) gives back "
        "its place among MMITF_MAX_STREAMS",
    )

    # objects in images (OWLv2 exported to ONNX: `mmitf detector export` / `fetch`)
    detector_dir: Path = Field(
        DEFAULT_WEIGHTS / "detector", description="folder of the exported object detector"
    )
    detector_model: str = Field(
        "google/owlv2-base-patch16-ensemble",
        description="checkpoint `mmitf detector export` reads: a folder, or a model id already in "
        "the local Hugging Face cache",
    )
    detector_queries: list[str] | None = Field(
        None,
        description="what the detector looks for (JSON list; default: the list embedded at "
        f"export, {', '.join(DEFAULT_QUERIES)}); a request may send its own",
    )
    detector_threshold: float = Field(0.1, ge=0, le=1, description="lowest box score kept")
    detector_iou: float = Field(0.3, ge=0, le=1, description="class-aware NMS overlap")
    detector_threads: int = Field(1, ge=1, description="ONNX Runtime threads for the detector")
    detector_int8: bool = Field(
        False, description="serve the int8 image graph (`mmitf detector export --int8`)"
    )
    detector_refresh_s: float = Field(
        30.0, ge=0, description="re-detect a stream's or scene's objects this often (0: never)"
    )
    detector_change_threshold: float = Field(
        0.01,
        ge=0,
        le=1,
        description="re-detect when more than this share of the image outside the hands has "
        "changed (see app/vision/detection_cache.py; 0: never)",
    )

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

    @field_validator(
        "api_keys", "cors_origins", "execution_providers", "trusted_proxies", mode="before"
    )
    @classmethod
    def _comma_separated(cls, value: object) -> object:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                return json.loads(text)
            return [v.strip() for v in text.split(",") if v.strip()]
        return value

    @field_validator("trusted_proxies")
    @classmethod
    def _networks(cls, value: list[str]) -> list[str]:
        for entry in value:
            try:
                ipaddress.ip_network(entry, strict=False)
            except ValueError as exc:
                raise ValueError(f"{entry!r} is not an address or network: {exc}") from exc
        return value

    bench_routes: bool = Field(False, description="the load benchmark's extra routes")


def settings_table() -> str:
    """Every setting as ``docs/operations.md``'s table shows it (``python scripts/dump_settings.py``
    writes it there; a test fails when the two differ): its variable, default and description."""

    def shown(value: object) -> str:
        if value is None or value == []:
            return "–"
        if isinstance(value, Path):
            value = value.relative_to(DEFAULT_WEIGHTS.parent) if value.is_relative_to(
                DEFAULT_WEIGHTS.parent) else value  # fmt: skip
        if isinstance(value, bool):
            value = str(value).lower()
        if isinstance(value, list):
            value = ",".join(map(str, value))
        return f"`{value}`"

    rows = ["| variable | default | what |", "|---|---|---|"]
    for name, field in Settings.model_fields.items():
        default = field.get_default(call_default_factory=True)
        what = (field.description or "").replace("|", "\\|")
        rows.append(f"| `MMITF_{name.upper()}` | {shown(default)} | {what} |")
    return "\n".join(rows) + "\n"


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings, read once from the environment (tests override the dependency)."""
    return Settings()

"""The settings of the image side: the hand models and the object detector."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings

from app.settings.inference import DEFAULT_WEIGHTS
from app.vision.objects import DEFAULT_QUERIES


class ImageSettings(BaseSettings):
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

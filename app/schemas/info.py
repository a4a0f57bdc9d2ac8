"""``GET /info``: what the service serves and the limits a client meets."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field

from app.depth.ray import Line


class ServedModel(BaseModel):
    file: str
    version: str
    sha256: str
    inputs: list[str] = Field(default_factory=list, description="the model file's input tensors")
    providers: list[str] = Field(
        default_factory=list,
        description="the ONNX Runtime execution providers its session runs on, in order",
    )
    config: dict[str, Any] | None = None
    parameters: int | None = None
    temperature: float = Field(
        description="the calibration's temperature: probability = softmax(logits / temperature)"
    )
    calibration: dict[str, Any] | None = Field(
        None, description="how the temperature was fitted (null: not calibrated, temperature 1)"
    )
    evaluation: dict[str, Any] | None = None


class HandsInfo(BaseModel):
    # MediaPipe's palm detector and hand landmark model, on ONNX Runtime (MMITF_HANDS_DIR)
    models: list[str]
    # their ONNX Runtime execution providers (MMITF_EXECUTION_PROVIDERS, as the models')
    providers: list[str]
    max_hands: int
    handedness: str


class ObjectsInfo(BaseModel):
    detector: str | None = Field(description="the installed object detector; null when none is")
    note: str = Field(description="what to do when there is none, or its status")
    queries: list[str] | None = None
    threshold: float | None = None
    input_size: int | None = None


class LimitsInfo(BaseModel):
    max_body_bytes: int
    max_image_pixels: int
    max_image_side: int
    max_hands: int
    max_objects: int
    coordinate_margin: float


class BatchingInfo(BaseModel):
    max_batch_size: int
    max_wait_ms: float
    max_queue: int
    max_image_queue: int
    deadline_ms: float


class StreamInfo(BaseModel):
    max_streams: int
    tracking: bool
    backlog: int
    palm_every: int = Field(
        description="while a hand is tracked, the palm detector looks for more every this many "
        "frames (MMITF_STREAM_PALM_EVERY)"
    )


class SpaceInfo(BaseModel):
    """What answers in metres take and give (``docs/depth.md``)."""

    lines: list[Line] = Field(description="the finger lines a ray may run along (camera.line)")
    default_line: Line
    depth_range_m: tuple[float, float] = Field(description="readings outside are no reading")
    focal_share: tuple[float, float] = Field(
        description="fx and fy must lie between these times the frame's longer side"
    )
    ray_error_deg: float = Field(description="the ray's error a pointed place's spread is for")


class ProvidersInfo(BaseModel):
    requested: list[str] = Field(description="MMITF_EXECUTION_PROVIDERS")
    available: list[str] = Field(description="those the installed onnxruntime has")


class InfoResponse(BaseModel):
    """``GET /info``: what the service serves and the limits a client meets."""

    status: str
    default_model: str
    models: dict[str, ServedModel]
    hands: HandsInfo
    objects: ObjectsInfo
    limits: LimitsInfo
    batching: BatchingInfo
    stream: StreamInfo
    space: SpaceInfo
    execution_providers: ProvidersInfo

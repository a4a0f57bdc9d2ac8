"""The settings of the models, their batching queue and the limits on what a request holds."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

from pydantic import Field
from pydantic_settings import BaseSettings, NoDecode

from app.inference.engine import ModelName
from app.vision.decode import MAX_PIXELS_CAP


def default_weights_dir() -> Path:
    """The shipped weights: a checkout's ``weights/`` beside the package, else the installed copy.

    ``pip install .`` puts them into ``<prefix>/share/mmitf/weights`` (pyproject.toml's data-files);
    an editable install or a checkout reads the repository's own folder.
    """
    checkout = Path(__file__).resolve().parents[2] / "weights"
    installed = Path(sys.prefix) / "share" / "mmitf" / "weights"
    for folder in (checkout, installed):
        if (folder / "manifest.json").is_file():
            return folder
    return checkout


DEFAULT_WEIGHTS = default_weights_dir()


class InferenceSettings(BaseSettings):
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

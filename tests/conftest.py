"""The fixtures the test modules share (what they share that is not a fixture is
``tests/helpers.py``)."""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Iterator
from typing import Any

import pytest

from .helpers import HAND_SHAPES, ROOT, TABLETOP, need, settings

# the client package (client/, installable on its own), tested from its source
sys.path.insert(0, str(ROOT / "client"))
# the services the tests start (subprocesses inherit this) serve no gRPC port unless a test gives
# one (tests/test_grpc.py): several run at once, and all would want 8001
os.environ["MMITF_GRPC_PORT"] = "0"


@pytest.fixture(scope="module")
def client() -> Iterator[Any]:
    """The app on the shipped weights, in process (its lifespan entered), at most 2 MP an image."""
    from fastapi.testclient import TestClient

    from app.main import create_app

    with TestClient(create_app(settings(max_image_pixels=2_000_000))) as c:
        yield c


@pytest.fixture(scope="session")
def annotations() -> dict[str, Any]:
    """The tabletop frames' objects (boxes, labels) and targets, by frame."""
    need(TABLETOP)
    notes: dict[str, Any] = json.loads((TABLETOP / "annotations.json").read_text())
    return notes


@pytest.fixture(scope="session")
def cubes(annotations: dict[str, Any]) -> list[dict[str, Any]]:
    """frame1.jpg's objects, as a request sends them."""
    return [{"label": o["label"], "box": o["box"]} for o in annotations["frame1.jpg"]["objects"]]


@pytest.fixture(scope="session")
def hand_shapes() -> Any:
    need(HAND_SHAPES)
    from model_export.shapes import HandShapes

    return HandShapes.load(HAND_SHAPES)

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# the client package (client/, installable on its own), tested from its source
sys.path.insert(0, str(ROOT / "client"))
SHARED_DATA = ROOT.parent / "shared" / "data"
HAND_SHAPES = SHARED_DATA / "hand_shapes"
TABLETOP = SHARED_DATA / "images" / "tabletop"
HAND_PHOTOS = SHARED_DATA / "images" / "hands"
# the services the tests start (subprocesses inherit this) serve no gRPC port unless a test gives
# one (tests/test_grpc.py): several run at once, and all would want 8001
os.environ["MMITF_GRPC_PORT"] = "0"


def need(path: Path) -> None:
    """Skip the calling test when a folder of ../shared/data is absent (outside this workplace)."""
    if not path.exists():
        pytest.skip(f"{path} is absent: the real data lives in ../shared/data beside the repo")


@pytest.fixture(scope="session")
def hand_shapes():
    need(HAND_SHAPES)
    from model_export.shapes import HandShapes

    return HandShapes.load(HAND_SHAPES)

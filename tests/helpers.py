"""What the tests share that is not a fixture (the fixtures are ``conftest.py``'s): the folders
they read, a pointing hand and a request made of it, a running ``mmitf serve``, and small
helpers. No test module imports another; each imports what it shares from here."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
WEIGHTS = ROOT / "weights"
DEFAULT_MODEL = json.loads((WEIGHTS / "manifest.json").read_text())["default"]
STAND_IN_PHOTOS = ROOT / "tests" / "data" / "hand_photos"  # the committed synthetic photos
MEDIAPIPE_REFERENCE = ROOT / "tests" / "data" / "mediapipe_landmarks.json"
# the real data beside the repo (../shared/data; MMITF_TEST_SHARED_DATA names another place, a
# missing one to see every test that reads it skip): tests that read it skip without it (need)
SHARED_DATA = Path(os.environ.get("MMITF_TEST_SHARED_DATA", ROOT.parent / "shared" / "data"))
HAND_SHAPES = SHARED_DATA / "hand_shapes"
IMAGES = SHARED_DATA / "images"
TABLETOP = IMAGES / "tabletop"
HAND_PHOTOS = IMAGES / "hands"


def need(path: Path) -> None:
    """Skip the calling test when a folder of ../shared/data is absent (outside this workplace)."""
    if not path.exists():
        pytest.skip(f"{path} is absent: the real data lives in ../shared/data beside the repo")


def settings(**kw: Any) -> Settings:
    """The service's settings on the shipped weights."""
    return Settings(weights_dir=WEIGHTS, **kw)


# ----------------------------------------------------------------------------- requests


def pointing_hand() -> list[list[float]]:
    """A hand pointing straight down the image from (300, 200): index tip at (300, 330)."""
    lm = np.zeros((21, 2))
    lm[0] = [300, 200]
    for j, (dx, dy) in enumerate([(20, 20), (30, 40), (32, 60), (30, 75)], start=1):
        lm[j] = [300 + dx, 200 + dy]
    for k, j in enumerate([5, 6, 7, 8]):
        lm[j] = [300, 270 + 20 * k]
    for f, x in enumerate([290, 280, 270]):
        base = 9 + 4 * f
        lm[base] = [x, 265]
        lm[base + 1 : base + 4] = [[x, 285], [x + 2, 280], [x + 3, 270]]
    return lm.tolist()


def body(**kw: Any) -> dict[str, Any]:
    """A keypoints request (``POST /predict``'s JSON body): the pointing hand, an object below
    its finger and one aside."""
    b: dict[str, Any] = {
        "image": {"width": 640, "height": 480},
        "hands": [{"landmarks": pointing_hand(), "handedness": "Right"}],
        "objects": [
            {"label": "below", "centroid": [300, 420]},
            {"label": "aside", "box": [500, 100, 560, 160]},
        ],
    }
    b.update(kw)
    return b


def error_of(r: Any) -> tuple[int, str]:
    """An HTTP error answer's status and code, its body checked to be the service's error."""
    payload = r.json()
    assert set(payload) == {"error"}
    assert set(payload["error"]) == {"code", "message", "request_id"}
    return int(r.status_code), str(payload["error"]["code"])


# two hands and three objects, for the Open Inference Protocol's models
SCENE: dict[str, Any] = {
    "image": {"width": 640, "height": 480},
    "hands": [
        {"landmarks": pointing_hand(), "handedness": "Right"},
        {"landmarks": (np.array(pointing_hand()) + [150.0, -40.0]).tolist(), "handedness": "Left"},
    ],
    "objects": [
        {"label": "below", "centroid": [300.0, 420.0]},
        {"label": "aside", "centroid": [530.0, 130.0]},
        {"label": "far", "centroid": [80.0, 60.0]},
    ],
}


def keypoint_arrays() -> dict[str, np.ndarray[Any, Any]]:
    """:data:`SCENE` as the ``{name}-keypoints`` model's inputs."""
    return {
        "landmarks": np.array([h["landmarks"] for h in SCENE["hands"]], dtype=np.float32),
        "centroids": np.array([o["centroid"] for o in SCENE["objects"]], dtype=np.float32),
        "image_size": np.array([SCENE["image"]["width"], SCENE["image"]["height"]], np.int32),
    }


def triton_inputs(cls: Any, arrays: dict[str, np.ndarray[Any, Any]], **set_data: Any) -> list[Any]:
    """``arrays`` as tritonclient's inputs (``cls``: ``tritonclient.http`` or ``.grpc``'s
    ``InferInput``), ``set_data`` passed to each ``set_data_from_numpy``."""
    types = {np.dtype(np.float32): "FP32", np.dtype(np.int32): "INT32", np.dtype(bool): "BOOL"}
    inputs = []
    for name, a in arrays.items():
        i = cls(name, list(a.shape), types[a.dtype])
        i.set_data_from_numpy(a, **set_data)
        inputs.append(i)
    return inputs


def graph_inputs(names: list[str]) -> dict[str, np.ndarray[Any, Any]]:
    """:data:`SCENE`'s features, as ``app/features/`` computes them for the service."""
    from app.features import encode_batch

    hands = np.array([h["landmarks"] for h in SCENE["hands"]], dtype=np.float64)
    n = len(SCENE["objects"])
    centroids = np.tile(np.array([o["centroid"] for o in SCENE["objects"]]), (len(hands), 1, 1))
    size = (SCENE["image"]["width"], SCENE["image"]["height"])
    batch = encode_batch(hands, centroids, np.full(len(hands), n), np.tile(size, (len(hands), 1)))
    return {k: v for k, v in batch.as_inputs().items() if k in names}


def blocks(width: int = 320, height: int = 200, seed: int = 0) -> np.ndarray[Any, Any]:
    """A frame of a few flat coloured blocks on grey, like cubes on a table (for the object
    detector)."""
    rng = np.random.default_rng(seed)
    img = np.full((height, width, 3), 90, dtype=np.uint8)
    for _ in range(5):
        x, y = rng.integers(0, width - 40), rng.integers(0, height - 40)
        img[y : y + 30, x : x + 30] = rng.integers(0, 255, 3)
    return img


def png_of(width: int, height: int) -> bytes:
    """A black PNG of that size."""
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (width, height)).save(buf, format="PNG")
    return buf.getvalue()


def jpeg_of(img: np.ndarray[Any, Any]) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG")
    return buf.getvalue()


# ----------------------------------------------------------------------------- image lines


def busy(line: Any) -> threading.Event:
    """Hold an :class:`app.vision.lines.ImageLine`'s thread until the returned event is set."""
    free = threading.Event()
    line.executor.submit(free.wait)
    return free


def until_waiting(line: Any) -> None:
    """Until one request's image waits on ``line``."""
    deadline = time.monotonic() + 30
    while line.waiting < 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert line.waiting == 1


# ----------------------------------------------------------------------------- processes


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def children(pid: int) -> list[int]:
    found = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(FileNotFoundError):  # a thread that ended meanwhile
            found += [int(c) for c in (task / "children").read_text().split()]
    return found


@contextlib.contextmanager
def running_service(
    tmp_path: Path,
    *,
    cpu: int | None = None,
    port: int | None = None,
    environ: Mapping[str, str] | None = None,
    prefix: Sequence[str] = (),
    log: Path | None = None,
    **env: str,
) -> Iterator[tuple[subprocess.Popen[bytes], int]]:
    """``mmitf serve`` on a loopback port (``port``, or a free one) with these MMITF_ settings
    over ``environ`` (this process's environment unless given), pinned to ``cpu`` when given and
    run under ``prefix`` (a command that execs the rest), once ready: the process and its port.
    Its log is ``log`` (``tmp_path / "serve.log"``); it is killed if still running at the end."""
    import httpx

    port = port or free_port()
    serve = [sys.executable, "-m", "mmitf_cli", "serve", "--host", "127.0.0.1", "--port", str(port)]
    if cpu is not None:
        serve = ["taskset", "-c", str(cpu), *serve]
    log = log or tmp_path / "serve.log"
    out = log.open("wb")
    environment = {**(os.environ if environ is None else environ), **env}
    proc = subprocess.Popen([*prefix, *serve], cwd=ROOT, env=environment, stdout=out,
                            stderr=subprocess.STDOUT)  # fmt: skip
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert proc.poll() is None, log.read_text()
            assert time.monotonic() < deadline, "the service did not become ready"
            time.sleep(0.2)
        yield proc, port
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        out.close()


# --------------------------------------------------------------------------- depth

EXAMPLES = ROOT / "docs" / "examples"
# a 640 x 480 camera about 0.8 m above the table, looking down at it 40 degrees from level
FX, CX, CY = 600.0, 320.0, 240.0
DOWN = math.radians(40)
TO_ROBOT = np.array(  # camera -> robot: x right, y forward, z up; the camera 0.8 m up
    [[1, 0, 0, 0],
     [0, -math.sin(DOWN), math.cos(DOWN), 0],
     [0, -math.cos(DOWN), -math.sin(DOWN), 0.8],
     [0, 0, 0, 1]],
)  # fmt: skip


def png16(a: np.ndarray[Any, Any]) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", a)
    assert ok
    return bytes(buf)


def depth_camera(**more: Any) -> dict[str, Any]:
    return {"fx": FX, "fy": FX, "cx": CX, "cy": CY, "to_robot": TO_ROBOT.tolist(), **more}


def depth_frame() -> dict[str, Any]:
    """docs/examples' frame, its objects, the camera ``TO_ROBOT`` describes, and a depth frame:
    the table, the hand 0.25 m nearer the camera than the table behind it."""
    from app.hands.landmarker import HandLandmarker, read_rgb
    from model_export.depth_sim import hand_raised, table_image

    image = (EXAMPLES / "pointing.png").read_bytes()
    with HandLandmarker() as lm:
        (hand,) = lm.detect(read_rgb(str(EXAMPLES / "pointing.png")))
    z = hand_raised(table_image((FX, FX, CX, CY), TO_ROBOT, 640, 480), hand.landmarks, 0.25)
    return {
        "image": image,
        "objects": (EXAMPLES / "objects.json").read_text(),
        "camera": json.dumps(depth_camera()),
        "depth": png16(np.round(z * 1000).astype(np.uint16)),
        "metres": z.astype(np.float32),
    }

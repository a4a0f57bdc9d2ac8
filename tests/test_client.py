"""The Python client (``client/``) against the real service started here: typed predictions
from keypoints and frames, sync and async, errors as the service's codes, retries on 503 that
honour Retry-After and none on 4xx, and a stream that survives the service restarting."""

from __future__ import annotations

import asyncio
import json
import re
import signal
import subprocess
import sys
import threading
import time
import tomllib

import httpx
import pytest
from mmitf_client import (
    AsyncClient,
    Client,
    InvalidInput,
    Prediction,
    Retry,
    Unauthorized,
    Unavailable,
)
from mmitf_client.errors import MmitfError
from mmitf_client.http import Retry as RetryPolicy
from mmitf_client.stream import StreamClosed

from .helpers import ROOT, TABLETOP, body, need, running_service

HANDS = [h["landmarks"] for h in body()["hands"]]
OBJECTS = body()["objects"]


def test_the_client_needs_nothing_of_the_service() -> None:
    """Installable on its own: httpx and websockets, and no module of the service's."""
    meta = tomllib.loads((ROOT / "client" / "pyproject.toml").read_text())
    deps = {d.split(">")[0].split("=")[0].split("<")[0] for d in meta["project"]["dependencies"]}
    assert deps == {"httpx", "websockets"}
    service = "{'numpy', 'onnxruntime', 'mediapipe', 'torch', 'cv2', 'app', 'pydantic'}"
    probe = ("import sys; sys.path.insert(0, 'client'); import mmitf_client; "
             f"print(sorted({{m.split('.')[0] for m in sys.modules}} & {service}))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr


@pytest.fixture(scope="module")
def service(tmp_path_factory):  # type: ignore[no-untyped-def]
    with running_service(tmp_path_factory.mktemp("client"), MMITF_LOG_LEVEL="warning") as run:
        yield run


@pytest.mark.system
def test_sync_and_async_predictions_are_typed_and_match_the_json(service) -> None:  # type: ignore[no-untyped-def]
    _, port = service
    url = f"http://127.0.0.1:{port}"
    raw = httpx.post(f"{url}/predict", json=body(), timeout=10).json()
    with Client(url) as c:
        p = c.predict_keypoints(640, 480, HANDS, OBJECTS, top_k=1, deadline_ms=5000)
    assert isinstance(p, Prediction) and (p.width, p.height) == (640, 480)
    assert p.target is not None and p.target.label == raw["hands"][0]["target"]["label"]
    assert len(p.hands[0].ranking) == 1 and len(p.hands[0].landmarks) == 21
    hand = p.hands[0]
    total = sum(o.probability for o in raw_ranking(raw)) + hand.no_object_probability
    assert total == pytest.approx(1.0, abs=1e-6)
    assert p.model == raw["model"]["name"] and p.timings_ms["total"] > 0

    async def main() -> Prediction:
        async with AsyncClient(url) as c:
            return await c.predict_keypoints(640, 480, HANDS, OBJECTS, model="mmitf3")

    q = asyncio.run(main())
    assert q.model == "mmitf3" and len(q.hands[0].ranking) == 2


def raw_ranking(raw):  # type: ignore[no-untyped-def]
    from mmitf_client.results import RankedObject

    return [RankedObject.of(o) for o in raw["hands"][0]["ranking"]]


@pytest.mark.system
def test_a_frame_is_predicted_raw_or_with_its_objects(service) -> None:  # type: ignore[no-untyped-def]
    need(TABLETOP)
    _, port = service
    notes = json.loads((TABLETOP / "annotations.json").read_text())["frame1.jpg"]
    objects = [{"label": o["label"], "box": o["box"]} for o in notes["objects"]]
    with Client(f"http://127.0.0.1:{port}") as c:
        p = c.predict_image(TABLETOP / "frame1.jpg", objects, deadline_ms=10_000)
        assert p.hands and p.target is not None
        assert p.target.label == notes["target"]
        with pytest.raises(MmitfError) as err:  # no objects and no detector installed
            c.predict_image((TABLETOP / "frame1.jpg").read_bytes(), deadline_ms=10_000)
        assert err.value.status == 422 and err.value.code == "objects_required"
        with pytest.raises(ValueError, match="neither a JPEG nor a PNG"):
            c.predict_image(b"GIF89a...")


@pytest.mark.system
def test_errors_carry_the_services_code_and_4xx_is_never_retried(service) -> None:  # type: ignore[no-untyped-def]
    _, port = service
    url = f"http://127.0.0.1:{port}"
    before = _count(url, "422")
    with Client(url, retry=Retry(attempts=5)) as c, pytest.raises(InvalidInput) as err:
        c.predict_keypoints(640, 480, [[[1.0, 2.0]] * 20], OBJECTS)
    assert err.value.status == 422 and err.value.code == "invalid_landmarks"
    assert err.value.request_id and "21" in err.value.message
    assert _count(url, "422") == before + 1  # one request: not retried


def _count(url: str, status: str) -> float:
    import re

    text = httpx.get(f"{url}/metrics", timeout=10).text
    m = re.search(rf'mmitf_requests_total{{route="/predict",status="{status}"}} (\S+)', text)
    return float(m.group(1)) if m else 0.0


@pytest.mark.system
def test_503_is_retried_honouring_retry_after_until_it_serves(tmp_path) -> None:  # type: ignore[no-untyped-def]
    faults = tmp_path / "faults.json"
    env = {"MMITF_LOG_LEVEL": "warning", "MMITF_TEST_FAULTS": str(faults)}
    with running_service(tmp_path, **env) as (_, port):
        url = f"http://127.0.0.1:{port}"
        faults.write_text(json.dumps({"mode": "raise"}))
        with Client(url, retry=Retry(attempts=2, base_s=0.01)) as c:
            with pytest.raises(Unavailable) as err:
                c.predict_keypoints(640, 480, HANDS, OBJECTS, deadline_ms=10_000)
            assert err.value.code == "inference_failed" and err.value.retry_after_s == 1
            assert _count(url, "503") == 2  # both attempts
            threading.Timer(0.3, lambda: faults.write_text("")).start()
            start = time.monotonic()
            p = c.predict_keypoints(640, 480, HANDS, OBJECTS, deadline_ms=10_000)
            assert p.target is not None
            assert time.monotonic() - start >= 1.0  # it waited the Retry-After (1 s)
            # a deadline too short for the Retry-After is not waited out
            faults.write_text(json.dumps({"mode": "raise"}))
            with pytest.raises(Unavailable):
                c.predict_keypoints(640, 480, HANDS, OBJECTS, deadline_ms=300)
            faults.write_text("")


def test_retry_policy_waits_the_retry_after_and_backs_off() -> None:
    policy = RetryPolicy(attempts=4, base_s=0.1, max_s=2.0)
    err = Unavailable("x", retry_after_s=1.0)
    assert all(policy.wait_s(a, err) >= 1.0 for a in range(3))
    plain = Unavailable("x")
    waits = [policy.wait_s(a, plain) for a in range(6)]
    assert waits[0] <= 0.1 and max(waits) <= 2.0 and waits[4] >= 0.8


@pytest.mark.system
def test_a_key_is_sent_and_a_wrong_one_is_unauthorized(tmp_path) -> None:  # type: ignore[no-untyped-def]
    with running_service(tmp_path, MMITF_LOG_LEVEL="warning", MMITF_API_KEYS="k-1") as (_, port):
        url = f"http://127.0.0.1:{port}"
        with Client(url, api_key="k-1") as c:
            assert c.predict_keypoints(640, 480, HANDS, OBJECTS).hands
        with Client(url, api_key="nope") as c, pytest.raises(Unauthorized):
            c.predict_keypoints(640, 480, HANDS, OBJECTS)

        async def stream() -> Prediction:
            async with AsyncClient(url, api_key="k-1") as c, c.stream(objects=OBJECTS) as s:
                await s.send_keypoints(640, 480, HANDS)
                m = await anext(s)
                assert isinstance(m, Prediction)
                return m

        assert asyncio.run(stream()).hands

        async def refused() -> None:
            async with AsyncClient(url, api_key="nope") as c:
                with pytest.raises(Unauthorized):  # at once, not after reconnect_s
                    async with c.stream(objects=OBJECTS):
                        pass
            async with AsyncClient(url) as c, c.stream(objects=OBJECTS) as s:  # no key
                await s.close()
                with pytest.raises(StreamClosed):  # a closed stream refuses, never spins
                    await s.send_keypoints(640, 480, HANDS)

        start = time.monotonic()
        asyncio.run(refused())
        assert time.monotonic() - start < 10


@pytest.mark.system
def test_a_stream_reconnects_when_the_service_restarts(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The service drains (SIGTERM: the stream gets 1001) and a new one starts on the same port:
    the stream reconnects, sends its objects and config again, and its frames are answered."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    env = {"MMITF_LOG_LEVEL": "warning", "MMITF_DRAIN_S": "2"}

    async def main() -> None:
        with running_service(tmp_path / "a", **env) as (proc, port):
            url = f"http://127.0.0.1:{port}"
            async with AsyncClient(url) as c, c.stream(objects=OBJECTS,
                                                        config={"hold_ms": 50}) as s:  # fmt: skip
                await s.send_keypoints(640, 480, HANDS)
                first = await anext(s)
                assert isinstance(first, Prediction) and first.seq == 0
                proc.send_signal(signal.SIGTERM)
                await asyncio.to_thread(proc.wait, 30)
                with running_service(tmp_path / "b", port=port, **env):
                    answers = []
                    for _ in range(10):
                        await s.send_keypoints(640, 480, HANDS)
                        answers.append(await asyncio.wait_for(anext(s), 30))
                        await asyncio.sleep(1 / 30)
                    assert s.reconnects == 1
                    assert all(isinstance(a, Prediction) for a in answers)
                    assert answers[0].seq == 0  # a new connection numbers its frames anew
                    # the config came along: a 50 ms hold selects within these frames
                    assert any(e.event == "selected" for a in answers for e in a.events)

    asyncio.run(main())


@pytest.mark.system
def test_the_readmes_controller_loop_picks_the_target(service, capsys) -> None:  # type: ignore[no-untyped-def]
    """The loop of client/README.md, run as it is written on the real tabletop frame (its
    objects put in for the README's placeholders): it prints the object pointed at."""
    import contextlib
    import re

    need(TABLETOP)
    _, port = service
    readme = (ROOT / "client" / "README.md").read_text()
    code = re.search(r"## A controller loop\n\n```python\n(.*?)```", readme, re.S)
    assert code is not None
    lines = [line for line in code.group(1).splitlines() if line.strip()]
    assert len(lines) < 20  # the promise: a complete loop in under 20 lines
    source = code.group(1).replace("http://robot-host:8000", f"http://127.0.0.1:{port}")
    namespace: dict[str, object] = {}
    exec(compile(source, "client/README.md", "exec"), namespace)
    notes = json.loads((TABLETOP / "annotations.json").read_text())["frame1.jpg"]
    namespace["OBJECTS"] = [{"label": o["label"], "box": o["box"]} for o in notes["objects"]]
    jpeg = (TABLETOP / "frame1.jpg").read_bytes()

    async def camera():  # type: ignore[no-untyped-def]
        for _ in range(45):
            yield jpeg
            await asyncio.sleep(1 / 15)

    async def run() -> None:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(namespace["main"](camera()), 6)  # type: ignore[operator]

    asyncio.run(run())
    assert f"pick up {notes['target']}" in capsys.readouterr().out


def test_the_client_builds_as_a_package_of_its_own(tmp_path) -> None:  # type: ignore[no-untyped-def]
    # the wheel is built with this venv's setuptools: bdist_wheel is its own from 70.1 on (a
    # Python 3.11 venv starts with 65.5, which needs the wheel package for it)
    pytest.importorskip(
        "setuptools", minversion="70.1", reason="building the wheel uses this venv's setuptools"
    )
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
         str(ROOT / "client"), "-w", str(tmp_path)],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = tmp_path.glob("mmitf_client-*.whl")
    import zipfile

    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"mmitf_client/__init__.py", "mmitf_client/stream.py"} <= names
    meta = zipfile.ZipFile(wheel).read("mmitf_client-0.1.0.dist-info/METADATA").decode()
    assert sorted(re.findall(r"^Requires-Dist: (\w+)", meta, re.M)) == ["httpx", "websockets"]


def test_depth_png_writes_the_16_bit_png_the_service_reads() -> None:
    import cv2
    import numpy as np
    from mmitf_client import depth_png

    mm = np.random.default_rng(0).integers(0, 65536, (48, 64), dtype=np.uint16)
    back = cv2.imdecode(np.frombuffer(depth_png(mm), np.uint8), cv2.IMREAD_UNCHANGED)
    assert back.dtype == np.uint16 and np.array_equal(back, mm)
    assert depth_png([[0, 1], [2, 65535]])[:8] == b"\x89PNG\r\n\x1a\n"
    for bad in ([[1, 2], [3]], [[70000]], []):
        with pytest.raises(ValueError):
            depth_png(bad)


@pytest.mark.system
def test_the_client_sends_a_camera_and_depth_and_reads_the_answer_in_metres(service) -> None:  # type: ignore[no-untyped-def]
    """Keypoints with a depth frame (a simulated one, ``mmitf rgbd``), a frame with depth, and
    a stream whose camera is set once and whose frames bring their depth."""
    from mmitf_client import Camera, HandSpace, depth_png

    from model_export.rgbd import as_request, frame_of

    from .helpers import depth_frame

    _, port = service
    request, png, truth = as_request(frame_of(8003, 0))
    cam = request["camera"]
    camera = Camera(cam["fx"], cam["fy"], cam["cx"], cam["cy"], to_robot=cam["to_robot"])
    with Client(f"http://127.0.0.1:{port}") as c:
        p = c.predict_keypoints(640, 480, request["hands"], request["objects"],
                                camera=camera, depth=png, deadline_ms=10_000)  # fmt: skip
        space = p.hands[0].space
        assert isinstance(space, HandSpace) and space.placed_by == "depth"
        assert space.ray is not None and space.pointed_place is not None
        assert p.space is not None and p.space["frame"] == "robot"
        assert p.hands[0].ranking[0].angle_deg is not None
        assert p.target is not None and p.target.index == truth["hands"][0]["target"]
        with pytest.raises(ValueError, match="needs its camera"):
            c.predict_keypoints(640, 480, request["hands"], request["objects"], depth=png)
        with pytest.raises(InvalidInput) as err:  # a depth of another size than the frame
            c.predict_keypoints(640, 480, request["hands"], request["objects"], camera=camera,
                                depth=depth_png([[1000] * 64] * 48))  # fmt: skip
        assert err.value.code == "invalid_depth"
        frame = depth_frame()
        objects = json.loads(frame["objects"])
        p = c.predict_image(frame["image"], objects, camera=json.loads(frame["camera"]),
                            depth=frame["depth"], deadline_ms=10_000)  # fmt: skip
        assert p.hands[0].space is not None and p.hands[0].space.placed_by == "depth"

    cam = json.loads(frame["camera"])
    stream_camera = Camera(cam["fx"], cam["fy"], cam["cx"], cam["cy"], to_robot=cam["to_robot"])

    async def stream() -> None:
        async with (
            AsyncClient(f"http://127.0.0.1:{port}") as c,
            c.stream(objects=objects, config={"camera": stream_camera}) as s,
        ):
            await s.send_frame(frame["image"], frame["depth"])
            got = await asyncio.wait_for(anext(s), 30)
            assert isinstance(got, Prediction) and got.hands[0].space is not None
            assert got.hands[0].space.ray is not None

    asyncio.run(stream())

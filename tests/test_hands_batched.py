"""The service's hands (``app/hands/batched.py``): the hand models behind their batching queues
give the same hands as one call at a time, many streams' landmark runs go in one batch; and the
errors of a broken ``weights/hands/``."""

from __future__ import annotations

import asyncio
import json
import re
import shutil
import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.hands.batched import Hands
from app.hands.landmarker import HandLandmarker, read_rgb
from app.hands.models import HandModels, HandModelsError
from app.hands.tracking import HandTrack, find_hands
from app.main import create_app
from app.settings import Settings

from .helpers import TABLETOP, WEIGHTS, need

HANDS = WEIGHTS / "hands"


class Sizes:
    """A batching queue's observer that keeps each batch's size."""

    def __init__(self) -> None:
        self.sizes: list[int] = []

    def queue_depth(self, units: int) -> None:
        pass

    def batch(
        self, size: int, units: int, waits_s: Sequence[float], run_s: float, origins: object = ()
    ) -> None:
        self.sizes.append(units)

    def dropped(self, reason: str, count: int) -> None:
        pass


def _frames() -> list[np.ndarray]:
    need(TABLETOP)
    return [read_rgb(str(TABLETOP / f"frame{i}.jpg")) for i in (1, 13, 15)]


def test_eight_streams_at_once_give_the_hands_of_one_at_a_time_in_batches() -> None:
    """Eight tracks of four frames, their frames in step: the landmark model runs the crops that
    wait together in one batch, and every hand is the one the frame gives alone."""
    frames = _frames()
    observers = {"palm_detection": Sizes(), "hand_landmarks": Sizes()}
    runner = Hands(Settings(weights_dir=WEIGHTS), observers.__getitem__)
    direct = HandLandmarker(HANDS)

    async def main() -> tuple[list[list], list[list]]:
        await runner.start()
        try:
            batched_tracks = [HandTrack(4, palm_every=3) for _ in range(8)]
            direct_tracks = [HandTrack(4, palm_every=3) for _ in range(8)]
            batched, alone = [], []
            for step in range(3):  # the same stream frame after frame: tracked after the first
                rgbs = [frames[(i + step) % len(frames)] for i in range(8)]
                batched.append(
                    await asyncio.gather(
                        *(
                            find_hands(runner, rgb, t)
                            for rgb, t in zip(rgbs, batched_tracks, strict=True)
                        )
                    )
                )
                alone.append(
                    [
                        await find_hands(direct, rgb, t)
                        for rgb, t in zip(rgbs, direct_tracks, strict=True)
                    ]
                )
            return batched, alone
        finally:
            await runner.stop(5.0)

    batched, alone = asyncio.run(main())
    for step_b, step_a in zip(batched, alone, strict=True):
        for hands_b, hands_a in zip(step_b, step_a, strict=True):
            assert len(hands_b) == len(hands_a) > 0
            for b, a in zip(hands_b, hands_a, strict=True):
                assert b.handedness == a.handedness
                np.testing.assert_allclose(b.landmarks, a.landmarks, atol=0.01)
    landmark_sizes = observers["hand_landmarks"].sizes
    assert max(landmark_sizes) > 1, landmark_sizes
    assert sum(landmark_sizes) >= sum(len(h) for step in batched for h in step)
    assert max(observers["palm_detection"].sizes) > 1


def _histogram(metrics: str, model: str) -> tuple[float, float]:
    """(batches of one, all batches) of mmitf_batch_size_hands for ``model``."""
    ones = re.search(rf'mmitf_batch_size_hands_bucket{{le="1.0",model="{model}"}} (\S+)', metrics)
    count = re.search(rf'mmitf_batch_size_hands_count{{model="{model}"}} (\S+)', metrics)
    assert ones and count, f"no batch sizes of {model}"
    return float(ones.group(1)), float(count.group(1))


@pytest.mark.timeout(300)
def test_with_eight_streams_the_landmark_model_runs_in_batches(cubes) -> None:  # type: ignore[no-untyped-def]
    """Eight websocket streams send frames at once; the batch-size histogram shows landmark
    batches of more than one hand, and every frame of every stream is answered."""
    frames = [(TABLETOP / f"frame{i}.jpg").read_bytes() for i in (1, 13, 15)]
    objects = cubes
    answered: list[int] = []
    failed: list[str] = []
    with TestClient(create_app(Settings(weights_dir=WEIGHTS))) as c:
        start = threading.Barrier(8)

        def stream() -> None:
            try:
                with c.websocket_connect("/stream") as ws:
                    ws.send_text(json.dumps({"type": "objects", "objects": objects}))
                    start.wait(30)
                    n = 0
                    for i in range(12):
                        ws.send_bytes(frames[i % len(frames)])
                        msg = ws.receive_json()
                        n += msg["type"] == "prediction" and len(msg["hands"]) >= 1
                    answered.append(n)
            except Exception as exc:  # reported below, with the others
                failed.append(repr(exc))

        threads = [threading.Thread(target=stream) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(240)
        metrics = c.get("/metrics").text
    assert not failed and answered == [12] * 8, (failed, answered)
    ones, count = _histogram(metrics, "hand_landmarks")
    assert count >= 8 * 12 / 16  # at most MMITF_HAND_MAX_BATCH_SIZE crops a batch
    assert ones < count, "every landmark batch held one crop"


def test_a_broken_hands_folder_says_what_to_do(tmp_path: Path) -> None:
    folder = tmp_path / "hands"
    with pytest.raises(HandModelsError, match=r"does not list.*mmitf hands export"):
        HandModels(folder)  # nothing there
    shutil.copytree(HANDS, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    (folder / "hand_landmark_full.onnx").write_bytes(b"not the model")
    with pytest.raises(HandModelsError, match=r"sha256.*not the one that was exported"):
        HandModels(folder)
    HandModels(folder, complexity=0)  # the lite set is untouched and serves
    (folder / "palm_detection_lite.onnx").unlink()
    with pytest.raises(HandModelsError, match="missing"):
        HandModels(folder, complexity=0)
    for entry in manifest["files"].values():
        entry["set"] = "other"
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(HandModelsError, match="MMITF_HAND_MODEL_COMPLEXITY=1"):
        HandModels(folder)


def test_serve_refuses_to_start_on_a_broken_hands_folder(
    tmp_path: Path, monkeypatch, capsys
) -> None:  # type: ignore[no-untyped-def]
    from mmitf_cli.main import main

    folder = tmp_path / "hands"
    shutil.copytree(HANDS, folder)
    (folder / "palm_detection_full.onnx").write_bytes(b"truncated")
    monkeypatch.setenv("MMITF_HANDS_DIR", str(folder))
    assert main(["serve", "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "refusing to start" in err and "mmitf hands export" in err


def test_the_hand_models_take_the_execution_providers_the_models_do() -> None:
    """``MMITF_EXECUTION_PROVIDERS`` serves the hand models too (a CPU build here: the CPU);
    one this onnxruntime lacks stops them with what to install."""
    from app.inference.engine import WeightsError

    assert HandModels(HANDS, providers=["auto"]).providers == ["CPUExecutionProvider"]
    assert HandModels(HANDS, providers=["cpu"]).providers == ["CPUExecutionProvider"]
    with pytest.raises(WeightsError, match="onnxruntime-gpu"):
        HandModels(HANDS, providers=["cuda"])
    with TestClient(create_app(Settings(weights_dir=WEIGHTS, execution_providers=["cpu"]))) as c:
        info = c.get("/info").json()
    assert info["hands"]["models"] == ["palm_detection_full.onnx", "hand_landmark_full.onnx"]
    assert info["hands"]["providers"] == ["CPUExecutionProvider"]

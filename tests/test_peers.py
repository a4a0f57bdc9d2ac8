"""The peer servers of ``bench/peers.py`` (``bench/peer_servers.py``; ``bench/peer_ray.py`` runs
its functions under Ray Serve, which is not installed here) differ from mmitf only in the
serving layer: on the benchmark's body they score every object as mmitf's ``POST /predict`` does
with the same model, or the comparison would not be of serving layers alone. The same holds for
the ``frame`` peer, ``bench/targets.py``'s floor under the image path, on the benchmark's
frame."""

from __future__ import annotations

import importlib
import json
import sys
from collections.abc import Iterator
from types import ModuleType
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings

from .conftest import ROOT, TABLETOP, need

TOLERANCE = 1e-6  # float32 scores; the same graph and inputs, perhaps another kernel order


def peer(kind: str, monkeypatch: pytest.MonkeyPatch) -> ModuleType:
    """``bench.peer_servers`` imported afresh with ``PEER=kind`` (it reads it at import)."""
    monkeypatch.setenv("PEER", kind)
    monkeypatch.syspath_prepend(str(ROOT))
    _forget()
    return importlib.import_module("bench.peer_servers")


def _forget() -> None:
    sys.modules.pop("bench.peer_servers", None)
    if (package := sys.modules.get("bench")) is not None and hasattr(package, "peer_servers"):
        delattr(package, "peer_servers")


@pytest.fixture(scope="module")
def body() -> dict[str, Any]:
    with pytest.MonkeyPatch.context() as patch:
        patch.syspath_prepend(str(ROOT))
        from bench.peers import body_1280x720

        parsed: dict[str, Any] = json.loads(body_1280x720())
    return parsed


@pytest.fixture(scope="module")
def mmitf_scores(body: dict[str, Any]) -> dict[int, float]:
    with TestClient(create_app(Settings(weights_dir=ROOT / "weights"))) as client:
        r = client.post("/predict?model=mmitf3", json=body)
    assert r.status_code == 200, r.text
    hand = r.json()["hands"][0]
    return {e["index"]: e["score"] for e in hand["ranking"]} | {-1: hand["no_object_score"]}


@pytest.fixture
def restore_peer_module() -> Iterator[None]:
    yield
    _forget()  # the next import reads PEER again


@pytest.mark.parametrize("kind", ["plain", "batch", "batch_orjson"])
def test_a_peer_scores_what_mmitf_scores(
    kind: str,
    body: dict[str, Any],
    mmitf_scores: dict[int, float],
    monkeypatch: pytest.MonkeyPatch,
    restore_peer_module: None,
) -> None:
    with TestClient(peer(kind, monkeypatch).app) as client:
        r = client.post("/rank", json=body)
    assert r.status_code == 200, r.text
    answer = r.json()
    got = {e["index"]: e["score"] for e in answer["ranking"]} | {-1: answer["none_score"]}
    assert got.keys() == mmitf_scores.keys()
    for index, score in mmitf_scores.items():
        assert got[index] == pytest.approx(score, abs=TOLERANCE), index
    # the same order: ranked by score, highest first
    assert [e["index"] for e in answer["ranking"]] == sorted(
        (i for i in got if i >= 0), key=lambda i: -mmitf_scores[i]
    )


def test_the_frame_peer_scores_the_frame_as_mmitf_does(
    monkeypatch: pytest.MonkeyPatch, restore_peer_module: None
) -> None:
    """The floor does the image path's work: on ``bench/targets.py``'s frame (a real photo, its
    objects) it finds the hand and scores every object as mmitf's multipart ``POST /predict``
    does with the model it serves frames with, which ``bench/targets.py`` gives it."""
    need(TABLETOP)
    monkeypatch.syspath_prepend(str(ROOT))
    from bench.load import frame_640x480, multipart

    jpeg, objects = frame_640x480()
    form, form_type = multipart(jpeg, objects)
    headers = {"content-type": form_type}
    with TestClient(create_app(Settings(weights_dir=ROOT / "weights"))) as client:
        r = client.post("/predict", content=form, headers=headers)
        info = client.get("/info").json()
    assert r.status_code == 200, r.text
    served = info["models"][info["default_model"]]  # as bench/targets.py picks the floor's
    assert r.json()["model"]["name"] == info["default_model"]
    monkeypatch.setenv("PEER_ONNX", str(ROOT / "weights" / served["file"]))
    hand = r.json()["hands"][0]
    want = {e["index"]: e["score"] for e in hand["ranking"]} | {-1: hand["no_object_score"]}
    with TestClient(peer("frame", monkeypatch).app) as client:
        answer = client.post("/rank", content=form, headers=headers).json()
    got = {e["index"]: e["score"] for e in answer["ranking"]} | {-1: answer["none_score"]}
    assert got.keys() == want.keys() and len(want) == len(objects) + 1
    assert got == pytest.approx(want, abs=TOLERANCE)


def test_the_minimal_peer_runs_no_model(
    body: dict[str, Any], monkeypatch: pytest.MonkeyPatch, restore_peer_module: None
) -> None:
    module = peer("minimal", monkeypatch)
    assert module.session is None
    with TestClient(module.app) as client:
        r = client.post("/rank", json=body)
        bad = client.post("/rank", json={**body, "objects": []})
    assert r.status_code == 200 and len(r.json()["ranking"]) == len(body["objects"])
    assert bad.status_code == 422  # it validates as the others do


def test_an_unknown_peer_is_refused(
    monkeypatch: pytest.MonkeyPatch, restore_peer_module: None
) -> None:
    with pytest.raises(SystemExit, match="minimal, plain, batch"):
        peer("nonesuch", monkeypatch)


def test_the_ray_peers_functions_score_what_mmitf_scores(
    body: dict[str, Any],
    mmitf_scores: dict[int, float],
    monkeypatch: pytest.MonkeyPatch,
    restore_peer_module: None,
) -> None:
    """What ``bench/peer_ray.py``'s replica runs, without Ray: the module with ``PEER=ray`` (no
    session, no routes of its own), the request model, the features, ``run`` on the replica's
    own session, and the answer."""
    module = peer("ray", monkeypatch)
    assert module.session is None
    assert not [r for r in module.app.routes if getattr(r, "path", "") == "/rank"]
    session = module.make_session(module.MODEL)
    request = module.Body.model_validate(body)
    (scores,) = module.run([module.features(request)], session)
    answer = module.ranked(scores, len(request.objects))
    got = {e["index"]: e["score"] for e in answer["ranking"]} | {-1: answer["none_score"]}
    assert got == pytest.approx(mmitf_scores, abs=TOLERANCE)

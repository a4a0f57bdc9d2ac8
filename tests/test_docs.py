"""The docs stay in step with the code: the settings table is made from the settings, the README
stays short and its links lead somewhere."""

from __future__ import annotations

import json
import re

from app.settings import Settings, settings_table

from .helpers import ROOT


def test_the_settings_table_is_made_from_the_settings() -> None:
    """docs/operations.md's table of settings is the one ``app/settings/`` gives: every setting,
    its default and its description, none dropped and none stale."""
    text = (ROOT / "docs" / "operations.md").read_text()
    begin, end = "<!-- the settings: made by", "<!-- end of the settings -->"
    table = text.split(begin, 1)[1].split("\n", 1)[1].split(end, 1)[0]
    assert table == settings_table(), "the table is stale: run `python scripts/dump_settings.py`"
    assert all(f"`MMITF_{n.upper()}`" in table for n in Settings.model_fields)


def test_the_readme_is_short_and_its_docs_exist() -> None:
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 200
    named = set(re.findall(r"`?(docs/[\w./-]+\.(?:md|png))`?", readme))
    assert {"docs/api.md", "docs/operations.md", "docs/model.md", "docs/benchmarks.md"} <= named
    for doc in (ROOT / "docs").glob("*.md"):
        named |= {f"docs/{m}" for m in re.findall(r"\]\(([\w.-]+\.(?:png|md))\)", doc.read_text())}
    assert sorted(n for n in named if not (ROOT / n).exists()) == []


def test_the_readme_tour_runs_on_the_repo_alone() -> None:
    """The tour's frame example names files the repo ships (no ../shared), its objects.json is the
    one shown, and posting them as its curl does answers what the README shows: that hand, pointing
    at that object."""
    readme = (ROOT / "README.md").read_text()
    tour = readme.split("## A five-minute tour", 1)[1].split("\n## ", 1)[0]
    assert "../shared" not in tour
    named = {n.rstrip(".") for n in re.findall(r"docs/examples/[\w./-]+", tour)}
    assert {"docs/examples/pointing.png", "docs/examples/objects.json"} <= named
    assert sorted(n for n in named if not (ROOT / n).exists()) == []
    call = re.search(r"-F image=@(\S+) -F objects=@(\S+) -F top_k=(\d+)", tour)
    assert call is not None, "the tour's frame example (curl -F image=@... -F objects=@...)"
    frame, objects, top_k = ROOT / call[1], ROOT / call[2], int(call[3])
    shown = re.search(r"^# docs/examples/objects\.json: (.*?)\n(?!#)", tour, re.M | re.S)
    assert shown is not None, "the objects.json shown in the tour"
    assert json.loads(re.sub(r"\n#\s*", " ", shown[1])) == json.loads(objects.read_text())
    answer = re.search(r"```json\n(.*?)```", tour[call.end() :], re.S)
    assert answer is not None, "the answer shown after the frame example"
    size = re.search(r'"image": \{"width": (\d+), "height": (\d+)\}', answer[1])
    target = re.search(
        r'"target": \{"index": (\d+), "label": "([^"]+)", "score": [\d.e-]+, '
        r'"probability": ([\d.]+)',
        answer[1],
    )
    model = re.search(r'"model": \{"name": "([^"]+)"', answer[1])
    assert size is not None and target is not None and model is not None, answer[1]
    from fastapi.testclient import TestClient

    from app.main import create_app

    with TestClient(create_app(Settings(weights_dir=ROOT / "weights"))) as client:
        r = client.post(
            "/predict",
            files={
                "image": (frame.name, frame.read_bytes(), f"image/{frame.suffix[1:]}"),
                "objects": (objects.name, objects.read_bytes(), "application/json"),
            },
            data={"top_k": str(top_k)},
        )
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["image"] == {"width": int(size[1]), "height": int(size[2])}
    assert out["model"]["name"] == model[1]
    assert len(out["hands"]) == 1
    hand = out["hands"][0]
    assert hand["pointing"] is True
    assert (hand["target"]["index"], hand["target"]["label"]) == (int(target[1]), target[2])
    assert abs(hand["target"]["probability"] - float(target[3])) < 0.05
    assert len(hand["ranking"]) == top_k and hand["ranking"][0]["label"] == target[2]


def test_the_readme_depth_example_is_the_simulators_and_answers_in_metres(tmp_path) -> None:
    """The tour's RGB-D example is what ``mmitf rgbd`` draws (the same request and depth), and
    posting it as the tour does answers what it shows: the ray and the pointed place in the
    robot's frame, within a few centimetres of what is true."""
    import cv2
    import numpy as np
    from fastapi.testclient import TestClient

    from app.main import create_app
    from mmitf_cli.main import main

    readme = (ROOT / "README.md").read_text()
    tour = readme.split("## A five-minute tour", 1)[1].split("\n## ", 1)[0]
    call = re.search(r"-F keypoints=@(\S+) -F depth=@(\S+)", tour)
    made = re.search(r"`mmitf rgbd (\S+)`", tour)
    assert call is not None and made is not None, "the tour's depth example"
    keypoints, depth, folder = ROOT / call[1], ROOT / call[2], ROOT / made[1]
    assert keypoints.parent == depth.parent == folder
    truth = json.loads((folder / "truth.json").read_text())
    # drawn again, the same frame (the committed one is scene 8003's first, held out)
    assert main(["rgbd", str(tmp_path), "--scene", "8003", "--frame", "0"]) == 0
    assert json.loads((tmp_path / "keypoints.json").read_text()) == json.loads(
        keypoints.read_text()
    )
    assert json.loads((tmp_path / "truth.json").read_text()) == truth
    read = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in (tmp_path / "depth.png", depth)]
    assert read[0].dtype == np.uint16 and np.array_equal(read[0], read[1])
    with TestClient(create_app(Settings(weights_dir=ROOT / "weights"))) as client:
        r = client.post("/predict", files={
            "keypoints": ("keypoints.json", keypoints.read_bytes(), "application/json"),
            "depth": ("depth.png", depth.read_bytes(), "image/png")})  # fmt: skip
    assert r.status_code == 200, r.text
    out = r.json()
    shown = re.search(r'"pointed_place": \{"point": \[([-\d., ]+)\]', tour)
    true_place = re.search(r"\(true: `\[([-\d., ]+)\]`\)", tour)
    assert shown is not None and true_place is not None, "the place shown, and the true one"
    (hand,) = out["hands"]
    place = hand["space"]["pointed_place"]["point"]
    assert np.allclose(place, [float(v) for v in shown[1].split(",")], atol=2e-3)
    assert np.allclose([float(v) for v in true_place[1].split(",")],
                       truth["hands"][0]["pointed_place"], atol=2e-3)  # fmt: skip
    assert np.linalg.norm(np.subtract(place, truth["hands"][0]["pointed_place"])) < 0.04
    assert (
        out["space"]["frame"] == "robot" and hand["target"]["index"] == truth["hands"][0]["target"]
    )

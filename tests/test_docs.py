"""The docs stay in step with the code: the settings table is made from the settings, the README
stays short and its links lead somewhere."""

from __future__ import annotations

import json
import re

from app.settings import Settings, settings_table

from .helpers import ROOT


def test_the_settings_table_is_made_from_the_settings() -> None:
    """docs/operations.md's table of settings is the one ``app/settings.py`` gives: every setting,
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
    named = set(re.findall(r"docs/examples/[\w.-]+", tour))
    assert {"docs/examples/pointing.png", "docs/examples/objects.json"} <= named
    assert sorted(n for n in named if not (ROOT / n).is_file()) == []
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

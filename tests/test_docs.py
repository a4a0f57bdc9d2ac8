"""The docs stay in step with the code: every setting is documented, the README stays short and
its links lead somewhere."""

from __future__ import annotations

import re

from app.settings import Settings

from .conftest import ROOT


def test_operations_lists_every_setting() -> None:
    text = (ROOT / "docs" / "operations.md").read_text()
    missing = [n for n in Settings.model_fields if f"`MMITF_{n.upper()}`" not in text]
    assert missing == []


def test_the_readme_is_short_and_its_docs_exist() -> None:
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 200
    named = set(re.findall(r"`?(docs/[\w./-]+\.(?:md|png))`?", readme))
    assert {"docs/api.md", "docs/operations.md", "docs/model.md", "docs/benchmarks.md"} <= named
    for doc in (ROOT / "docs").glob("*.md"):
        named |= {f"docs/{m}" for m in re.findall(r"\]\(([\w.-]+\.(?:png|md))\)", doc.read_text())}
    assert sorted(n for n in named if not (ROOT / n).exists()) == []

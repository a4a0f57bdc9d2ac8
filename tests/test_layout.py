"""The house rules: no two modules of ``app/`` import each other, directly or round a circle
(lazy and type-checking imports count: they are how circles hide), none grows past 400 lines,
and none imports the training side (``model_export``), which imports the service, not the other
way; the command line (``mmitf_cli``) sits above both. No test module imports another."""

from __future__ import annotations

import ast
from pathlib import Path

from .helpers import ROOT

APP = ROOT / "app"
MAX_LINES = 400


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported(path: Path) -> set[str]:
    """Every module name ``path`` imports anywhere in it, lazily and for type checking too
    (``from app.x import y`` names app.x and app.x.y; a relative import its dotted form)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = "." * node.level + (node.module or "")
            found |= {base} | {f"{base}.{a.name}" for a in node.names}
    return found


def imports_of(path: Path, modules: set[str]) -> set[str]:
    """The app modules ``path`` imports anywhere in it (``from app.x import y`` names app.x,
    or app.x.y where that is a module)."""
    return {n for n in imported(path) if n in modules} - {module_name(path)}


def app_graph() -> dict[str, set[str]]:
    files = {module_name(p): p for p in APP.rglob("*.py")}
    return {name: imports_of(path, set(files)) for name, path in files.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every strongly connected group of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                out.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_circle() -> None:
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_app_modules_import_each_other() -> None:
    graph = app_graph()
    assert "app.pipeline" in graph and "app.vision.detection_cache" in graph["app.pipeline"]
    assert cycles(graph) == []


def test_no_app_module_is_over_400_lines() -> None:
    long = {module_name(p): n for p in APP.rglob("*.py")
            if (n := len(p.read_text().splitlines())) > MAX_LINES}  # fmt: skip
    assert long == {}


def test_the_service_imports_nothing_of_the_training_side() -> None:
    """``app/`` imports no module of ``model_export``, anywhere in it (the model names, which
    both sides need, are the service's: ``app.inference.engine.ModelName``)."""
    found = {
        module_name(p): sorted(n for n in imported(p) if n.split(".")[0] == "model_export")
        for p in APP.rglob("*.py")
    }
    assert {m: names for m, names in found.items() if names} == {}


def test_no_test_module_imports_another() -> None:
    """Tests share what they share through ``tests/helpers.py`` and ``conftest.py``."""
    tests = {p.stem for p in (ROOT / "tests").glob("test_*.py")}
    found = {}
    for p in (ROOT / "tests").glob("*.py"):
        names = {n.rsplit(".", 1)[-1] for n in imported(p) if n.lstrip(".").startswith(
            ("tests.", "test_")) or n.startswith(".")}  # fmt: skip
        if hits := sorted(names & tests):
            found[p.name] = hits
    assert found == {}


def test_serving_imports_no_training_code() -> None:
    """The service and the serving commands start without torch or model_export's training
    modules (the training commands import them when they run)."""
    import subprocess
    import sys

    code = ("import sys, mmitf_cli.main, app.main; mmitf_cli.main.build_parser(); "
            "print(sorted(m for m in sys.modules "
            "if m == 'torch' or m.startswith('model_export')))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout.strip()  # fmt: skip
    assert out == "[]"

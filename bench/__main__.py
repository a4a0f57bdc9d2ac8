"""``python -m bench``: the suite's one entry point.

python -m bench                 # the benchmarks, one line each
python -m bench NAME [args...]  # run one (its own --help says its options)
"""

from __future__ import annotations

import ast
import importlib
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # the repository's root: app, model_export, tests.load

# the suite's order in bench/README.md and docs/benchmarks.md; a module here with a main() that is
# not a helper and not in it is a benchmark too, listed after these
ORDER = (
    "peers",
    "load",
    "targets",
    "overload",
    "capacity",
    "hands",
    "frame_stages",
    "depth",
    "profile",
    "overheads",
    "v2",
    "grpc_http",
    "triton",
    "memory",
    "soak",
    "events",
    "stream_ab",
    "stream_churn",
    "detector",
    "onnx_latency",
    "ort_options",
    "synth",
    "realism",
    "mediapipe_jitter",
)
HELPERS = frozenset(("peer_servers", "peer_ray", "procfs"))  # servers and a library


def benchmarks() -> list[str]:
    """Every benchmark: the modules here that define ``main()``, bar the helpers."""
    found = {
        path.stem
        for path in HERE.glob("*.py")
        if not path.stem.startswith("_")
        and path.stem not in HELPERS
        and any(
            isinstance(node, ast.FunctionDef) and node.name == "main"
            for node in ast.parse(path.read_text()).body
        )
    }
    return [n for n in ORDER if n in found] + sorted(found - set(ORDER))


def summary(name: str) -> str:
    """The first line of the benchmark's docstring, read without importing it."""
    doc = ast.get_docstring(ast.parse((HERE / f"{name}.py").read_text())) or ""
    return doc.split("\n", 1)[0].replace("``", "")


def listing() -> str:
    names = benchmarks()
    width = max(map(len, names))
    lines = [f"  {name:{width}}  {summary(name)}" for name in names]
    return "usage: python -m bench NAME [args...]\n\n" + "\n".join(lines)


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help", "list"):
        print(listing())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in benchmarks():
        print(f"no benchmark {name!r}\n\n{listing()}", file=sys.stderr)
        return 2
    module = importlib.import_module(f"bench.{name}")
    sys.argv = [f"python -m bench {name}", *rest]  # argparse's prog, and the results' command
    module.main()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

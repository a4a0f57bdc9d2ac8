"""`mmitf evaluate`'s real-photo and real-frame figures, hands by ONNX Runtime and by MediaPipe.

    python -m bench hands_accuracy [--mediapipe-python .venv-mediapipe/bin/python]
                                   [--out bench/results/hands_accuracy.json]

Not a speed benchmark: the accuracy side of ``bench/hands.py``. ``mmitf evaluate``'s two checks
that find hands in real images (``model_export/evaluate.py``: ``photo_check`` on
``shared/data/images/hands``, objects laid on each hand's DIP -> TIP and MCP -> TIP lines;
``real_frame_check`` on the annotated tabletop frames) are run for every shipped model twice:
in this environment with ``MMITF_HANDS=onnx`` (the hand models on ONNX Runtime), and by
``--mediapipe-python`` (an environment with the ``mediapipe`` extra) with
``MMITF_HANDS=mediapipe`` (MediaPipe 0.10.21's own runtime). Printed: each model's correct cases
by group on each side and the difference, and the tabletop frames' answers.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import write_results  # noqa: E402

SHARED = ROOT.parent / "shared" / "data" / "images"
MEDIAPIPE_PYTHON = ROOT / ".venv-mediapipe" / "bin" / "python"


def checks() -> dict[str, Any]:
    """Both checks for every model of the shipped weights, on this process's MMITF_HANDS."""
    from app.settings import DEFAULT_WEIGHTS
    from model_export.evaluate import onnx_scorer, photo_check, real_frame_check

    manifest = json.loads((DEFAULT_WEIGHTS / "manifest.json").read_text())
    scorers = {
        entry["kind"]: onnx_scorer(entry["kind"], DEFAULT_WEIGHTS / name)
        for name, entry in manifest["files"].items()
    }
    photos = photo_check(scorers, SHARED / "hands")
    frames = real_frame_check(scorers, SHARED / "tabletop")
    return {
        "hands": os.environ.get("MMITF_HANDS", "onnx"),
        "photo_cases": photos["cases"],
        "photo_rates": photos["rates"],
        "frames": frames["frames"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mediapipe-python", type=Path, default=MEDIAPIPE_PYTHON)
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/hands_accuracy.json")
    parser.add_argument("--side", help=argparse.SUPPRESS)  # the subprocess: print one side
    args = parser.parse_args()
    if args.side:
        print(json.dumps(checks()))
        return
    sides = {}
    for side, python in (("onnx", sys.executable), ("mediapipe", str(args.mediapipe_python))):
        done = subprocess.run(
            [python, str(Path(__file__).resolve()), "--side", side],
            env={**os.environ, "MMITF_HANDS": side}, cwd=ROOT, capture_output=True, text=True,
        )  # fmt: skip
        if done.returncode != 0:
            raise SystemExit(f"the {side} side failed:\n{done.stderr[-3000:]}")
        sides[side] = json.loads(done.stdout.strip().splitlines()[-1])
    onnx, mp = sides["onnx"], sides["mediapipe"]
    print(f"photo cases: {onnx['photo_cases']} (ONNX hands), {mp['photo_cases']} (MediaPipe)")
    print(f"{'model':16} {'group':18} {'onnx':>9} {'mediapipe':>9} {'differ':>6}")
    worst = 0
    for kind, groups in onnx["photo_rates"].items():
        for group, r in groups.items():
            m = mp["photo_rates"][kind][group]
            diff = r["correct"] - m["correct"]
            worst = max(worst, abs(diff))
            print(
                f"{kind:16} {group:18} {r['correct']:4}/{r['n']:<4} {m['correct']:4}/{m['n']:<4} "
                f"{diff:+6d}"
            )
    same_frames = onnx["frames"] == mp["frames"]
    print(f"tabletop frames: {len(onnx['frames'])} hands, answers the same on both: {same_frames}")
    print(f"the largest difference in correct cases of any model and group: {worst}")
    write_results(
        args.out, {"sides": sides, "largest_difference": worst, "frames_same": same_frames}
    )


if __name__ == "__main__":
    main()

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
by group on each side and the difference, and the tabletop frames' answers. First, the hands
themselves: on every photo and tabletop frame (static mode, two hands at most, as the tests
compare them), the hands each side finds and their landmarks' distance from MediaPipe's, over
the hand's size (the diagonal of MediaPipe's landmarks' box): median, 95th percentile, largest.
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
    from app.vision.hands import detector_for, read_rgb

    images = sorted((SHARED / "hands").glob("*.jpg")) + sorted((SHARED / "tabletop").glob("*.jpg"))
    landmarks = {}
    with detector_for(max_hands=2) as detector:
        for path in images:
            found = detector.detect(read_rgb(str(path)))
            landmarks[path.name] = [[h.handedness, h.landmarks.tolist()] for h in found]
    photos = photo_check(scorers, SHARED / "hands")
    frames = real_frame_check(scorers, SHARED / "tabletop")
    return {
        "hands": os.environ.get("MMITF_HANDS", "onnx"),
        "photo_cases": photos["cases"],
        "photo_rates": photos["rates"],
        "frames": frames["frames"],
        "landmarks": landmarks,
    }


def agreement(onnx: dict[str, Any], mp: dict[str, Any]) -> dict[str, Any]:
    """The hands of both sides, image by image (in MediaPipe's order, which both keep)."""
    import numpy as np

    distances, same_count, same_label = [], 0, 0
    for name, ref in mp.items():
        mine = onnx[name]
        same_count += len(mine) == len(ref)
        for (label, a), (ref_label, b) in zip(mine, ref, strict=False):
            b = np.asarray(b)
            size = float(np.linalg.norm(b.max(axis=0) - b.min(axis=0)))
            distances.append(np.linalg.norm(np.asarray(a) - b, axis=1) / size)
            same_label += label == ref_label
    d = np.concatenate(distances) * 100
    return {
        "images": len(mp),
        "same_hand_count": same_count,
        "hands": sum(len(v) for v in mp.values()),
        "same_label": same_label,
        "distance_pct_of_hand_size": {
            "median": round(float(np.median(d)), 4),
            "p95": round(float(np.percentile(d, 95)), 4),
            "max": round(float(d.max()), 4),
        },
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
    hands = agreement(onnx.pop("landmarks"), mp.pop("landmarks"))
    d = hands["distance_pct_of_hand_size"]
    print(
        f"hands: the same number on {hands['same_hand_count']} of {hands['images']} images, "
        f"{hands['hands']} hands, the same label on {hands['same_label']}; landmarks from "
        f"MediaPipe's, % of the hand's size: median {d['median']}, p95 {d['p95']}, max {d['max']}"
    )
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
        args.out,
        {"hands": hands, "sides": sides, "largest_difference": worst, "frames_same": same_frames},
    )


if __name__ == "__main__":
    main()

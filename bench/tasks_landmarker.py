"""MediaPipe 1.5.0's Tasks HandLandmarker against the ONNX Runtime hand tracker, interleaved.

The Tasks ``HandLandmarker`` and the repository's own tracker (``app.vision``) on the same photos
and frames, the two alternating call by call.

What it measures, on core 0 (``--cpu``), ONNX Runtime on one thread, the Tasks landmarker with
``cpu_num_threads`` 1 (``--mp-threads``):

* photos: every ``shared/data/images/hands/*.jpg`` and ``tabletop/frame*.jpg``, the Tasks
  landmarker in IMAGE mode (``num_hands`` 2, detection 0.3, presence 0.5, tracking 0.5) against
  ``HandLandmarker(tracking=False, max_hands=2, min_detection_confidence=0.3)``, image by image,
  the side that goes first alternating: per image the median wall time and the process's CPU
  time (all threads) over the rounds, hands found by each, and per matched hand each landmark's
  distance divided by the hand's size (the diagonal of the ONNX hand's landmark box), with the
  handedness labels compared as each API gives them;
* video: ``tabletop/frame1.jpg`` 60 times, and the same frame shifted 2 px right and 1 px down a
  step, the Tasks landmarker in VIDEO mode (``detect_for_video``) against
  ``HandLandmarker(tracking=True, palm_every=1)``, frame by frame: per-frame wall and CPU time.

The Tasks landmarker's timing includes wrapping the numpy frame in an ``mp.Image`` (a copy): it
is what a caller holding numpy pays. The ONNX detector's includes its ``asyncio.run``.

mediapipe 1.5.0 ships no hand model: the landmarker runs on a ``.task`` bundle of the full palm
detector and landmark model from mediapipe 0.10.21's wheel (``--wheel``), built once into
``--model`` (outside the repository) when that file is missing.

Run it from the repository's root in an environment with mediapipe 1.5.0, onnxruntime and what
``app.vision`` imports (numpy, opencv, pydantic-settings), e.g.::

    PYTHONPATH=. /work/mp15env/bin/python -m bench tasks_landmarker --rounds 5
    PYTHONPATH=. /work/mp15env/bin/python bench/tasks_landmarker.py --rounds 5

Writes ``bench/results/tasks_landmarker.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import platform
import statistics
import sys
import time
import zipfile
from collections.abc import Callable, Sequence
from itertools import permutations
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a plain file: `python bench/tasks_landmarker.py`
    sys.path.insert(0, str(ROOT))

from bench import write_results  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "images"
if not DATA.is_dir():
    DATA = Path("/work/shared/data/images")
WHEEL = Path("/tmp/hx/wheel/mediapipe-0.10.21-cp311-cp311-manylinux_2_28_x86_64.whl")
CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "mmitf"
MODEL = CACHE / "hand_landmarker_0.10.21_full.task"
IN_WHEEL = {
    "hand_detector.tflite": "mediapipe/modules/palm_detection/palm_detection_full.tflite",
    "hand_landmarks_detector.tflite": "mediapipe/modules/hand_landmark/hand_landmark_full.tflite",
}
MATCH = 0.5  # two hands are the same hand when their median landmark distance / size is below
VIDEO_FRAMES = 60
STEP_MS = 33  # the VIDEO mode timestamps: 30 fps

Clock = tuple[float, float]  # (wall, cpu) seconds


def build_bundle(wheel: Path, model: Path) -> dict[str, str]:
    """The ``.task`` bundle from the wheel's two models; their sha256."""
    with zipfile.ZipFile(wheel) as whl:
        files = {name: whl.read(member) for name, member in IN_WHEEL.items()}
    if not model.exists():
        model.parent.mkdir(parents=True, exist_ok=True)
        try:
            from mediapipe.tasks.python.metadata.metadata_writers.model_asset_bundle_utils import (
                create_model_asset_bundle,
            )

            create_model_asset_bundle(files, str(model))
        except ImportError:  # a bundle is a zip of the two, stored
            with zipfile.ZipFile(model, "w", zipfile.ZIP_STORED) as bundle:
                for name, data in files.items():
                    bundle.writestr(name, data)
    return {name: hashlib.sha256(data).hexdigest() for name, data in files.items()}


def tasks_landmarker(model: Path, video: bool, threads: int) -> Any:
    from mediapipe.tasks.python import vision
    from mediapipe.tasks.python.core.base_options import BaseOptions

    options = vision.HandLandmarkerOptions(
        base_options=BaseOptions(model_asset_path=str(model), cpu_num_threads=threads),
        running_mode=vision.RunningMode.VIDEO if video else vision.RunningMode.IMAGE,
        num_hands=2,
        min_hand_detection_confidence=0.3,
        min_hand_presence_confidence=0.5,
        min_tracking_confidence=0.5,
    )
    return vision.HandLandmarker.create_from_options(options)


def onnx_detector(tracking: bool) -> Any:
    try:
        from app.hands.landmarker import HandLandmarker
    except ImportError:  # before the hand path became app/hands/
        from app.vision.hands import HandDetector as HandLandmarker  # type: ignore[no-redef]
    return HandLandmarker(
        max_hands=2, min_detection_confidence=0.3, tracking=tracking, palm_every=1
    )


Hands = list[tuple[np.ndarray, str | None]]  # (21, 2) pixels, the label as the API gives it


def run_tasks(landmarker: Any, rgb: np.ndarray, timestamp_ms: int | None) -> Hands:
    import mediapipe as mp

    image = mp.Image(image_format=mp.ImageFormat.SRGB, data=rgb)
    if timestamp_ms is None:
        result = landmarker.detect(image)
    else:
        result = landmarker.detect_for_video(image, timestamp_ms)
    size = np.array([rgb.shape[1], rgb.shape[0]], dtype=np.float64)
    hands: Hands = []
    for points, labels in zip(result.hand_landmarks, result.handedness, strict=True):
        xy = np.array([[p.x, p.y] for p in points], dtype=np.float64) * size
        hands.append((xy, labels[0].category_name if labels else None))
    return hands


def run_onnx(detector: Any, rgb: np.ndarray) -> Hands:
    return [(np.asarray(h.landmarks, dtype=np.float64), h.handedness) for h in detector.detect(rgb)]


def timed(call: Callable[[], Hands]) -> tuple[Hands, Clock]:
    wall, cpu = time.perf_counter(), time.process_time()
    hands = call()
    return hands, (time.perf_counter() - wall, time.process_time() - cpu)


def hand_size(xy: np.ndarray) -> float:
    return float(np.hypot(*(xy.max(axis=0) - xy.min(axis=0))))


def match(onnx: Hands, tasks: Hands) -> list[tuple[int, int, np.ndarray]]:
    """Pairs (ONNX hand, Tasks hand, 21 distances / the ONNX hand's size), the pairing with the
    least total, a pair kept when its median is under ``MATCH``."""
    cost = {
        (i, j): np.linalg.norm(a[0] - b[0], axis=1) / max(hand_size(a[0]), 1e-9)
        for i, a in enumerate(onnx)
        for j, b in enumerate(tasks)
    }
    best: list[tuple[int, int]] = []
    best_total = float("inf")
    small, large = (onnx, tasks) if len(onnx) <= len(tasks) else (tasks, onnx)

    for chosen in permutations(range(len(large)), len(small)):
        pairs = [
            (i, j) if small is onnx else (j, i)
            for i, j in zip(range(len(small)), chosen, strict=True)
        ]
        total = sum(float(np.median(cost[p])) for p in pairs)
        if total < best_total:
            best, best_total = pairs, total
    return [(i, j, cost[i, j]) for i, j in best if float(np.median(cost[i, j])) < MATCH]


def agreement(onnx: Hands, tasks: Hands) -> dict[str, Any]:
    pairs = match(onnx, tasks)
    return {
        "hands_onnx": len(onnx),
        "hands_tasks": len(tasks),
        "matched": len(pairs),
        "labels_onnx": [h[1] for h in onnx],
        "labels_tasks": [h[1] for h in tasks],
        "pairs": [
            {
                "onnx": i,
                "tasks": j,
                "size_px": round(hand_size(onnx[i][0]), 1),
                "median": round(float(np.median(d)), 4),
                "max": round(float(d.max()), 4),
                "same_label": onnx[i][1] == tasks[j][1],
            }
            for i, j, d in pairs
        ],
        "_distances": [d for _, _, d in pairs],
    }


def ms(seconds: Sequence[float]) -> float:
    return round(1000 * statistics.median(seconds), 2)


def geomean(values: Sequence[float]) -> float:
    return float(np.exp(np.mean(np.log(values)))) if values else float("nan")


def pct(values: np.ndarray, q: float) -> float:
    return round(float(np.percentile(values, q)), 4) if values.size else float("nan")


def photos(args: argparse.Namespace, model: Path) -> dict[str, Any]:
    import cv2

    paths = sorted((args.data / "hands").glob("*.jpg")) + sorted(
        (args.data / "tabletop").glob("frame*.jpg")
    )
    images = {
        f"{p.parent.name}/{p.name}": np.ascontiguousarray(
            cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)
        )
        for p in paths
    }
    tasks = tasks_landmarker(model, video=False, threads=args.mp_threads)
    onnx = onnx_detector(tracking=False)
    threads = threads_now()
    sides: dict[str, Callable[[np.ndarray], Hands]] = {
        "onnx": lambda rgb: run_onnx(onnx, rgb),
        "tasks": lambda rgb: run_tasks(tasks, rgb, None),
    }
    for rgb in images.values():  # warm-up
        for run in sides.values():
            run(rgb)
    clocks: dict[str, dict[str, list[Clock]]] = {n: {s: [] for s in sides} for n in images}
    round_totals: list[dict[str, Clock]] = []
    seen: dict[str, dict[str, Hands]] = {}
    turn = 0
    for _ in range(args.rounds):
        totals = {s: (0.0, 0.0) for s in sides}
        for name, rgb in images.items():
            for _ in range(args.repeats):
                order = list(sides) if turn % 2 == 0 else list(sides)[::-1]
                turn += 1
                for side in order:
                    hands, clock = timed(lambda run=sides[side], rgb=rgb: run(rgb))
                    clocks[name][side].append(clock)
                    seen.setdefault(name, {}).setdefault(side, hands)
                    totals[side] = (totals[side][0] + clock[0], totals[side][1] + clock[1])
        round_totals.append(totals)
    tasks.close()

    rows: dict[str, Any] = {}
    distances: list[np.ndarray] = []
    for name in images:
        row: dict[str, Any] = {}
        for side in sides:
            row[f"{side}_wall_ms"] = ms([c[0] for c in clocks[name][side]])
            row[f"{side}_cpu_ms"] = ms([c[1] for c in clocks[name][side]])
        row["wall_ratio"] = round(row["tasks_wall_ms"] / row["onnx_wall_ms"], 3)
        row["cpu_ratio"] = round(row["tasks_cpu_ms"] / row["onnx_cpu_ms"], 3)
        agree = agreement(seen[name]["onnx"], seen[name]["tasks"])
        distances.extend(agree.pop("_distances"))
        rows[name] = row | agree
    every = np.concatenate(distances) if distances else np.zeros(0)
    pairs = [p for r in rows.values() for p in r["pairs"]]
    per_round = [
        {
            "onnx_wall_s": round(t["onnx"][0], 3),
            "tasks_wall_s": round(t["tasks"][0], 3),
            "wall_ratio": round(t["tasks"][0] / t["onnx"][0], 3),
            "onnx_cpu_s": round(t["onnx"][1], 3),
            "tasks_cpu_s": round(t["tasks"][1], 3),
            "cpu_ratio": round(t["tasks"][1] / t["onnx"][1], 3),
        }
        for t in round_totals
    ]
    return {
        "images": len(images),
        "process_threads": threads,
        "calls_per_image_each": args.rounds * args.repeats,
        "summary": {
            "onnx_wall_ms_median_of_images": ms([r["onnx_wall_ms"] / 1000 for r in rows.values()]),
            "tasks_wall_ms_median_of_images": ms(
                [r["tasks_wall_ms"] / 1000 for r in rows.values()]
            ),
            "wall_ratio_geomean": round(geomean([r["wall_ratio"] for r in rows.values()]), 3),
            "cpu_ratio_geomean": round(geomean([r["cpu_ratio"] for r in rows.values()]), 3),
            "wall_ratio_per_round_totals": [r["wall_ratio"] for r in per_round],
            "cpu_ratio_per_round_totals": [r["cpu_ratio"] for r in per_round],
            "same_hand_count": sum(r["hands_onnx"] == r["hands_tasks"] for r in rows.values()),
            "hands_onnx": sum(r["hands_onnx"] for r in rows.values()),
            "hands_tasks": sum(r["hands_tasks"] for r in rows.values()),
            "matched_hands": len(pairs),
            "landmark_distance_over_size": {
                "landmarks": int(every.size),
                "median": pct(every, 50),
                "p95": pct(every, 95),
                "max": pct(every, 100),
            },
            "per_hand_median_distance": {
                "median": pct(np.array([p["median"] for p in pairs]), 50),
                "p95": pct(np.array([p["median"] for p in pairs]), 95),
            },
            "same_label_matched": sum(p["same_label"] for p in pairs),
        },
        "per_round": per_round,
        "per_image": rows,
    }


def shifted(rgb: np.ndarray, step: int) -> np.ndarray:
    import cv2

    h, w = rgb.shape[:2]
    m = np.array([[1, 0, 2 * step], [0, 1, step]], dtype=np.float64)
    return np.ascontiguousarray(cv2.warpAffine(rgb, m, (w, h), borderMode=cv2.BORDER_REPLICATE))


def video(args: argparse.Namespace, model: Path) -> dict[str, Any]:
    import cv2

    frame = np.ascontiguousarray(
        cv2.cvtColor(cv2.imread(str(args.data / "tabletop" / "frame1.jpg")), cv2.COLOR_BGR2RGB)
    )
    sequences = {
        "static": [frame] * VIDEO_FRAMES,
        "shifted_2px_1px": [shifted(frame, i) for i in range(VIDEO_FRAMES)],
    }
    out: dict[str, Any] = {}
    for seq_name, frames in sequences.items():
        clocks: dict[str, list[Clock]] = {"onnx": [], "tasks": []}
        firsts: dict[str, list[Clock]] = {"onnx": [], "tasks": []}
        counts: dict[str, list[int]] = {"onnx": [], "tasks": []}
        distances: list[np.ndarray] = []
        palm_share: list[float] = []
        round_ratio: list[tuple[float, float]] = []
        for r in range(args.rounds):
            tasks = tasks_landmarker(model, video=True, threads=args.mp_threads)
            onnx = onnx_detector(tracking=True)
            totals = {"onnx": [0.0, 0.0], "tasks": [0.0, 0.0]}
            for i, rgb in enumerate(frames):
                sides: dict[str, Callable[[], Hands]] = {
                    "onnx": lambda d=onnx, rgb=rgb: run_onnx(d, rgb),
                    "tasks": lambda t=tasks, rgb=rgb, i=i: run_tasks(t, rgb, i * STEP_MS),
                }
                order = ["onnx", "tasks"] if (i + r) % 2 == 0 else ["tasks", "onnx"]
                seen: dict[str, Hands] = {}
                for side in order:
                    seen[side], clock = timed(sides[side])
                    (firsts if i == 0 else clocks)[side].append(clock)
                    if i:
                        totals[side][0] += clock[0]
                        totals[side][1] += clock[1]
                    if r == 0:
                        counts[side].append(len(seen[side]))
                if r == 0:
                    distances.extend(d for _, _, d in match(seen["onnx"], seen["tasks"]))
            if r == 0 and hasattr(onnx, "palm_frames") and getattr(onnx, "frames", 0):
                palm_share.append(onnx.palm_frames / onnx.frames)
            round_ratio.append(
                (totals["tasks"][0] / totals["onnx"][0], totals["tasks"][1] / totals["onnx"][1])
            )
            tasks.close()
        every = np.concatenate(distances) if distances else np.zeros(0)
        entry: dict[str, Any] = {"frames": len(frames), "rounds": args.rounds}
        for side in ("onnx", "tasks"):
            entry[f"{side}_wall_ms"] = ms([c[0] for c in clocks[side]])
            entry[f"{side}_cpu_ms"] = ms([c[1] for c in clocks[side]])
            entry[f"{side}_first_frame_wall_ms"] = ms([c[0] for c in firsts[side]])
            entry[f"{side}_hands_per_frame"] = sorted(set(counts[side]))
        entry["wall_ratio"] = round(entry["tasks_wall_ms"] / entry["onnx_wall_ms"], 3)
        entry["cpu_ratio"] = round(entry["tasks_cpu_ms"] / entry["onnx_cpu_ms"], 3)
        entry["wall_ratio_per_round_totals"] = [round(w, 3) for w, _ in round_ratio]
        entry["cpu_ratio_per_round_totals"] = [round(c, 3) for _, c in round_ratio]
        entry["landmark_distance_over_size"] = {
            "landmarks": int(every.size),
            "median": pct(every, 50),
            "p95": pct(every, 95),
        }
        if palm_share:
            entry["onnx_palm_frames_share"] = round(palm_share[0], 3)
        out[seq_name] = entry
    return out


def threads_now() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("Threads:"):
            return int(line.split()[1])
    return -1


def versions() -> dict[str, str]:
    import cv2
    import mediapipe
    import onnxruntime

    return {
        "python": platform.python_version(),
        "mediapipe": mediapipe.__version__,
        "onnxruntime": onnxruntime.__version__,
        "numpy": np.__version__,
        "opencv": cv2.__version__,
    }


def print_table(result: dict[str, Any]) -> None:
    rows = result["photos"]["per_image"]
    width = max(map(len, rows))
    print(
        f"{'image':{width}}  {'onnx ms':>8} {'tasks ms':>8} {'wall x':>6} {'cpu x':>6}  "
        f"{'hands o/t':>9} {'med d/size':>10} {'labels o | t'}"
    )
    for name, r in rows.items():
        med = ",".join(f"{p['median']:.3f}" for p in r["pairs"]) or "-"
        labels = f"{','.join(map(str, r['labels_onnx']))} | {','.join(map(str, r['labels_tasks']))}"
        print(
            f"{name:{width}}  {r['onnx_wall_ms']:8.1f} {r['tasks_wall_ms']:8.1f} "
            f"{r['wall_ratio']:6.2f} {r['cpu_ratio']:6.2f}  "
            f"{r['hands_onnx']:>4}/{r['hands_tasks']:<4} {med:>10} {labels}"
        )
    s = result["photos"]["summary"]
    d = s["landmark_distance_over_size"]
    print(
        f"\nphotos: Tasks/ONNX wall x{s['wall_ratio_geomean']} CPU x{s['cpu_ratio_geomean']} "
        f"(geomean of images; per round {s['wall_ratio_per_round_totals']}); same hand count on "
        f"{s['same_hand_count']}/{result['photos']['images']}; hands {s['hands_onnx']} ONNX, "
        f"{s['hands_tasks']} Tasks, {s['matched_hands']} matched; landmark distance / hand size "
        f"median {d['median']} p95 {d['p95']}; same label {s['same_label_matched']}/"
        f"{s['matched_hands']}"
    )
    for name, v in result["video"].items():
        print(
            f"video {name}: ONNX {v['onnx_wall_ms']} ms ({v['onnx_cpu_ms']} CPU), Tasks "
            f"{v['tasks_wall_ms']} ms ({v['tasks_cpu_ms']} CPU) a frame: wall x{v['wall_ratio']} "
            f"CPU x{v['cpu_ratio']} (per round {v['wall_ratio_per_round_totals']}); hands "
            f"{v['onnx_hands_per_frame']}/{v['tasks_hands_per_frame']}; distance / size median "
            f"{v['landmark_distance_over_size']['median']} p95 "
            f"{v['landmark_distance_over_size']['p95']}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    parser.add_argument("--rounds", type=int, default=5, help="passes over the images and video")
    parser.add_argument("--repeats", type=int, default=1, help="calls per image per round, each")
    parser.add_argument("--cpu", type=int, default=0, help="the core to run on (-1: as started)")
    parser.add_argument(
        "--mp-threads", type=int, default=1, help="Tasks cpu_num_threads (0: its own)"
    )
    parser.add_argument(
        "--model", type=Path, default=MODEL, help="the .task bundle (built if absent)"
    )
    parser.add_argument("--wheel", type=Path, default=WHEEL, help="mediapipe 0.10.21's wheel")
    parser.add_argument("--data", type=Path, default=DATA, help="shared/data/images")
    parser.add_argument("--skip-video", action="store_true")
    parser.add_argument(
        "--out", type=Path, default=ROOT / "bench" / "results" / "tasks_landmarker.json"
    )
    args = parser.parse_args()
    if args.cpu >= 0:
        os.sched_setaffinity(0, {args.cpu})
    started = time.perf_counter()
    models = build_bundle(args.wheel, args.model)
    threads_before = threads_now()
    result: dict[str, Any] = {
        "invoked": " ".join(sys.orig_argv),
        "versions": versions(),
        "nproc": len(os.sched_getaffinity(0)),
        "cpus": os.cpu_count(),
        "affinity": sorted(os.sched_getaffinity(0)),
        "tasks_model": {"bundle": str(args.model), "from": args.wheel.name, "sha256": models},
        "onnx_models": str(ROOT / "weights" / "hands"),
        "options": {
            "rounds": args.rounds,
            "repeats": args.repeats,
            "mp_cpu_num_threads": args.mp_threads,
            "tasks": "num_hands 2, detection 0.3, presence 0.5, tracking 0.5",
            "onnx": "max_hands 2, min_detection_confidence 0.3, 1 intra-op thread",
            "hand_size": "diagonal of the ONNX hand's landmark bounding box",
            "match": f"least total median distance / size, kept under {MATCH}",
        },
        "labels": (
            "as each API gives them: the ONNX path names the person's own hand; the Tasks "
            "landmarker's category_name is compared unchanged"
        ),
    }
    result["photos"] = photos(args, args.model)
    result["process_threads_before_landmarkers"] = threads_before
    result["video"] = {} if args.skip_video else video(args, args.model)
    result["run_s"] = round(time.perf_counter() - started, 1)
    print_table(result)
    write_results(args.out, result)


if __name__ == "__main__":
    main()

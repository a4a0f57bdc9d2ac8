"""Simulated frames against the real tabletop frames, on the measures a person judges by eye.

    python -m bench realism [--out bench/results/realism.json]

Per pointing hand: palm length (wrist -> middle MCP) and index finger length (MCP -> TIP along the
joints) as shares of the image's short side, fingertip-to-target distance in palm lengths, where
the wrist enters (height in the image, 0 = top), and object box widths as shares of the short side.
Real: MediaPipe on ../shared/data/images/tabletop/*.jpg, objects from its annotations.json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.hands.landmarker import HandLandmarker  # noqa: E402
from bench import write_results  # noqa: E402
from model_export.dataset import Sample  # noqa: E402
from model_export.realframes import real_frame_paths, real_sample  # noqa: E402
from model_export.shapes import HandShapes  # noqa: E402
from model_export.synth import SimConfig, generate  # noqa: E402

SHARED = ROOT.parent / "shared" / "data"


def measures(samples: list[Sample]) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {k: [] for k in ("palm", "index", "tip_to_target", "wrist_y",
                                                  "resting_palm", "object_width")}  # fmt: skip
    for s in samples:
        short = min(s.width, s.height)
        out["object_width"] += [(o.box[2] - o.box[0]) / short for o in s.objects if not o.spurious]
        for h in s.hands:
            lm = h.landmarks
            palm = float(np.linalg.norm(lm[9] - lm[0]))
            if h.target is None:
                out["resting_palm"].append(palm / short)
                continue
            out["palm"].append(palm / short)
            index = float(np.linalg.norm(np.diff(lm[5:9], axis=0), axis=1).sum())
            out["index"].append(index / short)
            target = np.asarray(s.objects[h.target].centroid)
            out["tip_to_target"].append(float(np.linalg.norm(target - lm[8])) / palm)
            out["wrist_y"].append(float(lm[0, 1]) / s.height)
    return out


def finger_offsets(n_scenes: int = 30, per_scene: int = 10) -> list[float]:
    """Simulated only: the 3D angle (degrees) between the index finger (MCP -> TIP) and the line
    from the fingertip to the target's middle."""
    from model_export.synth import SimConfig, _pointing_hand, sample_scene

    cfg, out = SimConfig(), []
    for sid in range(n_scenes):
        rng = np.random.default_rng([1, sid])
        scene = sample_scene(sid, rng)
        for _ in range(per_scene):
            target = int(rng.integers(len(scene.objects)))
            hand = _pointing_hand(scene, scene.person.dominant_hand, target, rng, cfg)
            if hand is None:
                continue
            finger = hand.world[8] - hand.world[5]
            to_aim = scene.objects[target].aim_point() - hand.world[8]
            cos = finger @ to_aim / (np.linalg.norm(finger) * np.linalg.norm(to_aim))
            out.append(float(np.degrees(np.arccos(np.clip(cos, -1, 1)))))
    return out


def summary(values: list[float]) -> dict[str, float]:
    if not values:
        return {}
    q = np.quantile(values, [0.1, 0.5, 0.9])
    return {k: round(float(v), 3) for k, v in zip(("p10", "median", "p90"), q, strict=True)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "realism.json")
    args = parser.parse_args()
    shapes = HandShapes.load(SHARED / "hand_shapes")
    _, samples, _ = generate(SimConfig(), shapes)
    with HandLandmarker() as detector:
        real = [real_sample(p, detector) for p in real_frame_paths(SHARED / "images" / "tabletop")]
    sim_m, real_m = measures(samples), measures(real)
    result = {
        k: {"sim": summary(sim_m[k]), "real": [round(v, 3) for v in real_m[k]]} for k in sim_m
    }
    print(f"{'measure':16} {'sim p10':>8} {'median':>8} {'p90':>8}   real frames")
    for k, v in result.items():
        s = v["sim"]
        print(f"{k:16} {s['p10']:8.3f} {s['median']:8.3f} {s['p90']:8.3f}   "
              + ", ".join(f"{x:.3f}" for x in v["real"]))  # fmt: skip
    offsets = summary(finger_offsets())
    result["finger_offset_deg_3d"] = {"sim": offsets, "real": []}
    print(f"{'finger offset 3D°':16} {offsets['p10']:8.3f} {offsets['median']:8.3f} "
          f"{offsets['p90']:8.3f}   (simulated only)")  # fmt: skip
    write_results(args.out, result)


if __name__ == "__main__":
    main()

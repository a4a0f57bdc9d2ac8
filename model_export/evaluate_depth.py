"""``mmitf evaluate --depth``: the depth side (``app/depth/``) on simulated RGB-D frames it was not
tuned on (``model_export/rgbd.py``: scenes 8000 on; the settings were chosen on scenes 7000–7029),
with and without a depth camera's faults.

What it measures, each by viewpoint (across the table, beside it) and by the camera's distance
to the hand:

- the ray's direction error (degrees) against the finger's true line, for each line
  ``app.depth.ray`` offers;
- the pointed place's error (centimetres) against where the true finger line meets the table;
- each object's centre (centimetres) against its true centre;
- the target: the object nearest the ray by 3D angle, top-1, beside MM-ITF's 2D ranking (the
  served default's ONNX file) on the same frames;
- the table's plane against the true table top;
- the hands whose index finger gave no reading: how many still got a ray, and its error.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from app.depth.camera import Intrinsics, Transform
from app.depth.depthmap import DepthMap
from app.depth.hand import place
from app.depth.ray import DEFAULT_LINE, LINES, ray
from app.depth.space import RAY_ERROR_DEG
from app.depth.table import fit_table, hit
from app.depth.targets import positions
from model_export.rgbd import RgbdConfig, RgbdFrame, frames

HELD_OUT = 8000  # the evaluation's first scene; tuning used 7000-7029
DISTANCES = ((0.5, 1.0), (1.0, 1.5), (1.5, 2.0), (2.0, 2.7))
AT = {"1 m": (0.75, 1.25), "2 m": (1.75, 2.25)}


def _angle(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> float:
    return math.degrees(math.acos(float(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)),
                                                -1, 1))))  # fmt: skip


def _stats(values: Iterable[float]) -> dict[str, float | int | None]:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if not v.size:
        return {"n": 0, "median": None, "p90": None}
    return {"n": int(v.size), "median": round(float(np.median(v)), 2),
            "p90": round(float(np.percentile(v, 90)), 2)}  # fmt: skip


def _rows(stream: Iterable[RgbdFrame], scorer: Any) -> list[dict[str, Any]]:
    """One row a pointing hand (and object rows), everything measured on it."""
    from model_export.dataset import hand_items

    out: list[dict[str, Any]] = []
    for fr in stream:
        fx, fy, cx, cy = fr.intrinsics
        w, h = fr.sample.width, fr.sample.height
        intr = Intrinsics.checked(fx, fy, cx, cy, w, h)
        depth = DepthMap.from_array(fr.depth, w, h)
        boxes = [o.box for o in fr.sample.objects]
        hands_boxes = [(*hd.landmarks.min(0), *hd.landmarks.max(0)) for hd in fr.sample.hands]
        to_robot = Transform.checked(fr.to_robot)
        plane = fit_table(depth, intr, [*hands_boxes, *boxes], to_robot, around=boxes)
        # the table top, robot z = 0, in the camera frame: up · X + t_z = 0
        up, true_offset = fr.to_robot[2, :3].copy(), float(fr.to_robot[2, 3])
        table: dict[str, Any] = {"fitted": plane is not None}
        if plane is not None:
            sign = 1.0 if plane.normal @ up > 0 else -1.0
            table["normal_deg"] = _angle(plane.normal * sign, up)
            table["offset_cm"] = abs(sign * plane.offset - true_offset) * 100
        centres = positions(boxes, fr.sample.centroids(), intr, depth, plane)
        items = hand_items([fr.sample])
        scores = scorer(items)
        for j, hd in enumerate(fr.sample.hands):
            truth_ray = fr.rays[j]
            if truth_ray is None or hd.target is None:
                continue
            origin, direction = truth_ray
            row: dict[str, Any] = {
                "id": fr.sample.id,
                "viewpoint": fr.viewpoint,
                "distance_m": float(np.linalg.norm(origin)),
                "finger_dropout": j in fr.finger_dropout,
                "table": table,
                "mmitf_top1": int(np.argmax(scores[j])) == hd.target,
            }
            hand = place(hd.landmarks, intr, depth, fr.shapes[j])
            row["placed_by"] = None if hand is None else hand.placed_by
            for line in LINES:
                est = None if hand is None else ray(hand, line)
                row[f"ray_{line}"] = None if est is None else _angle(est.direction, direction)
            est = None if hand is None else ray(hand, DEFAULT_LINE)
            row["place_cm"] = None
            true_place = fr.places[j]
            if est is not None and plane is not None and true_place is not None:
                found = hit(est, plane, RAY_ERROR_DEG)
                if not isinstance(found, str):
                    row["place_cm"] = float(np.linalg.norm(found.point - true_place)) * 100
            if est is not None:
                angles = [math.inf if c is None else est.angle_to(c) for c in centres]
                row["angle_top1"] = int(np.argmin(angles)) == hd.target
            else:
                row["angle_top1"] = False
            out.append(row)
        for c, truth in zip(centres, fr.objects, strict=True):
            if truth is not None:
                out.append({"object_cm": None if c is None else
                            float(np.linalg.norm(c - truth)) * 100})  # fmt: skip
    return out


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    hands = [r for r in rows if "id" in r]
    objects = [r["object_cm"] for r in rows if "object_cm" in r]
    out: dict[str, Any] = {"pointing_hands": len(hands)}
    out["ray_deg"] = {line: _stats(r[f"ray_{line}"] for r in hands) for line in LINES}
    out["ray_deg_by_viewpoint"] = {
        v: _stats(r[f"ray_{DEFAULT_LINE}"] for r in hands if r["viewpoint"] == v)
        for v in ("across", "beside")
    }
    out["ray_deg_by_distance"] = {
        f"{lo}-{hi} m": _stats(
            r[f"ray_{DEFAULT_LINE}"] for r in hands if lo <= r["distance_m"] < hi
        )
        for lo, hi in DISTANCES
    }
    out["place_cm"] = _stats(r["place_cm"] for r in hands)
    out["place_cm_at"] = {
        name: _stats(r["place_cm"] for r in hands if lo <= r["distance_m"] < hi)
        for name, (lo, hi) in AT.items()
    }
    out["place_cm_by_distance"] = {
        f"{lo}-{hi} m": _stats(r["place_cm"] for r in hands if lo <= r["distance_m"] < hi)
        for lo, hi in DISTANCES
    }
    out["place_cm_by_viewpoint"] = {
        v: _stats(r["place_cm"] for r in hands if r["viewpoint"] == v) for v in ("across", "beside")
    }
    dropped = [r for r in hands if r["finger_dropout"]]
    out["finger_without_depth"] = {
        "hands": len(dropped),
        "with_a_ray": sum(r[f"ray_{DEFAULT_LINE}"] is not None for r in dropped),
        "ray_deg": _stats(r[f"ray_{DEFAULT_LINE}"] for r in dropped),
    }
    out["object_centre_cm"] = {**_stats(objects), "no_reading": sum(o is None for o in objects)}
    share = (lambda key: round(float(np.mean([r[key] for r in hands])), 3)) if hands else None
    out["target_top1"] = {
        "by_3d_angle": share("angle_top1") if share else None,
        "mmitf_2d": share("mmitf_top1") if share else None,
    }
    out["target_top1_by_viewpoint"] = {
        v: {
            "hands": len(seen),
            "by_3d_angle": round(float(np.mean([r["angle_top1"] for r in seen])), 3),
            "mmitf_2d": round(float(np.mean([r["mmitf_top1"] for r in seen])), 3),
        }
        for v in ("across", "beside")
        if (seen := [r for r in hands if r["viewpoint"] == v])
    }
    tables = {r["id"]: r["table"] for r in hands}.values()
    fitted = [t for t in tables if t["fitted"]]
    out["table"] = {
        "frames": len(tables),
        "fitted": len(fitted),
        "normal_deg": _stats(t["normal_deg"] for t in fitted),
        "offset_cm": _stats(t["offset_cm"] for t in fitted),
        "offset_over_5cm": sum(t["offset_cm"] > 5 for t in fitted),
    }
    return out


def evaluate_depth(
    weights: Path, n_scenes: int = 60, frames_per_scene: int = 5, first_scene: int = HELD_OUT
) -> dict[str, Any]:
    """The report (module docstring), with and without the depth camera's faults."""
    from app.inference.engine import manifest_default
    from model_export.evaluate import onnx_scorer

    default = manifest_default(weights) or "mmitf3-gated"
    scorer = onnx_scorer("mmitf", weights / f"{default}.onnx")
    cfg = RgbdConfig(n_scenes=n_scenes, frames_per_scene=frames_per_scene, first_scene=first_scene)
    report: dict[str, Any] = {
        "scenes": f"{first_scene}-{first_scene + n_scenes - 1}",
        "frames_per_scene": frames_per_scene,
        "model_2d": default,
        "line": DEFAULT_LINE,
        "config": asdict(cfg),
    }
    for name, faults in (("with_faults", True), ("without_faults", False)):
        report[name] = summarise(_rows(frames(cfg, faults=faults), scorer))
    return report


def table(report: dict[str, Any]) -> str:
    """The report as the lines ``mmitf evaluate --depth`` prints."""
    lines = [f"simulated RGB-D scenes {report['scenes']}, {report['frames_per_scene']} frames "
             f"each; ray: {report['line']}"]  # fmt: skip
    for name in ("with_faults", "without_faults"):
        r = report[name]
        lines.append(f"{name.replace('_', ' ')}: {r['pointing_hands']} pointing hands")
        for line, s in r["ray_deg"].items():
            lines.append(f"  ray {line:14} error deg  median {s['median']}  p90 {s['p90']}")
        for k, s in r["ray_deg_by_viewpoint"].items():
            lines.append(f"    {k:10} median {s['median']}  p90 {s['p90']}  (n {s['n']})")
        for k, s in r["ray_deg_by_distance"].items():
            lines.append(f"    {k:10} median {s['median']}  p90 {s['p90']}  (n {s['n']})")
        s = r["place_cm"]
        lines.append(f"  pointed place error cm  median {s['median']}  p90 {s['p90']}")
        for k, s in r["place_cm_at"].items():
            lines.append(f"    at {k:7} median {s['median']}  p90 {s['p90']}  (n {s['n']})")
        f = r["finger_without_depth"]
        lines.append(f"  index finger without depth: {f['with_a_ray']} of {f['hands']} got a ray, "
                     f"error median {f['ray_deg']['median']} deg")  # fmt: skip
        o = r["object_centre_cm"]
        lines.append(f"  object centres cm  median {o['median']}  p90 {o['p90']}  "
                     f"(no reading {o['no_reading']} of {o['n'] + o['no_reading']})")  # fmt: skip
        t = r["target_top1"]
        lines.append(f"  target top-1: by 3D angle {t['by_3d_angle']}, MM-ITF 2D {t['mmitf_2d']}")
        for k, t in r["target_top1_by_viewpoint"].items():
            lines.append(f"    {k:10} by 3D angle {t['by_3d_angle']}, MM-ITF 2D {t['mmitf_2d']}  "
                         f"(n {t['hands']})")  # fmt: skip
        for k, s in r["place_cm_by_viewpoint"].items():
            lines.append(f"  pointed place {k:7} median {s['median']}  p90 {s['p90']}  "
                         f"(n {s['n']})")  # fmt: skip
        tb = r["table"]
        lines.append(f"  table: fitted {tb['fitted']} of {tb['frames']}, normal median "
                     f"{tb['normal_deg']['median']} deg, offset median {tb['offset_cm']['median']} "
                     f"cm, over 5 cm {tb['offset_over_5cm']}")  # fmt: skip
    return "\n".join(lines)

"""What depth costs: the server's CPU a frame with and without the 3D side, 640 x 480 and
1280 x 720, over ``POST /predict``.

    python -m bench depth [--requests 40] [--rounds 5] [--out bench/results/depth.json]

One server (``bench/load.py``'s ``Server``, pinned to the server's core, one intra-op thread),
one connection from the client's core sending one request at a time. Four kinds of request, each
with and without the 3D side:

- ``frame``: frame1 of the real tabletop photos at that size (``load.frame``, cropped to 16:9
  for 1280 x 720) with its objects, as multipart; with it, the camera and an aligned 16-bit depth
  PNG (the table plane under a camera 0.8 m up looking down 40 degrees, the hand 25 cm nearer);
- ``keypoints``: a held-out simulated RGB-D frame of that size (``mmitf rgbd``'s request): the
  keypoints as JSON, or as multipart with the depth PNG.

Each request's CPU is the server process's CPU time (user + system, all threads, ``/proc``)
over ``--requests`` requests, divided by them; the kinds are interleaved round by round
(``--rounds``) so that the machine's drift falls on all alike, and each figure is the median of
its rounds. Beside them, in this process, what the 3D side's two steps cost alone: reading the
depth PNG and ``app.depth.space.locate`` (the table's fit, the hands, the objects).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import load, median_s, write_results  # noqa: E402
from bench.procfs import cpu_s  # noqa: E402

SIZES = ((640, 480), (1280, 720))
DOWN = math.radians(40)


def _camera(width: int, height: int) -> dict[str, Any]:
    to_robot = [[1, 0, 0, 0], [0, -math.sin(DOWN), math.cos(DOWN), 0],
                [0, -math.cos(DOWN), -math.sin(DOWN), 0.8], [0, 0, 0, 1]]  # fmt: skip
    f = 0.9 * width
    return {"fx": f, "fy": f, "cx": width / 2, "cy": height / 2, "to_robot": to_robot}


def _depth_for(jpeg: bytes, camera: dict[str, Any]) -> bytes:
    """The table plane the camera sees, the hand in the frame 25 cm nearer: a 16-bit PNG, mm."""
    import cv2
    import numpy as np

    from app.hands.landmarker import HandLandmarker
    from model_export.depth_sim import hand_raised, table_image

    rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR),
                       cv2.COLOR_BGR2RGB)  # fmt: skip
    h, w = rgb.shape[:2]
    with HandLandmarker() as lm:
        hands = lm.detect(rgb)
    if not hands:
        raise RuntimeError(f"no hand found in the {w} x {h} frame")
    intrinsics = [camera[k] for k in ("fx", "fy", "cx", "cy")]
    z = hand_raised(table_image(intrinsics, camera["to_robot"], w, h), hands[0].landmarks, 0.25)
    ok, png = cv2.imencode(".png", np.round(z * 1000).astype(np.uint16))
    assert ok
    return bytes(png)


def _simulated(width: int) -> tuple[dict[str, Any], bytes]:
    """The first held-out simulated RGB-D frame of that width with a pointing hand."""
    from model_export.rgbd import RgbdConfig, as_request, frames

    for fr in frames(RgbdConfig(n_scenes=20, frames_per_scene=5)):
        if fr.sample.width == width and any(r is not None for r in fr.rays):
            request, png, _ = as_request(fr)
            return request, png
    raise RuntimeError(f"no held-out simulated frame {width} wide points")


def requests() -> dict[str, dict[str, Any]]:
    """Each kind's httpx.post keyword arguments, by name (``frame 640x480 depth`` ...)."""
    out: dict[str, dict[str, Any]] = {}
    for w, h in SIZES:
        size = f"{w}x{h}"
        jpeg, objects = load.frame(w, h, crop=(w, h) != (640, 480))
        camera = _camera(w, h)
        png = _depth_for(jpeg, camera)
        plain = {"image": ("f.jpg", jpeg, "image/jpeg"),
                 "objects": ("o.json", json.dumps(objects), "application/json")}  # fmt: skip
        out[f"frame {size}"] = {"files": plain}
        out[f"frame {size} depth"] = {"files": {
            **plain, "camera": ("c.json", json.dumps(camera), "application/json"),
            "depth": ("d.png", png, "image/png")}}  # fmt: skip
        request, sim_png = _simulated(w)
        bare = {k: v for k, v in json.loads(json.dumps(request)).items() if k != "camera"}
        for hand in bare["hands"]:
            hand.pop("world_landmarks")
        out[f"keypoints {size}"] = {"json": bare}
        out[f"keypoints {size} depth"] = {"files": {
            "keypoints": ("k.json", json.dumps(request), "application/json"),
            "depth": ("d.png", sim_png, "image/png")}}  # fmt: skip
    return out


def in_process(kinds: dict[str, dict[str, Any]], repeats: int = 30) -> dict[str, Any]:
    """The depth PNG's read and ``locate`` alone, ms (median of ``repeats``), by frame size."""
    return {
        name.replace("keypoints ", "").replace(" depth", ""): _alone(kw, repeats)
        for name, kw in kinds.items()
        if name.startswith("keypoints") and name.endswith("depth")
    }


def _alone(kw: dict[str, Any], repeats: int) -> dict[str, Any]:
    import copy

    import numpy as np

    from app.depth.space import camera_of, locate, read_depth
    from app.observation import camera_in

    request = json.loads(kw["files"]["keypoints"][1])
    png = kw["files"]["depth"][1]
    w, h = request["image"]["width"], request["image"]["height"]
    cam = camera_of(camera_in(request["camera"]), w, h)
    depth = read_depth(png, cam)
    boxes = [o["box"] for o in request["objects"]]
    objects = [{"box": b, "centroid": [(b[0] + b[2]) / 2, (b[1] + b[3]) / 2]} for b in boxes]
    hands = [{"landmarks": hd["landmarks"], "target": None,
              "ranking": [{"index": i} for i in range(len(objects))]}
             for hd in request["hands"]]  # fmt: skip
    shapes = [np.asarray(hd["world_landmarks"]) for hd in request["hands"]]

    def one_locate() -> None:
        answer = copy.deepcopy({"objects": objects, "hands": hands})
        locate(answer, cam, depth, shapes, [None] * len(objects))

    return {
        "objects": len(objects),
        "hands": len(hands),
        "read_depth_ms": round(median_s(lambda: read_depth(png, cam), repeats, 0) * 1e3, 2),
        "locate_ms": round(median_s(one_locate, repeats, 0) * 1e3, 2),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--requests", type=int, default=40, help="requests a kind, a round")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "depth.json")
    args = p.parse_args()
    import httpx

    kinds = requests()
    server = load.Server({})
    per: dict[str, list[float]] = {k: [] for k in kinds}
    wall: dict[str, list[float]] = {k: [] for k in kinds}
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{server.port}", timeout=30) as c:
            for kw in kinds.values():  # each kind's first requests: its warm-up
                for _ in range(5):
                    r = c.post("/predict", **kw)
                    r.raise_for_status()
            for _ in range(args.rounds):
                for name, kw in kinds.items():
                    before, t = cpu_s(server.proc.pid), time.perf_counter()
                    for _ in range(args.requests):
                        c.post("/predict", **kw).raise_for_status()
                    wall[name].append((time.perf_counter() - t) * 1e3 / args.requests)
                    per[name].append((cpu_s(server.proc.pid) - before) * 1e3 / args.requests)
    finally:
        server.stop()
    rows = {k: {"cpu_ms": round(statistics.median(v), 2),
                "wall_ms": round(statistics.median(wall[k]), 2),
                "cpu_ms_rounds": [round(x, 2) for x in v]} for k, v in per.items()}  # fmt: skip
    ratios = {k: round(rows[k + " depth"]["cpu_ms"] / rows[k]["cpu_ms"], 2)
              for k in kinds if not k.endswith(" depth")}  # fmt: skip
    alone = in_process(kinds)
    print(f"{'request':28} {'CPU ms':>8} {'wall ms':>8}")
    for k, row in rows.items():
        print(f"{k:28} {row['cpu_ms']:8.2f} {row['wall_ms']:8.2f}")
    for k, v in ratios.items():
        extra = rows[k + " depth"]["cpu_ms"] - rows[k]["cpu_ms"]
        print(f"{k}: with depth {v:.2f}x the CPU (+{extra:.2f} ms)")
    for size, v in alone.items():
        print(f"in process, {size}: read the depth PNG {v['read_depth_ms']} ms, locate "
              f"{v['locate_ms']} ms ({v['objects']} objects, {v['hands']} hand(s))")  # fmt: skip
    write_results(args.out, {"requests": args.requests, "rounds": args.rounds, "kinds": rows,
                             "ratios": ratios, "in_process": alone})  # fmt: skip


if __name__ == "__main__":
    main()

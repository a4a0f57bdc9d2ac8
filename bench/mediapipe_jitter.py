"""How much MediaPipe's landmarks move when a real photo changes a little.

    python -m bench mediapipe_jitter [--repeats 20] [--out bench/results/mediapipe_jitter.json]

Each photo of ../shared/data/images (the tabletop frames and the first hand photos) is shifted by up
to 8 px, scaled by ±5 %, turned by ±2°, brightened or darkened by up to 10 %, given pixel noise
(σ = 3) and re-encoded as JPEG (quality 70–95); MediaPipe runs on every version and its landmarks
are mapped back to the original photo. Reported per hand: the landmarks' standard deviation (px,
per axis), that of the index DIP -> TIP direction (degrees), and the share of the variance that is a
translation of the whole hand. The simulator's landmark noise (model_export/synth.py) follows it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.hands.landmarker import HandLandmarker  # noqa: E402
from bench import write_results  # noqa: E402

IMAGES = ROOT.parent / "shared" / "data" / "images"


def perturb(img: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    h, w = img.shape[:2]
    m = cv2.getRotationMatrix2D((w / 2, h / 2), rng.uniform(-2, 2), rng.uniform(0.95, 1.05))
    m[:, 2] += rng.uniform(-8, 8, 2)
    out = cv2.warpAffine(img, m, (w, h), borderMode=cv2.BORDER_REFLECT).astype(np.float64)
    out = np.clip(out * rng.uniform(0.9, 1.1) + rng.normal(0, 3, out.shape), 0, 255).astype(
        np.uint8
    )
    quality = int(rng.integers(70, 96))
    _, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.invertAffineTransform(m)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--photos", type=int, default=10, help="hand photos besides the tabletop")
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/mediapipe_jitter.json")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    files = (
        sorted((IMAGES / "tabletop").glob("*.jpg"))
        + sorted((IMAGES / "hands").glob("*.jpg"))[: args.photos]
    )
    rows = []
    with HandLandmarker(max_hands=2, min_detection_confidence=0.3) as detector:
        for path in files:
            img = cv2.imread(str(path))
            ref = [h.landmarks for h in detector.detect(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))]
            runs: list[list[np.ndarray]] = [[] for _ in ref]
            for _ in range(args.repeats):
                changed, back = perturb(img, rng)
                for hand in detector.detect(cv2.cvtColor(changed, cv2.COLOR_BGR2RGB)):
                    lm = np.c_[hand.landmarks, np.ones(21)] @ back.T
                    dist = [np.linalg.norm(lm[0] - r[0]) for r in ref]
                    if dist and min(dist) < 50:
                        runs[int(np.argmin(dist))].append(lm)
            for j, seen in enumerate(runs):
                if len(seen) < args.repeats // 2:
                    continue
                lms = np.array(seen)
                dev = lms - lms.mean(0)
                finger = lms[:, 8] - lms[:, 7]
                angle = np.degrees(np.arctan2(finger[:, 1], finger[:, 0]))
                angle = (angle - angle.mean() + 180) % 360 - 180
                rows.append({
                    "photo": path.name,
                    "hand": j,
                    "palm_px": round(float(np.linalg.norm(ref[j][9] - ref[j][0])), 1),
                    "landmark_std_px": round(float(np.sqrt((dev**2).mean())), 2),
                    "dip_tip_std_deg": round(float(angle.std()), 2),
                    "shared_share": round(float(21 * (dev.mean(1) ** 2).sum() / (dev**2).sum()), 2),
                })  # fmt: skip
    print(f"{'photo':30} {'hand':>4} {'palm px':>8} {'std px':>7} {'DIP-TIP °':>9} {'shared':>7}")
    for r in rows:
        print(f"{r['photo']:30} {r['hand']:4d} {r['palm_px']:8.0f} {r['landmark_std_px']:7.2f} "
              f"{r['dip_tip_std_deg']:9.2f} {r['shared_share']:7.2f}")  # fmt: skip
    summary = {k: float(np.median([r[k] for r in rows]))
               for k in ("landmark_std_px", "dip_tip_std_deg", "shared_share")}  # fmt: skip
    print("median", {k: round(v, 2) for k, v in summary.items()})
    write_results(args.out, {"hands": rows, "median": summary})


if __name__ == "__main__":
    main()

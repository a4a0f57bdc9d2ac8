"""How fast the simulator writes a dataset and the augmentation streams training batches.

    python -m bench synth [--repeats 3] [--out bench/results/synth.json]

Targets (on a 2-core machine): 30 scenes of about 20 base samples in under 30 s;
augmentation streaming at least 50,000 samples a second into training batches.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import write_results  # noqa: E402
from model_export.augment import AugmentedStream  # noqa: E402
from model_export.dataset import hand_items  # noqa: E402
from model_export.shapes import HandShapes  # noqa: E402
from model_export.synth import SimConfig, generate  # noqa: E402

HAND_SHAPES = ROOT.parent / "shared" / "data" / "hand_shapes"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--stream-samples", type=int, default=500_000)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "synth.json")
    args = parser.parse_args()

    shapes = HandShapes.load(HAND_SHAPES) if HAND_SHAPES.is_dir() else None
    cfg = SimConfig(real_shapes=0.25 if shapes else 0.0)
    gen_s = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        _, samples, _ = generate(cfg, shapes)
        gen_s.append(time.perf_counter() - t)
    items = hand_items(samples)

    rates = []
    stream = AugmentedStream(
        items, batch_size=args.batch_size, seed=0, per_epoch=args.stream_samples
    )
    for epoch in range(args.repeats):
        t = time.perf_counter()
        n = sum(len(batch) for batch in stream.epoch(epoch))
        rates.append(n / (time.perf_counter() - t))

    result = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "generate": {
            "scenes": cfg.n_scenes,
            "base_samples": len(samples),
            "hands": len(items),
            "real_shapes": cfg.real_shapes,
            "seconds_median": round(statistics.median(gen_s), 3),
            "seconds_max": round(max(gen_s), 3),
            "target_seconds": 30,
        },
        "augment": {
            "batch_size": args.batch_size,
            "samples_per_run": args.stream_samples,
            "samples_per_s_median": round(statistics.median(rates)),
            "samples_per_s_min": round(min(rates)),
            "target_samples_per_s": 50_000,
        },
    }
    g, a = result["generate"], result["augment"]
    rows = [
        (
            "generate 30 scenes x 20 frames",
            f"{g['seconds_median']:.2f} s",
            f"{g['seconds_max']:.2f} s",
            "< 30 s",
        ),
        (
            f"augment -> batches of {args.batch_size}",
            f"{a['samples_per_s_median']:,} /s",
            f"{a['samples_per_s_min']:,} /s",
            ">= 50,000 /s",
        ),
    ]
    print(f"{'what':34} {'median':>14} {'worst':>14} {'target':>14}")
    for row in rows:
        print(f"{row[0]:34} {row[1]:>14} {row[2]:>14} {row[3]:>14}")
    write_results(args.out, result)


if __name__ == "__main__":
    main()

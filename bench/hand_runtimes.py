"""The hand models alone on ONNX Runtime and on TFLite's XNNPACK (MediaPipe's own runtime).

    python -m bench hand_runtimes --litert-python /work/litertenv/bin/python
                                  [--wheel mediapipe-0.10.21-...whl] [--runs 100]
                                  [--out bench/results/hand_runtimes.json]

The floor under the image path: each of MediaPipe's four hand models (palm detector and landmark
model, full and lite), one input of batch 1, one thread, on core 0, in

- ``ort``: ONNX Runtime's CPU provider on ``weights/hands/`` (what the service runs: one intra-op
  thread, every graph optimisation), in this environment;
- ``tflite``: the TFLite originals, read out of mediapipe 0.10.21's wheel (``--wheel``), on the
  LiteRT interpreter with its default XNNPACK delegate (the runtime MediaPipe's graphs use),
  ``num_threads`` 1, by ``--litert-python``: an environment with ``ai-edge-litert`` and numpy
  (``python3 -m venv /work/litertenv && /work/litertenv/bin/pip install ai-edge-litert``);

each in a worker process of its own, the sides called in turn one inference at a time, their
order swapped every call. Random inputs in [0, 1]; 5 warm-up calls, then ``--runs`` timed ones
each: median and 90th percentile ms, and the ratio to ONNX Runtime. Then, on ONNX Runtime,
batches of 8 against 8 single calls, per input: what batching gains on this CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MODELS = ("palm_detection_full", "hand_landmark_full", "palm_detection_lite", "hand_landmark_lite")
WHEEL = Path("/tmp/hx/wheel/mediapipe-0.10.21-cp311-cp311-manylinux_2_28_x86_64.whl")
IN_WHEEL = {
    "palm_detection": "mediapipe/modules/palm_detection/{}.tflite",
    "hand_landmark": "mediapipe/modules/hand_landmark/{}.tflite",
}
CORE = 0


def size_of(model: str) -> int:
    return 192 if model.startswith("palm") else 224


def worker() -> None:
    """Answer JSON lines on stdin: ``load`` (side, model, path, batch), ``time``, ``quit``."""
    os.sched_setaffinity(0, {CORE})
    runs: dict[tuple[str, int], Any] = {}
    for line in sys.stdin:
        cmd = json.loads(line)
        if cmd["op"] == "quit":
            break
        key = (cmd["model"], cmd["batch"])
        if cmd["op"] == "load":
            x = np.random.default_rng(0).random(
                (cmd["batch"], size_of(cmd["model"]), size_of(cmd["model"]), 3), dtype=np.float32
            )
            runs[key] = _runner(cmd["side"], cmd["path"], x)
            runs[key]()
            reply: Any = "loaded"
        else:
            t = time.perf_counter()
            runs[key]()
            reply = (time.perf_counter() - t) * 1e3
        print(json.dumps(reply), flush=True)


def _runner(side: str, path: str, x: np.ndarray) -> Any:
    if side == "tflite":
        from ai_edge_litert.interpreter import Interpreter

        it = Interpreter(model_path=path, num_threads=1)
        it.resize_tensor_input(it.get_input_details()[0]["index"], list(x.shape))
        it.allocate_tensors()
        index = it.get_input_details()[0]["index"]
        outs = [d["index"] for d in it.get_output_details()]

        def run_tflite() -> None:
            it.set_tensor(index, x)
            it.invoke()
            [it.get_tensor(i) for i in outs]

        return run_tflite
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = 1, 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    session = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    return lambda: session.run(None, {name: x})


class Worker:
    def __init__(self, python: str) -> None:
        self.proc = subprocess.Popen(
            [python, str(Path(__file__).resolve()), "--worker"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip

    def ask(self, **cmd: Any) -> Any:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the worker for {cmd} ended")
        return json.loads(line)

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write('{"op": "quit"}\n')
        self.proc.stdin.flush()
        self.proc.wait(30)


def stats(times: list[float]) -> dict[str, float]:
    ordered = sorted(times)
    return {
        "median_ms": round(statistics.median(ordered), 3),
        "p90_ms": round(ordered[int(0.9 * (len(ordered) - 1))], 3),
    }


def side_by_side(workers: dict[str, Worker], model: str, runs: int) -> dict[str, Any]:
    """One inference at a time on each side in turn, the order swapped every call."""
    times: dict[str, list[float]] = {side: [] for side in workers}
    for i in range(5 + runs):
        for side in list(workers)[:: 1 if i % 2 else -1]:
            t = workers[side].ask(op="time", model=model, batch=1)
            if i >= 5:
                times[side].append(t)
    row: dict[str, Any] = {side: stats(ts) for side, ts in times.items()}
    row["tflite_over_ort"] = round(row["tflite"]["median_ms"] / row["ort"]["median_ms"], 3)
    return row


def batching(ort: Worker, model: str, path: str, runs: int) -> dict[str, Any]:
    """A batch of 8 against 8 single calls on ONNX Runtime, per input, in turns."""
    ort.ask(op="load", side="ort", model=model, path=path, batch=8)
    per_input: dict[str, list[float]] = {"batch_8": [], "single": []}
    for i in range(5 + runs):
        for which in ("batch_8", "single")[:: 1 if i % 2 else -1]:
            if which == "batch_8":
                t = ort.ask(op="time", model=model, batch=8) / 8
            else:
                t = sum(ort.ask(op="time", model=model, batch=1) for _ in range(8)) / 8
            if i >= 5:
                per_input[which].append(t)
    out: dict[str, Any] = {which: stats(ts) for which, ts in per_input.items()}
    out["ratio"] = round(out["batch_8"]["median_ms"] / out["single"]["median_ms"], 3)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--litert-python", required="--worker" not in sys.argv)
    parser.add_argument("--wheel", type=Path, default=WHEEL, help="mediapipe 0.10.21's wheel")
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/hand_runtimes.json")
    args = parser.parse_args()
    if args.worker:
        worker()
        return
    sys.path.insert(0, str(ROOT))
    from bench import write_results

    os.sched_setaffinity(0, {1})
    workers = {"ort": Worker(sys.executable), "tflite": Worker(args.litert_python)}
    result: dict[str, Any] = {"runs": args.runs, "models": {}, "batch_8_on_ort": {}}
    with tempfile.TemporaryDirectory() as tmp, zipfile.ZipFile(args.wheel) as wheel:
        try:
            for model in MODELS:
                tflite = Path(tmp) / f"{model}.tflite"
                tflite.write_bytes(wheel.read(IN_WHEEL[model.rsplit("_", 1)[0]].format(model)))
                paths = {"ort": str(ROOT / "weights" / "hands" / f"{model}.onnx"),
                         "tflite": str(tflite)}  # fmt: skip
                for side, w in workers.items():
                    w.ask(op="load", side=side, model=model, path=paths[side], batch=1)
                row = result["models"][model] = side_by_side(workers, model, args.runs)
                ort, tfl = row["ort"], row["tflite"]
                print(f"{model:20} ORT {ort['median_ms']:6.2f} ms (p90 {ort['p90_ms']:6.2f})  "
                      f"TFLite+XNNPACK {tfl['median_ms']:6.2f} ms (p90 {tfl['p90_ms']:6.2f})  "
                      f"ratio {row['tflite_over_ort']}", flush=True)  # fmt: skip
                b = result["batch_8_on_ort"][model] = batching(
                    workers["ort"], model, paths["ort"], args.runs // 4
                )
                print(f"{'':20} ORT batch of 8: {b['batch_8']['median_ms']:.2f} ms an input, "
                      f"single {b['single']['median_ms']:.2f}: ratio {b['ratio']}",
                      flush=True)  # fmt: skip
        finally:
            for w in workers.values():
                w.close()
    write_results(args.out, result)


if __name__ == "__main__":
    main()

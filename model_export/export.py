"""Export to ONNX, with a parity check against PyTorch and a padding check, and the manifest.

MM-ITF's graph is written node by node from the trained parameters (``model_export/graph.py``),
with a dynamic batch B and token count T; the parity check runs ONNX Runtime and
PyTorch on the same batches for B in {1, 7, 64} and T in {2, 5, 13, 65} and requires
max |Δ| ≤ 1e-4; the padding check appends padded tokens to a batch and requires the real tokens'
scores to stay within 1e-5. The baseline's MLP exports with a dynamic batch and the same parity
check.
"""

from __future__ import annotations

import io
import json
import warnings
from contextlib import redirect_stdout
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from app.baseline import hand_vector
from app.features import FeatureBatch, encode_batch
from app.inference.engine import BaselineEngine, MMITFEngine
from model_export.graph import write_graph
from model_export.model import MMITF, PointingMLP

PARITY_B = (1, 7, 64)
PARITY_T = (2, 5, 13, 65)
PARITY_TOL = 1e-4
PADDING_TOL = 1e-5
BASELINE_OPSET = 18  # the baseline's MLP, through torch.onnx.export


def random_batch(batch: int, tokens: int, rng: np.random.Generator) -> FeatureBatch:
    """A realistic padded batch: hands and objects in a 640 x 480 frame, 0 .. tokens-1 objects per
    hand (one hand always has all of them, so the batch has exactly ``tokens`` tokens)."""
    n = tokens - 1
    wrist = rng.uniform([100, 50], [540, 300], size=(batch, 1, 2))
    landmarks = wrist + rng.normal(0, 25, size=(batch, 21, 2))
    centroids = rng.uniform([20, 150], [620, 470], size=(batch, n, 2))
    counts = rng.integers(0, n + 1, size=batch)
    counts[0] = n
    size = np.tile([640.0, 480.0], (batch, 1))
    return encode_batch(landmarks, centroids, counts, size, margin=None)


def _torch_inputs(batch: FeatureBatch) -> tuple[torch.Tensor, ...]:
    """MM-ITF's positional arguments: (pose, objects, relation, mask, hand, angles)."""
    names = ("pose", "objects", "relation", "mask", "hand", "angles")
    inputs = batch.as_inputs()
    return tuple(torch.from_numpy(inputs[n]) for n in names)


def export_mmitf(model: MMITF, path: Path) -> list[str]:
    """Write ``path`` (the serving graph of :mod:`model_export.graph`); return the graph's input
    names (mmitf2 does not read ``relation``)."""
    model.eval()
    write_graph(model, path)
    return MMITFEngine(path).input_names


def export_baseline(mlp: PointingMLP, path: Path) -> None:
    mlp.eval()
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings(), redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        torch.onnx.export(
            mlp,
            (torch.zeros(2, 42),),
            str(path),
            input_names=["hand"],
            output_names=["pointing"],
            dynamic_axes={"hand": {0: "B"}, "pointing": {0: "B"}},
            opset_version=BASELINE_OPSET,
            dynamo=False,
        )


@dataclass(frozen=True)
class Check:
    max_abs_diff: float
    cases: int

    def to_json(self) -> dict[str, Any]:
        return {"max_abs_diff": self.max_abs_diff, "cases": self.cases}


def parity_mmitf(model: MMITF, engine: MMITFEngine, seed: int = 0) -> Check:
    """ONNX Runtime against PyTorch on the real tokens of random batches of every (B, T)."""
    rng = np.random.default_rng(seed)
    worst, cases = 0.0, 0
    model.eval()
    with torch.no_grad():
        for b in PARITY_B:
            for t in PARITY_T:
                batch = random_batch(b, t, rng)
                ref = model(*_torch_inputs(batch)).numpy()
                got = engine.scores(batch)
                if got.shape != ref.shape:
                    raise AssertionError(
                        f"ONNX gave {got.shape} for B={b}, T={t}; torch {ref.shape}"
                    )
                real = ~batch.mask
                worst = max(worst, float(np.abs(got - ref)[real].max()))
                cases += 1
    if worst > PARITY_TOL:
        raise AssertionError(f"ONNX and PyTorch differ by {worst:.2e} > {PARITY_TOL:.0e}")
    return Check(worst, cases)


def padding_check(engine: MMITFEngine, seed: int = 1) -> Check:
    """Extra padded tokens leave every real token's score as it was."""
    rng = np.random.default_rng(seed)
    worst, cases = 0.0, 0
    for b, t in ((1, 4), (7, 11), (64, 13)):
        batch = random_batch(b, t, rng)
        extra = 9
        junk = rng.normal(size=(b, extra, 6)).astype(np.float32)  # padding's values must not matter
        padded = FeatureBatch(
            pose=batch.pose,
            objects=np.concatenate([batch.objects, junk[..., :2]], 1),
            relation=np.concatenate([batch.relation, junk[..., 2:3]], 1),
            mask=np.concatenate([batch.mask, np.ones((b, extra), dtype=bool)], 1),
            hand=batch.hand,
            angles=np.concatenate([batch.angles, junk[..., 3:]], 1),
        )
        a = engine.scores(batch)
        p = engine.scores(padded)[:, :t]
        real = ~batch.mask
        worst = max(worst, float(np.abs(a - p)[real].max()))
        cases += 1
    if worst > PADDING_TOL:
        raise AssertionError(f"padding changed real scores by {worst:.2e} > {PADDING_TOL:.0e}")
    return Check(worst, cases)


def parity_baseline(mlp: PointingMLP, engine: BaselineEngine, seed: int = 0) -> Check:
    rng = np.random.default_rng(seed)
    worst, cases = 0.0, 0
    mlp.eval()
    with torch.no_grad():
        for b in PARITY_B:
            landmarks = rng.uniform(0, 640, size=(b, 21, 2))
            ref = mlp(torch.from_numpy(hand_vector(landmarks))).numpy()
            worst = max(worst, float(np.abs(engine.pointing(landmarks) - ref).max()))
            cases += 1
    if worst > PARITY_TOL:
        raise AssertionError(f"ONNX and PyTorch differ by {worst:.2e} > {PARITY_TOL:.0e}")
    return Check(worst, cases)


def io_spec(kind: str, input_names: list[str]) -> dict[str, Any]:
    if kind == "baseline":
        return {
            "inputs": [{"name": "hand", "shape": ["B", 42], "dtype": "float32"}],
            "outputs": [{"name": "pointing", "shape": ["B"], "dtype": "float32"}],
        }
    shapes = {
        "pose": (["B", 21, 2], "float32"),
        "objects": (["B", "T", 2], "float32"),
        "relation": (["B", "T", 1], "float32"),
        "mask": (["B", "T"], "bool"),
        "hand": (["B", 21, 2], "float32"),
        "angles": (["B", "T", 3], "float32"),
    }
    return {
        "inputs": [{"name": n, "shape": shapes[n][0], "dtype": shapes[n][1]} for n in input_names],
        "outputs": [
            {"name": "scores", "shape": ["B", "T"], "dtype": "float32"},
            {"name": "logits", "shape": ["B", "T"], "dtype": "float32"},
        ],
    }


def write_manifest(path: Path, manifest: dict[str, Any]) -> None:
    Path(path).write_text(json.dumps(manifest, indent=1) + "\n")

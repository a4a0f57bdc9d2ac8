"""ONNX Runtime sessions for the exported models: a padded feature batch in, scores out.

``MMITFEngine`` runs ``mmitf3.onnx`` / ``mmitf2.onnx`` (the ONNX contract of
``weights/manifest.json``: inputs ``pose``, ``objects``, ``relation``, ``mask``, output ``scores``);
``BaselineEngine`` runs the baseline's ``baseline_mlp.onnx`` (input ``hand``, output ``pointing``)
and ranks the objects with the line geometry of ``app/baseline.py``. Neither imports torch.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import numpy.typing as npt

from app.baseline import baseline_scores, hand_vector
from app.features import FeatureBatch
from app.inference.calibration import score_logits

# The models a manifest may ship: their names, defined here once, in the order they are shown
# (model_export/variants.py says what each one is and trains it; docs/model.md compares them)
ModelName = Literal[
    "baseline", "mmitf2", "mmitf3", "mmitf2-hand", "mmitf3-hand", "mmitf3-hand-loc", "mmitf3-gated"
]
MODEL_NAMES: tuple[str, ...] = get_args(ModelName)


CPU = "CPUExecutionProvider"
# MMITF_EXECUTION_PROVIDERS' short names; "auto" takes the accelerated ones that are installed
PROVIDERS = {"tensorrt": "TensorrtExecutionProvider", "cuda": "CUDAExecutionProvider", "cpu": CPU}
AUTO = ("TensorrtExecutionProvider", "CUDAExecutionProvider")


def resolve_providers(wanted: Sequence[str], available: Sequence[str] | None = None) -> list[str]:
    """ONNX Runtime's execution providers for ``wanted`` (MMITF_EXECUTION_PROVIDERS), in order
    of preference and ending with the CPU, which runs whatever an accelerator does not take:
    ``auto`` is TensorRT and CUDA where the installed onnxruntime has them; a provider named
    (short, or ONNX Runtime's own name) must be installed, else :class:`WeightsError` says how to
    get it."""
    if available is None:
        import onnxruntime as ort

        available = ort.get_available_providers()
    chosen: list[str] = []
    for name in wanted:
        if name.lower() == "auto":
            chosen += [p for p in AUTO if p in available and p not in chosen]
            continue
        full = PROVIDERS.get(name.lower(), name)
        if full not in available:
            raise WeightsError(
                f"MMITF_EXECUTION_PROVIDERS asks for {name}, which this onnxruntime does not "
                f"have (it has {', '.join(available)}): install the onnxruntime build that "
                "carries it (onnxruntime-gpu for CUDA and TensorRT), or set "
                "MMITF_EXECUTION_PROVIDERS=auto"
            )
        if full not in chosen:
            chosen.append(full)
    return [p for p in chosen if p != CPU] + [CPU]


def make_session(  # type: ignore[no-untyped-def]
    path: Path, *, threads: int = 1, optimize: bool = True, providers: Sequence[str] = (CPU,)
):
    """An ONNX Runtime session on ``providers`` (resolved, :func:`resolve_providers`) with
    ``threads`` intra-op threads."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = (
        ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if optimize
        else ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    )
    return ort.InferenceSession(str(path), sess_options=opts, providers=list(providers))


class OnnxEngine:
    """A model file in an ONNX Runtime session (:func:`make_session`'s options)."""

    def __init__(
        self,
        path: Path,
        *,
        threads: int = 1,
        optimize: bool = True,
        providers: Sequence[str] = (CPU,),
    ) -> None:
        self.path = Path(path)
        self.session = make_session(
            self.path, threads=threads, optimize=optimize, providers=providers
        )


class MMITFEngine(OnnxEngine):
    """MM-ITF in ONNX Runtime."""

    def __init__(self, path: Path, **options: Any) -> None:
        super().__init__(path, **options)
        self.input_names = [i.name for i in self.session.get_inputs()]
        expected = {"pose", "objects", "relation", "mask", "hand", "angles"}
        if not set(self.input_names) <= expected or "pose" not in self.input_names:
            raise ValueError(f"{self.path}: inputs {self.input_names} are not MM-ITF's {expected}")
        self.has_logits = "logits" in {o.name for o in self.session.get_outputs()}

    def _feeds(self, batch: FeatureBatch) -> dict[str, npt.NDArray[np.generic]]:
        return {k: v for k, v in batch.as_inputs().items() if k in self.input_names}

    def scores(self, batch: FeatureBatch) -> npt.NDArray[np.float32]:
        """(B, T) scores for a padded batch; padded tokens' scores are meaningless."""
        (out,) = self.session.run(["scores"], self._feeds(batch))
        return np.asarray(out, dtype=np.float32)

    def run(self, batch: FeatureBatch) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """(B, T) scores and logits (the scores before the sigmoid) in one run. A graph exported
        before it had a ``logits`` output gets them from its scores."""
        if not self.has_logits:
            scores = self.scores(batch)
            return scores, score_logits(scores).astype(np.float32)
        scores, logits = self.session.run(["scores", "logits"], self._feeds(batch))
        return np.asarray(scores, dtype=np.float32), np.asarray(logits, dtype=np.float32)


class BaselineEngine(OnnxEngine):
    """The line baseline: the pointing MLP in ONNX Runtime, the target by geometry."""

    def pointing(self, landmarks: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """P(pointing) for landmarks (B, 21, 2) in pixels."""
        (out,) = self.session.run(["pointing"], {"hand": hand_vector(landmarks)})
        return np.asarray(out, dtype=np.float32).reshape(-1)

    def scores(
        self, landmarks: npt.ArrayLike, centroids: Sequence[npt.ArrayLike]
    ) -> list[npt.NDArray[np.float64]]:
        """Scores (N_b + 1,) per hand: its objects, then the non-object token."""
        lm = np.asarray(landmarks, dtype=np.float64)
        p = self.pointing(lm)
        return [baseline_scores(lm[b], centroids[b], float(p[b])) for b in range(len(lm))]


class WeightsError(RuntimeError):
    """The weights folder cannot be served: a file is missing or differs from the manifest."""


@dataclass(frozen=True)
class LoadedModel:
    name: str  # the manifest's kind: "mmitf3", "mmitf2", "baseline", ...
    file: str
    version: str  # the first 12 hex digits of the file's sha256
    entry: dict[str, Any]  # its manifest entry
    engine: MMITFEngine | BaselineEngine

    @property
    def temperature(self) -> float:
        """The calibration's temperature (``app/inference/calibration.py``); 1 for a file exported
        without one."""
        return float((self.entry.get("calibration") or {}).get("temperature", 1.0))


def sha256(path: Path) -> str:
    """A file's sha256, read in 1 MiB chunks: the manifests' check, for export and serving."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def check_files(
    folder: Path,
    files: Mapping[str, Mapping[str, Any]],
    error: type[Exception],
    manifest: str,
    remedy: str,
) -> None:
    """Every file a manifest lists (name -> entry with its ``sha256``) is in ``folder`` and is that
    file; otherwise ``error``, naming the file and ending with ``remedy``. The shipped weights'
    check and the exported detector's."""
    for name, entry in files.items():
        path = folder / name
        if not path.is_file():
            raise error(f"{path} is named in {manifest} but missing; {remedy}")
        digest = sha256(path)
        if digest != entry["sha256"]:
            raise error(
                f"{path} has sha256 {digest[:12]}…, {manifest} says {entry['sha256'][:12]}…: the "
                f"file is not the one that was exported and checked; {remedy}"
            )


def manifest_default(weights_dir: Path) -> str | None:
    """The model a weights folder's manifest names as its default (``"default"``), if any."""
    path = Path(weights_dir) / "manifest.json"
    if not path.is_file():
        return None
    default = json.loads(path.read_text()).get("default")
    return str(default) if default else None


def resolve_default(
    models: Mapping[str, LoadedModel], setting: str | None, weights_dir: Path
) -> str:
    """The model of requests that name none: ``MMITF_DEFAULT_MODEL``, else the manifest's
    default, else the first model; :class:`WeightsError` when it is not among ``models``."""
    default = setting or manifest_default(weights_dir) or next(iter(models))
    if default not in models:
        given = "MMITF_DEFAULT_MODEL" if setting else "the manifest's default"
        raise WeightsError(
            f"{given} {default} is not among the weights ({', '.join(models)}); set "
            "MMITF_DEFAULT_MODEL to one of them"
        )
    return default


def _read_manifest(manifest_path: Path) -> dict[str, Any]:
    kinds = MODEL_NAMES
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WeightsError(
            f"{manifest_path} cannot be read ({exc}); restore it or re-export with `mmitf export`"
        ) from exc
    files = manifest.get("files") if isinstance(manifest, dict) else None
    if not isinstance(files, dict) or not all(
        isinstance(e, dict) and isinstance(e.get("sha256"), str) and e.get("kind") in kinds
        for e in files.values()
    ):
        raise WeightsError(
            f'{manifest_path} is not a weights manifest: it needs "files", each with a '
            f'"sha256" and a "kind" among {", ".join(kinds)}; re-export with `mmitf export`'
        )
    return dict(manifest)


def _check_graph(
    path: Path, entry: Mapping[str, Any], engine: MMITFEngine | BaselineEngine
) -> None:
    """The graph's inputs are the ones its manifest entry lists (a file of another model, or of
    another export, under the right name and sha256 would otherwise fail on the first request)."""
    listed = [str(i.get("name")) for i in entry.get("inputs", []) if isinstance(i, dict)]
    actual = [i.name for i in engine.session.get_inputs()]
    if listed and sorted(listed) != sorted(actual):
        raise WeightsError(
            f"{path} takes inputs {', '.join(actual)}, but its manifest entry "
            f"({entry['kind']}) lists {', '.join(listed)}: the file is not the model "
            "the manifest describes; re-export with `mmitf export`"
        )


def load_models(
    weights_dir: Path,
    *,
    threads: int = 1,
    optimize: bool = True,
    providers: Sequence[str] = ("auto",),
) -> dict[str, LoadedModel]:
    """Every model of ``weights_dir/manifest.json``, each file checked against its sha256 and its
    graph against the manifest's inputs, in sessions on ``providers`` (MMITF_EXECUTION_PROVIDERS,
    :func:`resolve_providers`); anything wrong is a :class:`WeightsError` that names the file
    and what to do."""
    resolved = resolve_providers(providers)
    weights_dir = Path(weights_dir)
    manifest_path = weights_dir / "manifest.json"
    if not manifest_path.is_file():
        raise WeightsError(
            f"no manifest.json in {weights_dir}: point MMITF_WEIGHTS_DIR at the shipped weights/ "
            "folder, or export models there with `mmitf export`"
        )
    manifest = _read_manifest(manifest_path)
    files = manifest["files"]
    check_files(weights_dir, files, WeightsError, "manifest.json",
                "restore it or re-export with `mmitf export`")  # fmt: skip
    models: dict[str, LoadedModel] = {}
    for name, entry in files.items():
        path = weights_dir / name
        kind = entry["kind"]
        try:
            engine: MMITFEngine | BaselineEngine = (
                BaselineEngine(path, threads=threads, optimize=optimize, providers=resolved)
                if kind == "baseline"
                else MMITFEngine(path, threads=threads, optimize=optimize, providers=resolved)
            )
        except Exception as exc:  # ONNX Runtime's load errors, or MMITFEngine's input check
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise WeightsError(
                f"{path} cannot be loaded as the {kind} model ({first}); re-export with "
                "`mmitf export`"
            ) from exc
        _check_graph(path, entry, engine)
        models[kind] = LoadedModel(kind, name, entry["sha256"][:12], entry, engine)
    if not models:
        raise WeightsError(f"{manifest_path} lists no model files")
    return models

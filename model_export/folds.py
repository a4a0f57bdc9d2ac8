"""Leave-recorder-out folds: each fold's model learns from every recorder but the fold's own, and
is scored on the fold's real shapes; the folds' answers together are the out-of-recorder estimate
of the recipe (``mmitf evaluate --recorder-folds K``).

A fold's model is the shipped recipe with the fold's recorders taken out of everything it learns
from:

- the **pointing head** (gated models) is trained again on the other recorders (seconds);
- the **transformer** is reused as shipped when its simulated data drew no real shape from the
  fold's recorders, and trained again otherwise, on the same simulated scenes drawn again with
  those recorders' shapes left out (``SimConfig.shape_recorders``), on the cross-validation's
  budget (``--cv-epochs``, ``--cv-samples-per-epoch``).

The folds themselves come from ``recorders.recorder_folds``, fixed by the recorders' row counts.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from model_export.dataset import load_dataset
from model_export.recorders import KINIVI, recorder_folds
from model_export.shapes import HandShapes


def data_recorders(data_config: dict[str, Any] | None, all_recorders: Sequence[str]) -> list[str]:
    """The recorders whose real shapes a simulated dataset (its ``meta.json`` config) drew."""
    from model_export.synth import SimConfig

    if not data_config:
        return []
    cfg = SimConfig.from_json(data_config)
    if cfg.real_shapes <= 0:
        return []
    pool = [KINIVI] if cfg.shape_sources == "kinivi" else list(all_recorders)
    if cfg.shape_recorders is not None:
        pool = [r for r in pool if r in cfg.shape_recorders]
    return sorted(pool)


def trained_on(entry: dict[str, Any], all_recorders: Sequence[str]) -> list[str]:
    """Every recorder a shipped file (its manifest entry) learnt from: its training data's real
    shapes and its pointing head's recorders."""
    training = entry.get("training") or {}
    seen = set(data_recorders(training.get("data_config"), all_recorders))
    seen |= set((entry.get("pointing_head") or {}).get("recorders", []))
    return sorted(seen)


def folds_of(shapes: HandShapes, k: int) -> list[tuple[str, ...]]:
    pointing = Counter(shapes.recorder[shapes.pointing].tolist())
    total = Counter(shapes.recorder.tolist())
    return recorder_folds(dict(pointing), dict(total), k)


def fold_models(
    checkpoint: Path,
    data: Path,
    shapes: HandShapes,
    folds: Sequence[Sequence[str]],
    train_cfg: Any,
    *,
    progress: bool = True,
    cache: Path | None = None,
) -> list[Any]:
    """One torch model per fold: the shipped checkpoint's recipe without the fold's recorders.
    A transformer trained again is kept in ``cache`` (a folder), named by what it was trained
    from, and taken from there the next time."""
    from model_export.model import MMITF
    from model_export.pointing import HeadConfig, transformer_config, with_head, without_head
    from model_export.train import load_checkpoint, save_checkpoint

    _, shipped, ckpt = load_checkpoint(checkpoint)
    if not isinstance(shipped, MMITF):
        raise ValueError("the baseline's folds are not built here; fold a model of MM-ITF")
    ds = load_dataset(data)
    data_config = ckpt.get("data_meta", {}).get("config")
    seen = set(data_recorders(data_config, shapes.recorders))
    gated = shipped.cfg.pointing_head
    transformer_cfg = transformer_config(shipped.cfg)
    stored = (ckpt.get("pointing_head") or {}).get("config", {})
    head_cfg = HeadConfig.from_dict(stored)
    models = []
    for k, fold in enumerate(folds):
        if seen & set(fold):
            key = _key(shipped, sorted(seen - set(fold)), train_cfg, ds.meta.get("config"),
                       int(ckpt.get("fold") or 0))  # fmt: skip
            kept = None if cache is None else Path(cache) / f"transformer-{key}.pt"
            if kept is not None and kept.is_file():
                transformer = load_checkpoint(kept)[1]
                note = f"transformer trained again, from {kept.name}"
            else:
                transformer, history = _retrained(ds, data_config, seen - set(fold), shapes,
                                                  transformer_cfg, train_cfg,
                                                  int(ckpt.get("fold") or 0), progress)  # fmt: skip
                if kept is not None:
                    save_checkpoint(kept, "fold", transformer, train_cfg, history)
                note = "transformer trained again"
        else:
            transformer = without_head(shipped) if gated else shipped
            note = "shipped transformer"
        model = transformer
        if gated:
            train = ds.scenes(ds.split.train(int(ckpt.get("fold") or 0)))
            model, _ = with_head(transformer, shapes, fold, train, head_cfg)
        if progress:
            print(f"recorder fold {k}: {len(fold)} recorders held out ({note})", flush=True)
        models.append(model)
    return models


def _retrained(
    ds: Any,
    data_config: dict[str, Any],
    recorders: set[str],
    shapes: HandShapes,
    model_cfg: Any,
    train_cfg: Any,
    fold: int,
    progress: bool,
) -> tuple[Any, Any]:
    """The transformer (and its history) trained on the dataset's training and validation
    scenes of ``fold`` drawn again with real shapes of ``recorders`` only (none: no real
    shapes), on ``train_cfg``'s budget."""
    from model_export.synth import SimConfig, generate
    from model_export.train import train_mmitf

    cfg = SimConfig.from_json(data_config)
    if recorders:
        cfg = replace(cfg, shape_recorders=tuple(sorted(recorders)))
    else:
        cfg = replace(cfg, real_shapes=0.0)
    train_ids, val_ids = set(ds.split.train(fold)), set(ds.split.folds[fold][1])
    _, samples, _ = generate(cfg, shapes if recorders else None, only=train_ids | val_ids)
    train = [s for s in samples if s.scene in train_ids]
    val = [s for s in samples if s.scene in val_ids]
    return train_mmitf(train, val, model_cfg, train_cfg, progress=progress)


def _key(
    model: Any, recorders: Sequence[str], train_cfg: Any, data_config: Any = None, fold: int = 0
) -> str:
    """What a fold's transformer is trained from, as a short hash: the shipped transformer (its
    config without the head, and its weights, not the head's: a head trained again reuses it),
    the recorders, the budget, the dataset it is drawn again from and the scenes' fold."""
    import hashlib
    import json
    from dataclasses import asdict

    from model_export.pointing import transformer_config

    weights = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        if not name.startswith("pointing."):
            weights.update(name.encode())
            weights.update(tensor.detach().cpu().numpy().tobytes())
    text = json.dumps([weights.hexdigest(), asdict(transformer_config(model.cfg)),
                       list(recorders), train_cfg.to_dict(), data_config, fold],
                      sort_keys=True)  # fmt: skip
    return hashlib.sha256(text.encode()).hexdigest()[:12]

"""Training: MM-ITF with per-token binary cross-entropy, and the baseline's pointing MLP.

Both train on the paper's augmentation streamed from ``model_export/augment.py`` (every epoch a
random slice of the (hand, variant) pairs), validate on the un-augmented base samples of the
validation scenes after every epoch, keep the weights of the epoch with the lowest validation loss
and stop early when it has not improved for ``patience`` epochs (accuracy on the few dozen hands of
three scenes moves in steps of a hand or two; the loss is the steadier guide). Seeds fix the
initialisation, the augmentation order and its noise, so a run repeats exactly on the same machine.

A checkpoint (``torch.save``) holds the model's kind and arguments, its weights, the training
arguments and the per-epoch history; :func:`load_checkpoint` rebuilds the model from the stored
arguments, never from code defaults.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor, nn

from app.baseline import hand_vector
from model_export.augment import AugmentedStream, TrainingBatch, make_batch
from model_export.dataset import HandItems, Sample, hand_items
from model_export.model import MMITF, MMITFConfig, PointingMLP

KINDS = ("mmitf3", "mmitf2", "baseline")


@dataclass(frozen=True)
class TrainConfig:
    # 24 x 100k = 2.4M augmented samples at most, about the paper's 2.3M; an hour here (d = 48)
    epochs: int = 24
    samples_per_epoch: int = 100_000  # (hand, variant) pairs per epoch
    batch_size: int = 256
    lr: float = 2e-3
    weight_decay: float = 0.01
    warmup_steps: int = 200
    patience: int = 6
    seed: int = 0
    threads: int = 2
    # not the paper's, and off unless asked for (--turn-negatives): this share of the hands that
    # point at nothing is also turned about its wrist by any angle (augment.turn_hands)
    turn_negatives: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


QUICK = TrainConfig(epochs=2, samples_per_epoch=4096, batch_size=128, warmup_steps=5, patience=2)


@dataclass
class History:
    epochs: list[dict[str, float]] = field(default_factory=list)
    best_epoch: int = -1
    best_val_loss: float = float("inf")
    best_val_accuracy: float = -1.0  # at the best epoch
    seconds: float = 0.0
    # the temperature fitted on the validation scenes after training (model_export/calibrate.py)
    calibration: dict[str, Any] = field(default_factory=dict)


def _batch_tensors(batch: TrainingBatch) -> tuple[Tensor, ...]:
    """(pose, objects, relation, mask, hand, angles): MM-ITF's positional arguments."""
    f = batch.features
    return tuple(torch.from_numpy(x) for x in (f.pose, f.objects, f.relation, f.mask, f.hand,
                                               f.angles))  # fmt: skip


def mmitf_scores(
    model: MMITF, items: HandItems, batch_size: int = 512, *, logits: bool = False
) -> list[npt.NDArray[np.float32]]:
    """Scores of every hand's real tokens (objects, then the non-object token), un-augmented;
    with ``logits``, what the graph's ``logits`` output holds instead (``MMITF.logits``)."""
    model.eval()
    out: list[npt.NDArray[np.float32]] = []
    run = model.logits if logits else model
    with torch.no_grad():
        for start in range(0, len(items), batch_size):
            idx = np.arange(start, min(start + batch_size, len(items)))
            batch = make_batch(items, idx, np.zeros_like(idx), None)
            scores = run(*_batch_tensors(batch)).numpy()
            for row, i in enumerate(idx):
                out.append(scores[row, : items.num_objects[i] + 1].copy())
    return out


def accuracy_of(scores: Sequence[npt.NDArray[np.floating[Any]]], items: HandItems) -> float:
    labels = items.label_index()
    hits = [int(np.argmax(s)) == int(y) for s, y in zip(scores, labels, strict=True)]
    return float(np.mean(hits)) if hits else 0.0


def _lr_at(step: int, total: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def _fit(
    model: nn.Module,
    step_loss: Callable[[TrainingBatch], Tensor],
    validate: Callable[[], tuple[float, float]],
    items: HandItems,
    cfg: TrainConfig,
    progress: bool,
    label: str,
) -> History:
    """The loop both models share: AdamW, warm-up then cosine decay, early stopping."""
    torch.manual_seed(cfg.seed)
    stream = AugmentedStream(
        items,
        batch_size=cfg.batch_size,
        seed=cfg.seed,
        per_epoch=cfg.samples_per_epoch,
        turn_negatives=cfg.turn_negatives,
    )
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    total = cfg.epochs * len(stream)
    history = History()
    best_state: dict[str, Tensor] | None = None
    stale = 0
    step = 0
    start = time.perf_counter()
    for epoch in range(cfg.epochs):
        model.train()
        losses = []
        batches = stream.epoch(epoch)
        if progress and sys.stderr.isatty():
            from tqdm import tqdm

            desc = f"{label} epoch {epoch + 1}/{cfg.epochs}"
            batches = tqdm(batches, total=len(stream), desc=desc, leave=False, mininterval=2.0)
        for batch in batches:
            for group in opt.param_groups:
                group["lr"] = _lr_at(step, total, cfg)
            loss = step_loss(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            losses.append(float(loss.detach()))
            step += 1
        val_acc, val_loss = validate()
        record = {"epoch": epoch + 1, "loss": float(np.mean(losses)), "val_loss": val_loss,
                  "val_accuracy": val_acc}  # fmt: skip
        history.epochs.append(record)
        if progress:
            print(f"{label} epoch {epoch + 1}: loss {record['loss']:.4f}, val loss {val_loss:.4f}, "
                  f"val accuracy {val_acc:.4f}", flush=True)  # fmt: skip
        if val_loss < history.best_val_loss:
            history.best_val_loss, history.best_epoch = val_loss, epoch + 1
            history.best_val_accuracy = val_acc
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            stale = 0
        else:
            stale += 1
            if stale >= cfg.patience:
                break
    if best_state is not None:
        model.load_state_dict(best_state)
    history.seconds = time.perf_counter() - start
    model.eval()
    return history


def train_mmitf(
    train: Sequence[Sample],
    val: Sequence[Sample],
    model_cfg: MMITFConfig,
    cfg: TrainConfig,
    *,
    progress: bool = True,
) -> tuple[MMITF, History]:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    model = MMITF(model_cfg)
    train_items, val_items = hand_items(train), hand_items(val)
    bce = nn.BCEWithLogitsLoss(reduction="none")

    def step_loss(batch: TrainingBatch) -> Tensor:
        logits = model.token_logits(*_batch_tensors(batch))
        mask = torch.from_numpy(batch.features.mask)
        per_token = bce(logits, torch.from_numpy(batch.target))
        real = ~mask
        # each hand weighs the same, whatever its number of objects
        per_hand = (per_token * real).sum(1) / real.sum(1)
        mean: Tensor = per_hand.mean()
        return mean

    def validate() -> tuple[float, float]:
        scores = mmitf_scores(model, val_items)
        losses = []
        for s, y in zip(scores, val_items.label_index(), strict=True):
            p = np.clip(s.astype(np.float64), 1e-7, 1 - 1e-7)
            t = np.zeros_like(p)
            t[y] = 1.0
            losses.append(float(-np.mean(t * np.log(p) + (1 - t) * np.log(1 - p))))
        return accuracy_of(scores, val_items), float(np.mean(losses))

    label = f"mmitf{model_cfg.modalities}"
    history = _fit(model, step_loss, validate, train_items, cfg, progress, label)
    history.calibration = calibrate(mmitf_logits_of(model), val_items, seed=cfg.seed)
    return model, history


LogitsOf = Callable[[Any, npt.NDArray[np.float64]], npt.NDArray[np.float64]]


def mmitf_logits_of(model: MMITF) -> LogitsOf:
    """(feature batch, image sizes) -> (B, T) logits, for calibration."""
    model.eval()

    def logits_of(features: Any, sizes: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        names = ("pose", "objects", "relation", "mask", "hand", "angles")
        inputs = features.as_inputs()
        with torch.no_grad():
            out = model.logits(*(torch.from_numpy(inputs[n]) for n in names))
        return out.numpy().astype(np.float64)

    return logits_of


def baseline_logits_of(mlp: PointingMLP) -> LogitsOf:
    """(feature batch, image sizes) -> (B, T) log scores of the baseline: its MLP and the line
    geometry in pixels, which the normalised features give back with the image sizes."""
    from model_export.calibrate import baseline_feature_logits

    mlp.eval()

    def pointing(landmarks: npt.NDArray[np.float64]) -> npt.NDArray[np.float32]:
        with torch.no_grad():
            p: npt.NDArray[np.float32] = mlp(torch.from_numpy(hand_vector(landmarks))).numpy()
        return p

    return lambda features, sizes: baseline_feature_logits(features, sizes, pointing)


def calibrate(logits_of: LogitsOf, val_items: HandItems, *, seed: int) -> dict[str, Any]:
    """Fit the temperature on the validation hands (``model_export/calibrate.py``)."""
    from model_export.calibrate import (
        VARIANTS_PER_HAND,
        calibration_set,
        fit_temperature,
        nll,
        set_logits,
    )

    cs = calibration_set(val_items, seed=seed)
    logits = set_logits(cs, logits_of)
    labels = cs.items.label_index()
    t = fit_temperature(logits, labels)
    return {
        "temperature": round(t, 4),
        "fitted_on": f"the validation scenes' {len(val_items)} hands, each as it is and in "
        f"{VARIANTS_PER_HAND} augmented variants (seed {seed})",
        "hands": len(labels),
        "nll_t1": round(nll(logits, labels, 1.0), 4),
        "nll": round(nll(logits, labels, t), 4),
    }


def baseline_pointing(mlp: PointingMLP, items: HandItems) -> npt.NDArray[np.float32]:
    """P(pointing) per hand, from the un-augmented landmarks."""
    mlp.eval()
    with torch.no_grad():
        p: npt.NDArray[np.float32] = mlp(torch.from_numpy(hand_vector(items.landmarks))).numpy()
    return p


def train_baseline(
    train: Sequence[Sample], val: Sequence[Sample], cfg: TrainConfig, *, progress: bool = True
) -> tuple[PointingMLP, History]:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    mlp = PointingMLP()
    train_items, val_items = hand_items(train), hand_items(val)
    bce = nn.BCEWithLogitsLoss()
    # the MLP sees only the hand; the augmented landmarks come from the same stream as MM-ITF's
    # (mirroring turns a right hand into a left one, which the MLP must handle too)

    def step_loss(batch: TrainingBatch) -> Tensor:
        size = train_items.image_size[batch.item][:, None, :]
        landmarks = batch.features.pose.astype(np.float64) * size  # back to pixels
        x = torch.from_numpy(hand_vector(landmarks))
        y = torch.from_numpy((train_items.target[batch.item] >= 0).astype(np.float32))
        loss: Tensor = bce(mlp.logits(x), y)
        return loss

    def validate() -> tuple[float, float]:
        p = np.clip(baseline_pointing(mlp, val_items).astype(np.float64), 1e-7, 1 - 1e-7)
        truth = val_items.target >= 0
        loss = -np.mean(np.where(truth, np.log(p), np.log(1 - p)))
        return float(np.mean((p >= 0.5) == truth)), float(loss)

    history = _fit(mlp, step_loss, validate, train_items, cfg, progress, "baseline")
    history.calibration = calibrate(baseline_logits_of(mlp), val_items, seed=cfg.seed)
    return mlp, history


def save_checkpoint(
    path: Path,
    kind: str,
    model: nn.Module,
    train_cfg: TrainConfig,
    history: History,
    extra: dict[str, Any] | None = None,
) -> None:
    if kind == "baseline":
        assert isinstance(model, PointingMLP)
        model_args: dict[str, Any] = {"hidden": model.hidden}
    else:
        assert isinstance(model, MMITF)
        model_args = model.cfg.to_dict()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {
            "kind": kind,
            "model_args": model_args,
            "state_dict": model.state_dict(),
            "train_args": train_cfg.to_dict(),
            "history": asdict(history),
            **(extra or {}),
        },
        path,
    )


def load_checkpoint(path: Path) -> tuple[str, nn.Module, dict[str, Any]]:
    """(kind, model in eval mode, the whole checkpoint)."""
    ckpt: dict[str, Any] = torch.load(path, map_location="cpu", weights_only=False)
    kind = ckpt["kind"]
    model: nn.Module
    if kind == "baseline":
        model = PointingMLP(**ckpt["model_args"])
    else:
        model = MMITF(MMITFConfig(**ckpt["model_args"]))
    model.load_state_dict(ckpt["state_dict"])
    model.eval()
    return kind, model, ckpt

"""The pointing-shape head: P(pointing) from the hand's shape, learnt from the real recorders.

MM-ITF's own "not pointing" token learns what a pointing hand is from the simulator's hands and
one recorder's shapes; on other people's hands it takes peace signs and horns for pointing and a
pointing hand seen from aside for none (issue 27, ``docs/model.md``). The head learns the decision
where the variety is: every real shape of the training recorders (``shapes.py``), each drawn as
the camera could see it:

- turned by any angle in the image and mirrored half the time (either hand, any direction);
- squashed along a random direction by 0.5–1 half the time, as a hand turned out of the image's
  plane is foreshortened;
- noise of 1 % of the hand's size on every coordinate.

Rows are drawn so that each recorder's pointing and not-pointing rows weigh the same (a recorder
with 3,000 frames of one gesture counts as much as one with 100), and pointing and not-pointing
hands half each. Besides the recorders' rows, a share of every batch is the simulated training
scenes' hands (the robot's camera), and a share the simulator's own shapes that no recorder shows
(:func:`posed_hands`: a pinch and the C of "measure", and pointing hands beside them), each seen
by a pinhole from any side: from the palm, the back, along the forearm, as a wearable or a
camera over the shoulder sees a hand. Its input is the ``hand`` feature (``app/features/``);
``model.gate`` combines it with the transformer's ranking.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from app.features import hand_shape
from model_export.dataset import Sample
from model_export.hand import chiral, sample_pose, seen_from, skeleton
from model_export.model import PointingHead
from model_export.shapes import HandShapes

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class HeadConfig:
    # steps and width chosen on the leave-recorder-out folds (docs/model.md)
    steps: int = 6000
    batch_size: int = 256
    lr: float = 2e-3
    weight_decay: float = 0.01
    squash: tuple[float, float] = (0.5, 1.0)  # foreshortening, applied to half the rows
    noise: float = 0.01  # of the hand's size
    # this share of every batch is the simulated training scenes' hands, as the robot's camera
    # sees them (the rest the recorders' webcam shapes)
    sim_share: float = 0.3
    # this share of every batch is :func:`posed_hands` (0 in a head trained before them)
    poses: float = 0.2
    hidden: int = 512  # the MLP's first hidden width (128 before them)
    # learn from the rows that show their class (HandShapes.shows_class); False: the clean rows,
    # as heads before issue 38 did
    shown_only: bool = True
    seed: int = 0
    threads: int = 1

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> HeadConfig:
        """The config a checkpoint stored; one stored before ``poses`` had none."""
        args: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        args.setdefault("poses", 0.0)
        args.setdefault("hidden", 128)
        args.setdefault("shown_only", False)
        return HeadConfig(**args)


# the simulator's shapes of :func:`posed_hands`, drawn in turn: not pointing (the pinch and the C
# of "measure" half of them, which no recorder shows; the rest the generator's hard negatives),
# and pointing (the finger bent at its knuckle, as at a webcam, twice as often as straight)
POSED_NOT_POINTING = ("pinch", "measure", "fist", "pinch", "measure", "half", "pinch", "measure",
                      "thumbs_up", "horns", "peace", "three")  # fmt: skip
POSED_POINTING = ("point_flexed", "point_flexed", "point")
POSED_HANDS = 8000  # drawn once per seed
POSED_POINTING_SHARE = 0.6  # chosen on the folds: 0.5 and 0.7 read fewer pointing hands
END_ON_DEG = 30.0  # a pointing hand is not seen from within this of its index finger's line


@lru_cache(maxsize=4)
def posed_hands(seed: int, n: int = POSED_HANDS) -> tuple[Array, npt.NDArray[np.bool_]]:
    """``n`` simulated hands (landmarks (n, 21, 2), pointing (n,)): POSED_POINTING_SHARE of each
    ten pointing, the kinds of ``POSED_NOT_POINTING`` and ``POSED_POINTING`` in turn, either
    hand, each seen from a random side (``hand.seen_from``; a pointing one never within
    END_ON_DEG of its finger, where it is a dot)."""
    rng = np.random.default_rng([seed, 38])
    out = np.empty((n, 21, 2))
    pointing = np.arange(n) % 10 < round(10 * POSED_POINTING_SHARE)
    turn = np.where(pointing, np.cumsum(pointing), np.cumsum(~pointing)) - 1
    for i in range(n):
        kinds = POSED_POINTING if pointing[i] else POSED_NOT_POINTING
        kind = kinds[turn[i] % len(kinds)]
        world = chiral(skeleton(sample_pose(kind, rng)), "Right" if rng.random() < 0.5 else "Left")
        finger = (world[8] - world[5]) / np.linalg.norm(world[8] - world[5])
        while True:
            out[i], d = seen_from(world, rng)
            if not pointing[i] or abs(float(finger @ d)) < np.cos(np.deg2rad(END_ON_DEG)):
                break
    return out, pointing


def as_seen(rows: Array, rng: np.random.Generator, cfg: HeadConfig) -> Array:
    """Rows (N, 21, 2) turned, mirrored, squashed and jittered as the module docstring says."""
    n = len(rows)
    angle = rng.uniform(0, 2 * np.pi, n)
    c, s = np.cos(angle), np.sin(angle)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (N, 2, 2)
    out = np.einsum("nij,nkj->nki", rot, rows)
    out[rng.random(n) < 0.5, :, 0] *= -1
    heading = rng.uniform(0, np.pi, n)
    u = np.stack([np.cos(heading), np.sin(heading)], -1)[:, None]  # (N, 1, 2)
    k = np.where(rng.random(n) < 0.5, rng.uniform(*cfg.squash, n), 1.0)[:, None, None]
    out = out + (k - 1) * (out * u).sum(-1, keepdims=True) * u
    size = np.linalg.norm(out - out[:, :1], axis=-1).max(1)[:, None, None]
    noisy: Array = out + rng.normal(0, cfg.noise, out.shape) * size
    return noisy


def _weights(shapes: HandShapes, rows: npt.NDArray[np.int64]) -> Array:
    """Sampling weights of ``rows``: each recorder's pointing and not-pointing rows as much as
    another's, and pointing and not-pointing half each."""
    key = np.char.add(shapes.recorder[rows], np.where(shapes.pointing[rows], ":p", ":n"))
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    w = 1.0 / counts[inverse]
    pointing = shapes.pointing[rows]
    if not pointing.any() or pointing.all():
        raise ValueError("the head's recorders must hold pointing and not-pointing rows")
    w = np.where(pointing, 0.5 / w[pointing].sum(), 0.5 / w[~pointing].sum()) * w
    out: Array = w / w.sum()
    return out


def sim_hands(samples: Sequence[Sample], shapes: HandShapes | None, leave_out: Sequence[str] = ()
              ) -> tuple[Array, npt.NDArray[np.bool_]]:  # fmt: skip
    """The hands of simulated samples (landmarks (M, 21, 2) in pixels, pointing (M,)), without
    those whose real shape came from a recorder of ``leave_out``."""
    out, pointing = [], []
    for s in samples:
        for h in s.hands:
            real = h.shape.startswith("real:") and bool(leave_out)
            if real and (shapes is None or shapes.recorder[int(h.shape[5:])] in leave_out):
                continue
            out.append(h.landmarks)
            pointing.append(h.pointing)
    return np.array(out, dtype=np.float64).reshape(-1, 21, 2), np.array(pointing, dtype=bool)


def train_pointing_head(
    shapes: HandShapes,
    recorders: Sequence[str],
    cfg: HeadConfig = HeadConfig(),
    simulated: tuple[Array, npt.NDArray[np.bool_]] | None = None,
) -> tuple[PointingHead, dict[str, Any]]:
    """The head trained on every row of ``recorders`` and, for ``cfg.sim_share`` of each batch,
    the ``simulated`` hands (:func:`sim_hands`); and a record of how (for the manifest)."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    rows = np.flatnonzero(np.isin(shapes.recorder, list(recorders))
                          & (shapes.shows_class if cfg.shown_only else shapes.clean))  # fmt: skip
    p = _weights(shapes, rows)
    head = PointingHead(cfg.hidden)
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    bce = nn.BCEWithLogitsLoss()
    target = torch.from_numpy(shapes.pointing.astype(np.float32))
    n_sim = round(cfg.sim_share * cfg.batch_size) if simulated is not None else 0
    n_posed = round(cfg.poses * cfg.batch_size)
    start = time.perf_counter()
    posed = posed_hands(cfg.seed) if n_posed else None
    head.train()
    for _ in range(cfg.steps):
        batch = rng.choice(rows, cfg.batch_size - n_sim - n_posed, p=p)
        lm, y = shapes.rows[batch], target[batch]
        for pool, k in ((simulated, n_sim), (posed, n_posed)):
            if pool is not None and k:
                pick = rng.integers(0, len(pool[0]), k)
                lm = np.concatenate([lm, pool[0][pick]])
                y = torch.cat([y, torch.from_numpy(pool[1][pick].astype(np.float32))])
        hand = torch.from_numpy(hand_shape(as_seen(lm, rng, cfg)).astype(np.float32))
        loss = bce(head.one_view(hand), y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    head.eval()
    record = {
        "recorders": sorted(recorders),
        "rows": len(rows),
        "pointing_rows": int(shapes.pointing[rows].sum()),
        "simulated_hands": 0 if simulated is None else len(simulated[0]),
        "posed_hands": 0 if posed is None else len(posed[0]),
        "config": cfg.to_dict(),
        "seconds": round(time.perf_counter() - start, 1),
    }
    return head, record


def head_pointing(head: PointingHead, landmarks: Array) -> npt.NDArray[np.float64]:
    """P(pointing) of hands (N, 21, 2) in pixels."""
    with torch.no_grad():
        z = head(torch.from_numpy(hand_shape(landmarks).astype(np.float32)))
    out: npt.NDArray[np.float64] = torch.sigmoid(z).numpy().astype(np.float64)
    return out


def gated_model(transformer: Any, head: PointingHead) -> Any:
    """A trained MM-ITF without a head and a trained head -> the gated MM-ITF (a new module; its
    config is the transformer's with ``pointing_head``)."""
    from model_export.model import MMITF

    if transformer.cfg.pointing_head:
        raise ValueError("the transformer already has a pointing head")
    model = MMITF(replace(transformer.cfg, pointing_head=True, pointing_hidden=head.hidden))
    missing, unexpected = model.load_state_dict(transformer.state_dict(), strict=False)
    if unexpected or any(not k.startswith("pointing.") for k in missing):
        raise ValueError(f"the transformer's weights do not fit: {missing} {unexpected}")
    assert model.pointing is not None
    model.pointing.load_state_dict(head.state_dict())
    model.eval()
    return model


def transformer_config(cfg: Any) -> Any:
    """A gated MM-ITF's config without its head (the head's width back to its default)."""
    from model_export.model import MMITFConfig

    return replace(cfg, pointing_head=False, pointing_hidden=MMITFConfig.pointing_hidden)


def without_head(model: Any) -> Any:
    """A gated MM-ITF's transformer alone (a new module, the head's weights left out)."""
    from model_export.model import MMITF

    transformer = MMITF(transformer_config(model.cfg))
    transformer.load_state_dict({n: v for n, v in model.state_dict().items()
                                 if not n.startswith("pointing.")})  # fmt: skip
    transformer.eval()
    return transformer


def transformer_of(path: Path, model_cfg: Any) -> tuple[Any, Any, Any]:
    """The trained transformer of a checkpoint, its history and training arguments; it must be
    the model ``model_cfg`` describes, without a head (ValueError otherwise)."""
    from model_export.model import MMITF
    from model_export.train import History, TrainConfig, load_checkpoint

    kind, model, ckpt = load_checkpoint(path)
    if not isinstance(model, MMITF) or asdict(model.cfg) != asdict(model_cfg):
        raise ValueError(f"{path} holds {kind}, not this model's transformer ({model_cfg})")
    history = History(**{k: v for k, v in ckpt["history"].items() if k != "calibration"})
    return model, history, TrainConfig(**ckpt["train_args"])


def with_head(
    transformer: Any,
    shapes: HandShapes,
    leave_out: Sequence[str],
    train: Sequence[Sample],
    cfg: HeadConfig = HeadConfig(),
) -> tuple[Any, dict[str, Any]]:
    """The transformer gated by a head trained on every recorder but ``leave_out`` and on the
    simulated training hands ``train`` (none whose shape came from a recorder left out)."""
    recorders = [r for r in shapes.recorders if r not in leave_out]
    head, record = train_pointing_head(shapes, recorders, cfg, sim_hands(train, shapes, leave_out))
    return gated_model(transformer, head), record

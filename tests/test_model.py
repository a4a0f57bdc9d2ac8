from __future__ import annotations

import pytest

# the training side: a serving install (no train extra) skips these
pytest.importorskip("torch", reason="needs the train extra")

import numpy as np
import torch

from app.features import encode_batch
from model_export.model import MMITF, MMITFConfig, PointingMLP, count_parameters

# A padded batch, or another batch shape, may take other CPU kernels (other blocking, other SIMD
# paths) than the unpadded one; on some processors the scores then differ by about 1e-7. Scores
# lie in [0, 1], so 1e-6 is far below any difference that would change a ranking, and far above
# that rounding. The ONNX parity checks hold exported files to the same kind of bound.
ATOL = 1e-6


def batch(b: int, n: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    rng = np.random.default_rng(seed)
    lm = rng.uniform(100, 400, size=(b, 21, 2))
    cen = rng.uniform(0, 640, size=(b, n, 2)) * [1, 0.75]
    counts = rng.integers(0, n + 1, size=b)
    counts[0] = n
    f = encode_batch(lm, cen, counts, np.tile([640.0, 480.0], (b, 1)))
    return tuple(torch.from_numpy(v) for v in f.as_inputs().values())


@pytest.mark.parametrize(
    ("modalities", "hand_shape"), [(2, "none"), (3, "none"), (2, "channel"), (3, "channel")]
)
def test_padding_never_changes_real_scores(modalities: int, hand_shape: str) -> None:
    torch.manual_seed(0)
    model = MMITF(MMITFConfig(modalities=modalities, hand_shape=hand_shape)).eval()
    pose, objects, relation, mask, hand, angles = batch(5, 6)
    extra = 7
    junk = torch.randn(5, extra, 3)
    padded = (
        pose,
        torch.cat([objects, junk[..., :2]], 1),
        torch.cat([relation, junk[..., 2:]], 1),
        torch.cat([mask, torch.ones(5, extra, dtype=torch.bool)], 1),
        hand,
        torch.cat([angles, junk], 1),
    )
    with torch.no_grad():
        a = model(pose, objects, relation, mask, hand, angles)
        b = model(*padded)[:, : objects.shape[1]]
    real = ~mask
    torch.testing.assert_close(b[real], a[real], rtol=0, atol=ATOL)
    assert (a >= 0).all() and (a <= 1).all()


def test_the_two_modality_model_ignores_the_angles() -> None:
    torch.manual_seed(0)
    model = MMITF(MMITFConfig(modalities=2)).eval()
    pose, objects, relation, mask, *_ = batch(3, 4)
    with torch.no_grad():
        torch.testing.assert_close(
            model(pose, objects, -relation, mask),
            model(pose, objects, relation, mask),
            rtol=0,
            atol=ATOL,
        )
    three = MMITF(MMITFConfig(modalities=3)).eval()
    with torch.no_grad():
        moved = three(pose, objects, relation, mask) - three(pose, objects, -relation, mask)
    # the three-modality model reads them: far more than rounding apart
    assert moved.abs().max() > 1000 * ATOL


def test_only_the_hand_shape_models_read_the_hand() -> None:
    pose, objects, relation, mask, hand, _ = batch(3, 4)
    other = torch.flip(hand, dims=[1])  # another shape at the same landmarks' positions
    torch.manual_seed(0)
    paper = MMITF(MMITFConfig(modalities=3)).eval()
    with torch.no_grad():
        torch.testing.assert_close(
            paper(pose, objects, relation, mask, other),
            paper(pose, objects, relation, mask, hand),
            rtol=0,
            atol=ATOL,
        )
        assert torch.equal(
            paper(pose, objects, relation, mask), paper(pose, objects, relation, mask, hand)
        )  # the same computation: None and a tensor it never reads
    for mode in ("channel", "token", "both"):
        model = MMITF(MMITFConfig(modalities=3, hand_shape=mode)).eval()
        with torch.no_grad():
            moved = model(pose, objects, relation, mask, hand) - model(
                pose, objects, relation, mask, other
            )
        assert moved.abs().max() > 100 * ATOL, mode  # untrained: small, yet far above rounding
        with pytest.raises(ValueError, match="hand's shape"):
            model(pose, objects, relation, mask)


def test_the_three_angle_model_reads_angles_instead_of_relation() -> None:
    pose, objects, relation, mask, hand, angles = batch(3, 4)
    torch.manual_seed(0)
    model = MMITF(MMITFConfig(finger_angles=True)).eval()
    with torch.no_grad():
        a = model(pose, objects, relation, mask, hand, angles)
        torch.testing.assert_close(
            model(pose, objects, -relation, mask, hand, angles), a, rtol=0, atol=ATOL
        )
        moved = model(pose, objects, relation, mask, hand, angles.flip(-1)) - a
    assert moved.abs().max() > 100 * ATOL  # the two other lines matter
    with pytest.raises(ValueError, match="three angles"):
        model(pose, objects, relation, mask, hand)


def fanned_batch(b: int, n: int, seed: int) -> tuple[torch.Tensor, ...]:
    """Hands whose objects lie at well-separated angles from the finger (0°, 25°, 50°, ...), in a
    random order, so any choice of target is learnable from the angles alone."""
    rng = np.random.default_rng(seed)
    lm = rng.uniform(200, 300, size=(b, 21, 2))
    cen = np.zeros((b, n, 2))
    for i in range(b):
        finger = lm[i, 8] - lm[i, 7]
        base = np.arctan2(finger[1], finger[0])
        for j, k in enumerate(rng.permutation(n)):
            a = base + np.radians(25 * k) * (1 if k % 2 else -1)
            cen[i, j] = lm[i, 8] + rng.uniform(60, 150) * np.array([np.cos(a), np.sin(a)])
    f = encode_batch(lm, cen, np.full(b, n), np.tile([640.0, 480.0], (b, 1)), margin=None)
    return tuple(torch.from_numpy(v) for v in f.as_inputs().values())


@pytest.mark.slow
def test_the_model_overfits_a_tiny_batch() -> None:
    torch.manual_seed(0)
    model = MMITF(MMITFConfig(dropout=0.0))
    pose, objects, relation, mask, *_ = fanned_batch(8, 5, seed=3)
    # arbitrary labels: an object for six hands, the non-object token (index 5) for two
    labels = torch.tensor([0, 1, 2, 3, 4, 0, 5, 5])
    target = torch.zeros(mask.shape)
    target[torch.arange(8), labels] = 1.0
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(1000):
        logits = model.logits(pose, objects, relation, mask)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits[~mask], target[~mask])
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        scores = model(pose, objects, relation, mask).masked_fill(mask, -1)
    assert torch.equal(scores.argmax(1), labels)
    assert float(loss.detach()) < 0.05


def test_config_is_checked_and_round_trips() -> None:
    with pytest.raises(ValueError):
        MMITFConfig(d_model=30)
    with pytest.raises(ValueError):
        MMITFConfig(modalities=4)
    with pytest.raises(ValueError, match="hand_shape"):
        MMITFConfig(hand_shape="wrist")
    cfg = MMITFConfig(d_model=32, heads=2, ffn=64)
    assert MMITFConfig().d_model == 48
    assert MMITFConfig(**cfg.to_dict()) == cfg
    assert count_parameters(MMITF(cfg)) < count_parameters(MMITF(MMITFConfig()))


def test_pointing_mlp_outputs_probabilities() -> None:
    mlp = PointingMLP().eval()
    with torch.no_grad():
        p = mlp(torch.randn(4, 42))
    assert p.shape == (4,) and ((p >= 0) & (p <= 1)).all()

"""The pointing-shape head and the gated model: the views, the sampling, the training on real
recorders, and the gate's probabilities in PyTorch and in the exported graph."""

from __future__ import annotations

import pytest

# the training side: a serving install (no train extra) skips these
pytest.importorskip("torch", reason="needs the train extra")

import numpy as np
import torch

from app.features import hand_shape
from app.inference.engine import MMITFEngine
from model_export.export import export_mmitf, padding_check, parity_mmitf, random_batch
from model_export.model import MMITF, MMITFConfig, PointingHead, gate, view_matrices
from model_export.pointing import (
    HeadConfig,
    _weights,
    as_seen,
    gated_model,
    head_pointing,
    posed_hands,
    sim_hands,
    train_pointing_head,
    without_head,
)

GATED = MMITFConfig(hand_shape="token", finger_angles=True, relation_location=True,
                    pointing_head=True)  # fmt: skip


def test_the_head_s_logit_hardly_moves_with_the_hand_s_direction_or_side() -> None:
    torch.manual_seed(0)
    head = PointingHead().eval()
    hand = torch.from_numpy(hand_shape(np.random.default_rng(0).normal(size=(4, 21, 2))))
    views = view_matrices()
    assert views.shape == (2, 32)
    with torch.no_grad():
        base = head(hand.float())
        for k in range(16):  # each of its own views gives exactly the same logit
            turned = (hand.float().reshape(-1, 2) @ views[:, 2 * k : 2 * k + 2]).reshape(4, 21, 2)
            torch.testing.assert_close(head(turned), base, atol=1e-5, rtol=0)
        # the mean over views is not any single view's logit
        assert not torch.allclose(head.one_view(hand.float()), base)


def test_as_seen_turns_and_squashes_a_hand_but_keeps_its_wrist() -> None:
    rng = np.random.default_rng(1)
    rows = np.random.default_rng(2).normal(size=(200, 21, 2))
    rows -= rows[:, :1]
    seen = as_seen(rows, rng, HeadConfig())
    assert seen.shape == rows.shape
    size = np.linalg.norm(rows, axis=-1).max(1)
    assert (np.abs(seen[:, 0]).max(1) < 0.05 * size).all()  # noise only, of 1 % of the size
    spread = np.linalg.norm(seen, axis=-1).max(1) / np.linalg.norm(rows, axis=-1).max(1)
    assert spread.max() <= 1.05 and spread.min() >= 0.45  # squashed at most by half


def test_each_recorder_weighs_the_same_and_pointing_half(hand_shapes) -> None:
    rows = np.flatnonzero(hand_shapes.clean)
    w = _weights(hand_shapes, rows)
    assert w.sum() == pytest.approx(1.0)
    pointing = hand_shapes.pointing[rows]
    assert w[pointing].sum() == pytest.approx(0.5)
    per = {r: w[(hand_shapes.recorder[rows] == r) & ~pointing].sum()
           for r in hand_shapes.recorders}  # fmt: skip
    assert max(per.values()) == pytest.approx(min(per.values()))
    with pytest.raises(ValueError, match="pointing and not-pointing rows"):
        _weights(hand_shapes, rows[~pointing])


def test_the_head_learns_pointing_from_real_recorders_and_keeps_its_record(hand_shapes) -> None:
    """A short training on three recorders tells the pointing shapes of a fourth, never seen,
    from its fists and palms far better than chance."""
    train = ["ksackvil/virtual-trackpad", "Insitee/ASL", "BubuPenguin/OpenCV-Workshop"]
    head, record = train_pointing_head(hand_shapes, train, HeadConfig(steps=300))
    assert record["recorders"] == sorted(train) and record["pointing_rows"] > 500
    assert record["config"]["steps"] == 300 and record["simulated_hands"] == 0
    assert record["posed_hands"] == len(posed_hands(0)[0]) and head.hidden == 512
    other = (hand_shapes.recorder == "Bikrm10/Hand-gesture-detection") & hand_shapes.clean
    rows = np.flatnonzero(other & np.isin(hand_shapes.family, ["point", "fist", "palm"]))
    p = head_pointing(head, hand_shapes.rows[rows] * 300.0)  # pixels: scale drops out
    right = (p > 0.5) == hand_shapes.pointing[rows]
    assert right.mean() > 0.85


def test_simulated_hands_leave_out_the_shapes_of_left_out_recorders(hand_shapes) -> None:
    from model_export.dataset import HandRecord, Sample

    kinivi_row = int(np.flatnonzero(hand_shapes.recorder == hand_shapes.recorders[-1])[0])
    other_row = int(np.flatnonzero(hand_shapes.recorder == "Insitee/ASL")[0])
    hands = [HandRecord("Right", np.zeros((21, 2)), None, shape="sim"),
             HandRecord("Right", np.ones((21, 2)), 0, shape=f"real:{kinivi_row}"),
             HandRecord("Left", np.ones((21, 2)), None, shape=f"real:{other_row}")]  # fmt: skip
    sample = Sample("s", 0, 0, 640, 480, [], hands)
    lm, pointing = sim_hands([sample], hand_shapes)
    assert lm.shape == (3, 21, 2) and pointing.tolist() == [False, True, False]
    lm, pointing = sim_hands([sample], hand_shapes, [hand_shapes.recorders[-1]])
    assert len(lm) == 2 and pointing.tolist() == [False, False]


def test_the_gate_gives_probabilities_that_keep_the_transformer_s_ranking() -> None:
    torch.manual_seed(0)
    b = random_batch(5, 7, np.random.default_rng(3))
    z = torch.randn(5, 7)
    h = torch.tensor([-3.0, -0.5, 0.0, 0.5, 3.0])
    objects, mask = torch.from_numpy(b.objects), torch.from_numpy(b.mask)
    logp = gate(z, h, objects, mask)
    p = torch.exp(logp)
    torch.testing.assert_close(p.sum(1), torch.ones(5))
    assert (p[mask] == 0).all()  # padding has no probability
    for r in range(5):
        n = int((~mask[r]).sum()) - 1  # the non-object token is the last real one
        # P(none) is the head's 1 - p; among no objects it is 1
        none = float(torch.sigmoid(-h[r])) if n else 1.0
        assert p[r, n] == pytest.approx(none, abs=1e-6)
        # among the objects the order is the transformer's
        assert torch.equal(torch.argsort(p[r, :n]), torch.argsort(z[r, :n]))


def test_a_gated_model_exports_with_parity_and_its_scores_sum_to_one(tmp_path) -> None:
    torch.manual_seed(1)
    model = MMITF(GATED).eval()
    export_mmitf(model, tmp_path / "gated.onnx")
    engine = MMITFEngine(tmp_path / "gated.onnx")
    assert engine.input_names == ["pose", "objects", "angles", "mask", "hand"]
    assert parity_mmitf(model, engine).max_abs_diff <= 1e-4
    assert padding_check(engine).max_abs_diff <= 1e-5
    batch = random_batch(6, 9, np.random.default_rng(4))
    scores, logits = engine.run(batch)
    real = ~batch.mask
    np.testing.assert_allclose((scores * real).sum(1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.exp(logits)[real], scores[real], rtol=1e-5)


def test_gated_model_joins_a_trained_transformer_and_a_head() -> None:
    torch.manual_seed(2)
    plain = MMITFConfig(hand_shape="token", finger_angles=True, relation_location=True)
    transformer, head = MMITF(plain).eval(), PointingHead(64).eval()
    model = gated_model(transformer, head)
    assert model.cfg.pointing_head and model.pointing is not None
    assert model.cfg.pointing_hidden == 64  # what a checkpoint builds it again from
    again = MMITF(MMITFConfig(**model.cfg.to_dict()))
    again.load_state_dict(model.state_dict())
    b = random_batch(3, 5, np.random.default_rng(5))
    args = [torch.from_numpy(b.as_inputs()[n]) for n in ("pose", "objects", "relation", "mask",
                                                        "hand", "angles")]  # fmt: skip
    with torch.no_grad():
        torch.testing.assert_close(model.token_logits(*args), transformer.logits(*args))
        torch.testing.assert_close(model.pointing(args[4]), head(args[4]))
    with pytest.raises(ValueError, match="already has a pointing head"):
        gated_model(model, head)
    back = without_head(model)  # the transformer again, weight for weight
    assert not back.cfg.pointing_head and back.pointing is None
    assert all(torch.equal(v, transformer.state_dict()[k]) for k, v in back.state_dict().items())
    with pytest.raises(ValueError, match="reads the hand's shape"):
        MMITFConfig(pointing_head=True)


def test_posed_hands_are_the_simulator_s_shapes_seen_from_every_side() -> None:
    """The head's share of simulated shapes no recorder shows: pinches whose thumb and index tips
    meet on the image from any side, beside pointing hands never seen end-on."""
    lm, pointing = posed_hands(7, 600)
    assert lm.shape == (600, 21, 2) and pointing.mean() == pytest.approx(0.6)
    np.testing.assert_array_equal(posed_hands(7, 600)[0], lm)  # drawn the same every time
    size = np.linalg.norm(lm - lm[:, :1], axis=-1).max(1)
    gap = np.linalg.norm(lm[:, 4] - lm[:, 8], axis=-1) / size
    assert (gap[~pointing] < 0.1).mean() > 0.2  # the pinches: a quarter of the others
    assert (gap[pointing] < 0.1).mean() < 0.05
    finger = np.linalg.norm(lm[:, 8] - lm[:, 5], axis=-1) / size
    assert finger[pointing].min() > 0.15  # never a dot
    # seen from every side: the palm's normal on the image points both ways
    a, b = lm[:, 5] - lm[:, 0], lm[:, 17] - lm[:, 0]
    side = np.sign(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    assert 0.3 < (side > 0).mean() < 0.7


def test_a_head_stored_before_the_posed_hands_is_trained_again_as_it_was() -> None:
    stored = {
        "steps": 3000,
        "batch_size": 256,
        "lr": 0.002,
        "weight_decay": 0.01,
        "squash": [0.5, 1.0],
        "noise": 0.01,
        "sim_share": 0.3,
        "seed": 0,
        "threads": 1,
    }
    cfg = HeadConfig.from_dict(stored)
    assert cfg.poses == 0.0 and cfg.hidden == 128 and cfg.squash == (0.5, 1.0)
    assert HeadConfig.from_dict(HeadConfig().to_dict()) == HeadConfig()


def test_a_fold_s_transformer_is_cached_by_the_transformer_not_the_head() -> None:
    """Two gated models with the same transformer and different heads share a fold's cached
    transformer; another transformer, budget or fold does not."""
    from model_export.folds import _key
    from model_export.train import TrainConfig

    torch.manual_seed(3)
    plain = MMITFConfig(hand_shape="token", finger_angles=True, relation_location=True)
    transformer = MMITF(plain).eval()
    a = gated_model(transformer, PointingHead(64).eval())
    b = gated_model(transformer, PointingHead(512).eval())
    budget = TrainConfig()
    assert _key(a, ["r"], budget, {"seed": 0}) == _key(b, ["r"], budget, {"seed": 0})
    other = gated_model(MMITF(plain).eval(), PointingHead(64).eval())
    assert _key(other, ["r"], budget, {"seed": 0}) != _key(a, ["r"], budget, {"seed": 0})
    assert _key(a, ["r"], budget, {"seed": 0}, fold=1) != _key(a, ["r"], budget, {"seed": 0})
    fewer = TrainConfig(epochs=2)
    assert _key(a, ["r"], fewer, {"seed": 0}) != _key(a, ["r"], budget, {"seed": 0})


@pytest.mark.slow
def test_a_head_stored_before_issue_38_learns_from_the_rows_it_learnt_from(hand_shapes) -> None:
    """A legacy config trains on the clean rows; today's on those that show their class."""
    recorders = ["AnisHerdev/RockPaperScissor_AIML_Tkinter_CV", "Insitee/ASL"]
    own = np.isin(hand_shapes.recorder, recorders)
    legacy = HeadConfig.from_dict({"steps": 1, "squash": [0.5, 1.0]})
    _, record = train_pointing_head(hand_shapes, recorders, legacy)
    assert record["rows"] == int((own & hand_shapes.clean).sum())
    assert record["posed_hands"] == 0
    _, record = train_pointing_head(hand_shapes, recorders, HeadConfig(steps=1))
    assert (
        record["rows"]
        == int((own & hand_shapes.shows_class).sum())
        < int((own & hand_shapes.clean).sum())
    )

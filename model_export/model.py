"""MM-ITF in PyTorch: the Multi-Modality Inter-TransFormer of Müller et al.

Inputs (``app/features/`` makes them): ``pose`` (B, 21, 2) normalised landmarks, ``objects``
(B, T, 2) normalised centroids with the non-object token last among the real ones, ``relation``
(B, T, 1) finger-to-object angles, ``mask`` (B, T) true at padding; for the variants that are not
the paper's (``MMITFConfig.hand_shape``, ``finger_angles``; ``model_export/variants.py``) also
``hand`` (B, 21, 2), the hand's shape, and ``angles`` (B, T, 3), three finger-to-object angles.
Output: ``scores`` (B, T) in [0, 1], one per object token and the non-object token.

- Embedding: x and y are projected to d/2 each and concatenated; sinusoidal encodings of x and y
  (d/2 each) are added, for pose and object tokens; angles are projected straight to d.
  Pose tokens also get a learned embedding of which landmark they are: the paper is silent on it,
  and without it attention sees the 21 landmarks as an unordered set (the wrist and the index tip
  would be interchangeable).
- Encoder (inter-modality attention): pose tokens are the queries, object tokens the keys and
  values; its output is the pose-object memory (21 tokens).
- Decoder: the relationship tokens (three modalities) or the object-location tokens (two) attend to
  each other, then to the memory; a feed-forward head gives one logit per token, and a sigmoid the
  score.

Attention is written out with reshapes that keep the token axis symbolic (-1), so a traced ONNX
graph takes any B and T (``nn.MultiheadAttention`` traced by the legacy exporter does not:
FACTS.md). The shipped graph is not traced: ``model_export/graph.py`` writes it from these
modules' parameters, and the export checks it against this forward.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor, nn

NUM_LANDMARKS = 21
HAND_SHAPES = ("none", "channel", "token", "both")
NEG = -1e9  # added to attention logits of padded keys; exp() underflows to exactly 0


@dataclass(frozen=True)
class MMITFConfig:
    # d = 48 rather than 64: as accurate on fold 0 (test accuracy 0.944 against 0.938 after 400k
    # samples), 40 % faster to train here, and B = 64 runs in 7.7 ms in ONNX Runtime on one thread
    # where d = 64 takes 9.1 ms of the 10 ms budget
    d_model: int = 48  # token width; x and y get d/2 each
    heads: int = 4
    encoder_layers: int = 2  # pose -> object cross-attention blocks
    decoder_layers: int = 2  # self-attention + cross-attention to the memory
    ffn: int = 96  # hidden width of every feed-forward block
    dropout: float = 0.1
    modalities: int = 3  # 3: the decoder reads relationship tokens; 2: object-location tokens
    pe_scale: float = 1000.0  # normalised coordinates are scaled by this before sin/cos
    # not in the paper: add each object's location embedding to its relationship token, so the
    # decoder can tell apart two objects at the same angle (an ablation; off = the paper's model)
    relation_location: bool = False
    # not in the paper: how the model reads the hand's shape, the ``hand`` feature (landmarks
    # relative to the wrist, scaled by the hand's size): "none" (the paper's model), "channel"
    # (each pose token also embeds its own landmark's relative position), "token" (one more
    # memory token, an MLP over the whole shape), "both"
    hand_shape: str = "none"
    # not in the paper: the relationship tokens read three angles per object, from the finger's
    # DIP -> TIP (the paper's), PIP -> TIP and MCP -> TIP lines (the ``angles`` feature)
    finger_angles: bool = False
    # not in the paper: a pointing-shape head (an MLP over ``hand``, trained on the real
    # recorders' shapes) decides whether the hand points, and the transformer's scores only rank
    # the objects: log P(object i) = log p + log softmax(object logits)_i, log P(none) = log(1 - p)
    pointing_head: bool = False
    # the head's hidden width (128 in the heads trained before issue 38)
    pointing_hidden: int = 128

    def __post_init__(self) -> None:
        if self.d_model % 4 or self.d_model % self.heads:
            raise ValueError("d_model must be divisible by 4 and by heads")
        if self.modalities not in (2, 3):
            raise ValueError("modalities must be 2 or 3")
        if self.hand_shape not in HAND_SHAPES:
            raise ValueError(f"hand_shape must be one of {HAND_SHAPES}")
        if self.pointing_head and self.hand_shape == "none":
            raise ValueError("a pointing head reads the hand's shape: set hand_shape")

    @property
    def reads_hand(self) -> bool:
        return self.hand_shape != "none"

    @property
    def score_op(self) -> str:
        """How a token's score follows from its logit: the paper's sigmoid, or, with a pointing
        head whose logits are log-probabilities, exp (the scores then sum to 1 over a hand)."""
        return "exp" if self.pointing_head else "sigmoid"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def sinusoidal(coord: Tensor, dim: int, scale: float) -> Tensor:
    """Sinusoidal encoding of a continuous coordinate: (...,) -> (..., dim)."""
    half = dim // 2
    freq = torch.exp(
        -math.log(10000.0) * torch.arange(half, device=coord.device, dtype=coord.dtype) / half
    )
    angle = (coord * scale)[..., None] * freq  # (..., half)
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)


class LocationEmbedding(nn.Module):
    """(x, y) -> d: per-axis projections to d/2 each plus their sinusoidal encodings."""

    def __init__(self, d: int, pe_scale: float) -> None:
        super().__init__()
        self.x = nn.Linear(1, d // 2)
        self.y = nn.Linear(1, d // 2)
        self.d = d
        self.pe_scale = pe_scale

    def forward(self, xy: Tensor) -> Tensor:
        x, y = xy[..., 0:1], xy[..., 1:2]
        proj = torch.cat([self.x(x), self.y(y)], dim=-1)
        pe = torch.cat(
            [
                sinusoidal(xy[..., 0], self.d // 2, self.pe_scale),
                sinusoidal(xy[..., 1], self.d // 2, self.pe_scale),
            ],
            dim=-1,
        )
        return proj + pe


class Attention(nn.Module):
    """Multi-head attention of queries (B, Q, d) over keys/values (B, K, d), padding masked."""

    def __init__(self, d: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.head_dim = d // heads
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.out = nn.Linear(d, d)
        self.drop = nn.Dropout(dropout)

    def forward(self, query: Tensor, source: Tensor, key_padding: Tensor | None) -> Tensor:
        b = query.shape[0]
        nh, hs = self.heads, self.head_dim
        q = self.q(query).reshape(b, -1, nh, hs).transpose(1, 2)  # (B, nh, Q, hs)
        k, v = self.kv(source).chunk(2, dim=-1)
        k = k.reshape(b, -1, nh, hs).transpose(1, 2)  # (B, nh, K, hs)
        v = v.reshape(b, -1, nh, hs).transpose(1, 2)  # (B, nh, K, hs)
        att = (q @ k.transpose(-2, -1)) / math.sqrt(hs)  # (B, nh, Q, K)
        if key_padding is not None:
            att = att.masked_fill(key_padding[:, None, None, :], NEG)
        att = self.drop(torch.softmax(att, dim=-1))
        y = (att @ v).transpose(1, 2).reshape(b, -1, nh * hs)  # (B, Q, d)
        out: Tensor = self.out(y)
        return out


class FeedForward(nn.Module):
    def __init__(self, d: int, hidden: int, dropout: float) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(d, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, d)
        )

    def forward(self, x: Tensor) -> Tensor:
        out: Tensor = self.net(x)
        return out


class EncoderBlock(nn.Module):
    """Pose tokens attend to the object tokens (pre-norm residual), then a feed-forward."""

    def __init__(self, cfg: MMITFConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.norm_q = nn.LayerNorm(d)
        self.norm_kv = nn.LayerNorm(d)
        self.cross = Attention(d, cfg.heads, cfg.dropout)
        self.norm_ff = nn.LayerNorm(d)
        self.ff = FeedForward(d, cfg.ffn, cfg.dropout)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, pose: Tensor, objects: Tensor, mask: Tensor) -> Tensor:
        pose = pose + self.drop(self.cross(self.norm_q(pose), self.norm_kv(objects), mask))
        out: Tensor = pose + self.drop(self.ff(self.norm_ff(pose)))
        return out


class DecoderBlock(nn.Module):
    """Decoder tokens attend to each other, then to the pose-object memory, then a feed-forward."""

    def __init__(self, cfg: MMITFConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.norm_self = nn.LayerNorm(d)
        self.self_att = Attention(d, cfg.heads, cfg.dropout)
        self.norm_cross = nn.LayerNorm(d)
        self.cross = Attention(d, cfg.heads, cfg.dropout)
        self.norm_ff = nn.LayerNorm(d)
        self.ff = FeedForward(d, cfg.ffn, cfg.dropout)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, tokens: Tensor, memory: Tensor, mask: Tensor) -> Tensor:
        h = self.norm_self(tokens)
        tokens = tokens + self.drop(self.self_att(h, h, mask))
        tokens = tokens + self.drop(self.cross(self.norm_cross(tokens), memory, None))
        out: Tensor = tokens + self.drop(self.ff(self.norm_ff(tokens)))
        return out


def view_matrices(turns: int = 8) -> Tensor:
    """(2, 2 · 2 · turns): the linear maps of ``turns`` rotations, each plain and mirrored, side
    by side, for row vectors: ``points @ m`` gives every view of each point at once."""
    out = []
    for mirror in (1.0, -1.0):
        for k in range(turns):
            a = 2 * math.pi * k / turns
            rotation = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
            out.append(torch.diag(torch.tensor([mirror, 1.0])) @ rotation.T)
    return torch.cat(out, dim=1)


class PointingHead(nn.Module):
    """P(pointing) from the hand's shape alone: an MLP over the ``hand`` feature (42 values),
    trained on the real recorders' shapes (``model_export/pointing.py``). Served, its logit is
    the mean over 16 views of the hand (8 turns, each plain and mirrored), so that neither the
    direction a hand points in nor which hand it is moves the decision much."""

    def __init__(self, hidden: int = 128) -> None:
        super().__init__()
        self.hidden = hidden
        self.net = nn.Sequential(
            nn.Linear(2 * NUM_LANDMARKS, hidden),
            nn.GELU(),
            nn.Linear(hidden, 64),
            nn.GELU(),
            nn.Linear(64, 1),
        )
        self.register_buffer("views", view_matrices(), persistent=False)

    def one_view(self, hand: Tensor) -> Tensor:
        """(B, 21, 2) -> (B,) the logit of the hand as it is (what training fits)."""
        out: Tensor = self.net(hand.flatten(1)).squeeze(-1)
        return out

    def forward(self, hand: Tensor) -> Tensor:
        """(B, 21, 2) -> (B,) the pointing logit: the mean over the views."""
        b = hand.shape[0]
        views: Tensor = self.views  # type: ignore[assignment]
        turned = (hand.reshape(-1, 2) @ views).reshape(b, NUM_LANDMARKS, -1, 2)  # (B, 21, V, 2)
        rows = turned.transpose(1, 2).reshape(-1, 2 * NUM_LANDMARKS)  # (B·V, 42)
        out: Tensor = self.net(rows).reshape(b, -1).mean(dim=1)
        return out


def gate(token_logits: Tensor, pointing: Tensor, objects: Tensor, mask: Tensor) -> Tensor:
    """Log-probabilities (B, T) of each token from the transformer's token logits and the pointing
    head's logit (B,): log p + log softmax over the hand's objects for an object, log(1 - p) for
    the non-object token (its centroid is (-1, -1), which no object's can be), or 0 when the
    hand has no object; NEG for padding, whose probability is then exactly 0."""
    non = objects.sum(-1) < -1.5  # (B, T): (-1, -1) sums to -2; a real centroid to > -0.5
    bias = torch.where(mask | non, NEG, 0.0).to(token_logits.dtype)
    lse = torch.logsumexp(token_logits + bias, dim=1, keepdim=True)  # (B, 1) over the objects
    on = nn.functional.logsigmoid(pointing)[:, None]
    # a hand among no objects points at none of them: P(none) = 1
    off = torch.where(lse > NEG / 2, nn.functional.logsigmoid(-pointing)[:, None], 0.0)
    out = torch.where(non, off.expand_as(token_logits), on + token_logits - lse)
    return torch.where(mask, torch.full_like(out, NEG), out)


class MMITF(nn.Module):
    def __init__(self, cfg: MMITFConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.pose_embed = LocationEmbedding(d, cfg.pe_scale)
        self.landmark_embed = nn.Parameter(torch.zeros(NUM_LANDMARKS, d))
        self.object_embed = LocationEmbedding(d, cfg.pe_scale)
        angles = 3 if cfg.finger_angles else 1
        self.relation_embed = nn.Linear(angles, d) if cfg.modalities == 3 else None
        channel = cfg.hand_shape in ("channel", "both")
        token = cfg.hand_shape in ("token", "both")
        self.hand_embed = nn.Linear(2, d) if channel else None
        self.hand_token = (
            nn.Sequential(nn.Linear(2 * NUM_LANDMARKS, cfg.ffn), nn.GELU(), nn.Linear(cfg.ffn, d))
            if token
            else None
        )
        self.encoder = nn.ModuleList(EncoderBlock(cfg) for _ in range(cfg.encoder_layers))
        self.memory_norm = nn.LayerNorm(d)
        self.decoder = nn.ModuleList(DecoderBlock(cfg) for _ in range(cfg.decoder_layers))
        self.head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, d), nn.GELU(), nn.Linear(d, 1))
        self.pointing = PointingHead(cfg.pointing_hidden) if cfg.pointing_head else None
        nn.init.normal_(self.landmark_embed, std=0.02)

    def logits(
        self,
        pose: Tensor,
        objects: Tensor,
        relation: Tensor,
        mask: Tensor,
        hand: Tensor | None = None,
        angles: Tensor | None = None,
    ) -> Tensor:
        """What the graph's ``logits`` output holds (B, T): the token logits, or with a pointing
        head the log-probabilities of :func:`gate`."""
        z = self.token_logits(pose, objects, relation, mask, hand, angles)
        if self.pointing is None:
            return z
        assert hand is not None  # token_logits has checked it
        return gate(z, self.pointing(hand), objects, mask)

    def token_logits(
        self,
        pose: Tensor,
        objects: Tensor,
        relation: Tensor,
        mask: Tensor,
        hand: Tensor | None = None,
        angles: Tensor | None = None,
    ) -> Tensor:
        """The transformer's raw scores (B, T), before the sigmoid: what its per-token binary
        cross-entropy trains. ``hand`` (B, 21, 2) is needed when the config
        reads the hand's shape and ``angles`` (B, T, 3) when it reads the finger's three angles
        (then instead of ``relation``); each is ignored otherwise."""
        if self.cfg.reads_hand and hand is None:
            raise ValueError(f"this model reads the hand's shape ({self.cfg.hand_shape}): pass it")
        if self.cfg.finger_angles:
            if angles is None:
                raise ValueError("this model reads the finger's three angles: pass angles")
            relation = angles
        p = self.pose_embed(pose) + self.landmark_embed  # (B, 21, d)
        if self.hand_embed is not None:
            assert hand is not None
            p = p + self.hand_embed(hand)
        o = self.object_embed(objects)  # (B, T, d)
        for block in self.encoder:
            p = block(p, o, mask)
        if self.hand_token is not None:
            assert hand is not None
            h = self.hand_token(hand.flatten(1))  # (B, d)
            p = torch.cat([p, h[:, None]], dim=1)  # (B, 22, d)
        memory = self.memory_norm(p)  # (B, 21, d) the pose-object memory (22 with the hand token)
        if self.relation_embed is None:  # two modalities: the object-location tokens
            tokens = o  # (B, T, d)
        elif self.cfg.relation_location:
            tokens = self.relation_embed(relation) + o
        else:
            tokens = self.relation_embed(relation)
        for block in self.decoder:
            tokens = block(tokens, memory, mask)
        out: Tensor = self.head(tokens).squeeze(-1)  # (B, T)
        return out

    def forward(
        self,
        pose: Tensor,
        objects: Tensor,
        relation: Tensor,
        mask: Tensor,
        hand: Tensor | None = None,
        angles: Tensor | None = None,
    ) -> Tensor:
        z = self.logits(pose, objects, relation, mask, hand, angles)
        return torch.exp(z) if self.pointing is not None else torch.sigmoid(z)


class PointingMLP(nn.Module):
    """The baseline's pointing / not-pointing classifier (Ali et al.): an MLP on the landmarks,
    made wrist-relative and scale-free by ``app.baseline.hand_vector``. Output: P(pointing)."""

    def __init__(self, hidden: int = 64, dropout: float = 0.1) -> None:
        super().__init__()
        self.hidden = hidden
        self.net = nn.Sequential(
            nn.Linear(2 * NUM_LANDMARKS, hidden),
            nn.ReLU(),
            nn.Dropout(dropout),
            nn.Linear(hidden, hidden // 2),
            nn.ReLU(),
            nn.Linear(hidden // 2, 1),
        )

    def logits(self, hand: Tensor) -> Tensor:
        out: Tensor = self.net(hand).squeeze(-1)
        return out

    def forward(self, hand: Tensor) -> Tensor:
        return torch.sigmoid(self.logits(hand))


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())

"""MM-ITF's serving graph, written node by node from a trained model's parameters.

``torch.onnx.export`` traces the training module: every ``reshape(b, -1, ...)`` becomes a
Shape / Gather / Unsqueeze / Concat chain, every ``nn.Linear`` on a (B, L, d) tensor a MatMul
followed by a separate bias Add, the padding mask a ``Where`` per attention, and the attention
scale a Div; ONNX Runtime fuses few of them. For a model this small (d = 48, about 270 nodes after
ONNX Runtime's own optimisation) those nodes cost more than the arithmetic. This graph computes
the same function with fewer and cheaper nodes:

- tokens are kept as rows, (B·L, d), so every linear layer is one ``Gemm`` with its bias;
- the batch size is read once, and every reshape uses that one shape tensor;
- the padding mask becomes one additive bias (0 or −1e9), shared by every masked attention;
- the attention scale is folded into the query weights, and the decoder's self-attention projects
  queries, keys and values with one ``Gemm``;
- a location embedding is one ``Gemm`` (the per-axis projections as one block matrix) plus one
  Sin and one Cos over both axes.

Outputs: ``scores`` (the sigmoid of each token's logit, the ranking the paper uses) and ``logits``
themselves, from which the service computes calibrated probabilities (a softmax at the manifest's
temperature) without losing the precision that a float32 sigmoid has lost near 1. A model with a
pointing head (``MMITFConfig.pointing_head``) gates the token logits (``model.gate``): its
``logits`` are log-probabilities and its ``scores`` their exp, which sum to 1 over a hand.

``model_export.export`` checks it against PyTorch's own forward on every (B, T) of its parity
grid, with the same tolerance as before; it is the only MM-ITF graph the project writes.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import onnx
import torch
from onnx import TensorProto, helper, numpy_helper

from model_export.model import MMITF, NEG, NUM_LANDMARKS

OPSET = 20  # Gelu is an ONNX operator from opset 20
LN_EPS = 1e-5  # torch.nn.LayerNorm's default, which the model uses


class _Graph:
    """Nodes and initializers, named in order of creation."""

    def __init__(self) -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.inits: list[onnx.TensorProto] = []
        self._n = 0

    def _name(self, hint: str) -> str:
        self._n += 1
        return f"{hint}_{self._n}"

    def const(self, value: Any, hint: str = "c", dtype: Any = np.float32) -> str:
        name = self._name(hint)
        self.inits.append(numpy_helper.from_array(np.asarray(value, dtype=dtype), name))
        return name

    def op(self, op_type: str, *inputs: str, hint: str | None = None, **attrs: Any) -> str:
        out = self._name(hint or op_type.lower())
        self.nodes.append(helper.make_node(op_type, list(inputs), [out], **attrs))
        return out

    def ops(self, op_type: str, inputs: list[str], n: int, **attrs: Any) -> list[str]:
        outs = [self._name(op_type.lower()) for _ in range(n)]
        self.nodes.append(helper.make_node(op_type, inputs, outs, **attrs))
        return outs


def _np(t: torch.Tensor) -> npt.NDArray[np.float32]:
    return t.detach().cpu().numpy().astype(np.float32)


class _Builder:
    def __init__(self, model: MMITF) -> None:
        self.model = model
        self.cfg = model.cfg
        self.g = _Graph()
        self.d = self.cfg.d_model
        self.nh = self.cfg.heads
        self.hs = self.d // self.nh

    # -- layers on rows (N, d)

    def linear(self, x: str, layer: Any, scale: float = 1.0) -> str:
        w = self.g.const(_np(layer.weight) * scale, "w")
        b = self.g.const(_np(layer.bias) * scale, "b")
        return self.g.op("Gemm", x, w, b, transB=1)

    def gemm(self, x: str, weight: npt.NDArray[np.float32], bias: npt.NDArray[np.float32]) -> str:
        return self.g.op("Gemm", x, self.g.const(weight, "w"), self.g.const(bias, "b"), transB=1)

    def norm(self, x: str, layer: Any) -> str:
        g = self.g
        return g.op("LayerNormalization", x, g.const(_np(layer.weight), "ln_w"),
                    g.const(_np(layer.bias), "ln_b"), axis=-1, epsilon=LN_EPS)  # fmt: skip

    def feed_forward(self, x: str, ff: Any) -> str:
        first, _, _, second = ff.net
        return self.linear(self.g.op("Gelu", self.linear(x, first)), second)

    def location(self, rows: str, embedding: Any) -> str:
        """(N, 2) -> (N, d): LocationEmbedding as one block Gemm plus the sinusoidal encoding."""
        return self.g.op("Add", self._projection(rows, embedding), self._sinusoid(rows))

    def _projection(self, rows: str, embedding: Any) -> str:
        x, y = embedding.x, embedding.y
        half = self.d // 2
        w = np.zeros((self.d, 2), dtype=np.float32)  # Gemm's transB layout: (out, in)
        w[:half, 0] = _np(x.weight)[:, 0]
        w[half:, 1] = _np(y.weight)[:, 0]
        return self.gemm(rows, w, np.concatenate([_np(x.bias), _np(y.bias)]))

    def _sinusoid(self, rows: str) -> str:
        g, d = self.g, self.d
        quarter = d // 4
        freq = torch.exp(-math.log(10000.0) * torch.arange(quarter, dtype=torch.float32) / quarter)
        scaled = g.op("Mul", rows, g.const(self.cfg.pe_scale))  # (N, 2), as the model scales first
        angle = g.op("Mul", g.op("Unsqueeze", scaled, g.const([-1], dtype=np.int64)),
                     g.const(freq.numpy()))  # (N, 2, d/4)  # fmt: skip
        both = g.op("Concat", g.op("Sin", angle), g.op("Cos", angle), axis=-1)  # (N, 2, d/2)
        return g.op("Reshape", both, g.const([-1, d], dtype=np.int64))

    # -- attention

    def heads(self, rows: str, transpose_for_keys: bool = False) -> str:
        """(B·L, d) rows -> (B, nh, L, hs), or (B, nh, hs, L) for keys."""
        split = self.g.op("Reshape", rows, self.shape_heads)  # (B, L, nh, hs)
        perm = [0, 2, 3, 1] if transpose_for_keys else [0, 2, 1, 3]
        return self.g.op("Transpose", split, perm=perm)

    def attend(self, q: str, k_t: str, v: str, masked: bool) -> str:
        """q (B, nh, Q, hs), k_t (B, nh, hs, K), v (B, nh, K, hs) -> rows (B·Q, d)."""
        g = self.g
        scores = g.op("MatMul", q, k_t)  # the 1/sqrt(hs) scale is in q's weights
        if masked:
            scores = g.op("Add", scores, self.mask_bias)
        weights = g.op("Softmax", scores, axis=-1)
        y = g.op("Transpose", g.op("MatMul", weights, v), perm=[0, 2, 1, 3])  # (B, Q, nh, hs)
        return g.op("Reshape", y, g.const([-1, self.d], dtype=np.int64))

    def cross(self, query_rows: str, source_rows: str, att: Any, masked: bool) -> str:
        scale = 1.0 / math.sqrt(self.hs)
        q = self.heads(self.linear(query_rows, att.q, scale))
        k, v = self.g.ops("Split", [self.linear(source_rows, att.kv)], 2, axis=1,
                          num_outputs=2)  # fmt: skip
        y = self.attend(q, self.heads(k, transpose_for_keys=True), self.heads(v), masked)
        return self.linear(y, att.out)

    def self_attention(self, rows: str, att: Any) -> str:
        scale = 1.0 / math.sqrt(self.hs)
        w = np.concatenate([_np(att.q.weight) * scale, _np(att.kv.weight)])
        b = np.concatenate([_np(att.q.bias) * scale, _np(att.kv.bias)])
        q, k, v = self.g.ops("Split", [self.gemm(rows, w, b)], 3, axis=1, num_outputs=3)
        y = self.attend(self.heads(q), self.heads(k, transpose_for_keys=True), self.heads(v),
                        masked=True)  # fmt: skip
        return self.linear(y, att.out)

    # -- the model

    def build(self) -> onnx.ModelProto:
        g, m, d = self.g, self.model, self.d
        batch = g.op("Shape", "pose", start=0, end=1)  # (1,) = [B]
        self.shape_heads = g.op("Concat", batch, g.const([-1, self.nh, self.hs], dtype=np.int64),
                                axis=0)  # fmt: skip
        self.shape_tokens = g.op("Concat", batch, g.const([-1, d], dtype=np.int64), axis=0)
        # the padding mask as an additive bias over the keys, (B, 1, 1, T)
        bias = g.op("Where", "mask", g.const(NEG), g.const(0.0))
        self.mask_bias = g.op("Unsqueeze", bias, g.const([1, 2], dtype=np.int64))

        pose_rows = g.op("Reshape", "pose", g.const([-1, 2], dtype=np.int64))
        object_rows = g.op("Reshape", "objects", g.const([-1, 2], dtype=np.int64))
        pose = g.op("Reshape", self.location(pose_rows, m.pose_embed),
                    g.const([-1, NUM_LANDMARKS, d], dtype=np.int64))  # fmt: skip
        pose = g.op("Add", pose, g.const(_np(m.landmark_embed)))
        p = g.op("Reshape", pose, g.const([-1, d], dtype=np.int64))  # (B·21, d)
        if m.hand_embed is not None:  # each pose token also embeds its landmark's hand shape
            hand_rows = g.op("Reshape", "hand", g.const([-1, 2], dtype=np.int64))
            p = g.op("Add", p, self.linear(hand_rows, m.hand_embed))
        o = self.location(object_rows, m.object_embed)  # (B·T, d)

        for block in m.encoder:
            att = self.cross(self.norm(p, block.norm_q), self.norm(o, block.norm_kv), block.cross,
                             masked=True)  # fmt: skip
            p = g.op("Add", p, att)
            p = g.op("Add", p, self.feed_forward(self.norm(p, block.norm_ff), block.ff))
        if m.hand_token is not None:  # one more memory token: an MLP over the whole hand shape
            first, _, second = m.hand_token
            flat = g.op("Reshape", "hand", g.const([-1, 2 * NUM_LANDMARKS], dtype=np.int64))
            token = self.linear(g.op("Gelu", self.linear(flat, first)), second)  # (B, d)
            p = g.op("Concat", g.op("Reshape", p, self.shape_tokens),  # (B, 21, d)
                     g.op("Unsqueeze", token, g.const([1], dtype=np.int64)), axis=1)  # fmt: skip
            p = g.op("Reshape", p, g.const([-1, d], dtype=np.int64))  # (B·22, d)
        memory = self.norm(p, m.memory_norm)

        if m.relation_embed is None:
            tokens = o
        else:
            name, width = ("angles", 3) if self.cfg.finger_angles else ("relation", 1)
            relation = g.op("Reshape", name, g.const([-1, width], dtype=np.int64))
            tokens = self.linear(relation, m.relation_embed)
            if self.cfg.relation_location:
                tokens = g.op("Add", tokens, o)
        for block in m.decoder:
            h = self.norm(tokens, block.norm_self)
            tokens = g.op("Add", tokens, self.self_attention(h, block.self_att))
            h = self.norm(tokens, block.norm_cross)
            tokens = g.op("Add", tokens, self.cross(h, memory, block.cross, masked=False))
            h = self.norm(tokens, block.norm_ff)
            tokens = g.op("Add", tokens, self.feed_forward(h, block.ff))

        norm, first, _, second = m.head
        logit = self.linear(g.op("Gelu", self.linear(self.norm(tokens, norm), first)), second)
        shape_scores = g.op("Concat", batch, g.const([-1], dtype=np.int64), axis=0)
        logits = g.op("Reshape", logit, shape_scores)
        if m.pointing is not None:  # log-probabilities: the head's P(pointing) times the ranking
            logits = self.gate(logits)
        g.nodes.append(helper.make_node("Identity", [logits], ["logits"]))
        score_op = "Exp" if m.pointing is not None else "Sigmoid"
        g.nodes.append(helper.make_node(score_op, [logits], ["scores"]))
        return self._model()

    def log_sigmoid(self, x: str) -> str:
        """log sigmoid(x) = min(x, 0) − log(1 + exp(−|x|)), finite for any x."""
        g = self.g
        tail = g.op("Log", g.op("Add", g.op("Exp", g.op("Neg", g.op("Abs", x))), g.const(1.0)))
        return g.op("Sub", g.op("Min", x, g.const(0.0)), tail)

    def gate(self, token_logits: str) -> str:
        """``model.gate`` on (B, T) token logits: the pointing head over ``hand``, then log p +
        log softmax over the objects, and log(1 − p) for the non-object token."""
        g, m = self.g, self.model
        assert m.pointing is not None
        first, _, second, _, third = m.pointing.net
        views = _np(m.pointing.views)  # type: ignore[arg-type]  # (2, 2V), a buffer
        n_views = views.shape[1] // 2
        points = g.op("Reshape", "hand", g.const([-1, 2], dtype=np.int64))  # (B·21, 2)
        turned = g.op("Reshape", g.op("MatMul", points, g.const(views)),
                      g.const([-1, NUM_LANDMARKS, n_views, 2], dtype=np.int64))  # fmt: skip
        rows = g.op("Reshape", g.op("Transpose", turned, perm=[0, 2, 1, 3]),
                    g.const([-1, 2 * NUM_LANDMARKS], dtype=np.int64))  # (B·V, 42)  # fmt: skip
        hidden = g.op("Gelu", self.linear(g.op("Gelu", self.linear(rows, first)), second))
        per_view = g.op("Reshape", self.linear(hidden, third),
                        g.const([-1, n_views], dtype=np.int64))  # (B, V)  # fmt: skip
        pointing = g.op("ReduceMean", per_view, g.const([1], dtype=np.int64), keepdims=1)
        # the non-object token's centroid is (-1, -1): its coordinates sum to -2, a real one's
        # (at most 25 % outside the image) to more than -0.5
        total = g.op("ReduceSum", "objects", g.const([-1], dtype=np.int64), keepdims=0)
        non = g.op("Less", total, g.const(-1.5))  # (B, T)
        bias = g.op("Where", g.op("Or", "mask", non), g.const(NEG), g.const(0.0))
        z = g.op("Add", token_logits, bias)
        top = g.op("ReduceMax", z, g.const([1], dtype=np.int64), keepdims=1)  # (B, 1)
        spread = g.op("ReduceSum", g.op("Exp", g.op("Sub", z, top)), g.const([1], dtype=np.int64),
                      keepdims=1)  # fmt: skip
        lse = g.op("Add", top, g.op("Log", spread))
        on = g.op("Sub", g.op("Add", token_logits, self.log_sigmoid(pointing)), lse)
        # (B, 1); 0 (P(none) = 1) for a hand among no objects, whose sum was all padding bias
        off = g.op("Where", g.op("Greater", top, g.const(NEG / 2)),
                   self.log_sigmoid(g.op("Neg", pointing)), g.const(0.0))  # fmt: skip
        return g.op("Where", "mask", g.const(NEG), g.op("Where", non, off, on))

    def _model(self) -> onnx.ModelProto:
        f = TensorProto.FLOAT
        inputs = [
            helper.make_tensor_value_info("pose", f, ["B", NUM_LANDMARKS, 2]),
            helper.make_tensor_value_info("objects", f, ["B", "T", 2]),
        ]
        if self.model.relation_embed is not None and self.cfg.finger_angles:
            inputs.append(helper.make_tensor_value_info("angles", f, ["B", "T", 3]))
        elif self.model.relation_embed is not None:
            inputs.append(helper.make_tensor_value_info("relation", f, ["B", "T", 1]))
        inputs.append(helper.make_tensor_value_info("mask", TensorProto.BOOL, ["B", "T"]))
        if self.cfg.reads_hand:
            inputs.append(helper.make_tensor_value_info("hand", f, ["B", NUM_LANDMARKS, 2]))
        outputs = [
            helper.make_tensor_value_info("scores", f, ["B", "T"]),
            helper.make_tensor_value_info("logits", f, ["B", "T"]),
        ]
        graph = helper.make_graph(self.g.nodes, "mmitf", inputs, outputs, initializer=self.g.inits)
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                                  producer_name="mmitf")  # fmt: skip
        model.ir_version = 10
        onnx.checker.check_model(model, full_check=True)
        return model


def build_graph(model: MMITF) -> onnx.ModelProto:
    """The serving graph of a trained MM-ITF (eval mode: dropout is the identity)."""
    return _Builder(model).build()


def write_graph(model: MMITF, path: Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    onnx.save(build_graph(model), str(path))

"""The models mmitf trains and ships: what sets each apart from the paper's MM-ITF
(``MMITFConfig`` fields), its file and its title. Their names are the service's
(``app.inference.engine.ModelName``, defined there once); mypy holds every key below to them.

- ``mmitf3``, ``mmitf2``: the paper's models, three and two modalities;
- ``mmitf3-hand``: MM-ITF with three modalities that also reads the hand: its shape (the ``hand``
  feature, landmarks relative to the wrist and scaled by the hand's size, read by an MLP into
  one more memory token) and each object's angle from three lines of the index finger
  (``angles``: DIP -> TIP as in the paper, PIP -> TIP and MCP -> TIP) in its relationship token;
- ``mmitf2-hand``: MM-ITF with two modalities and the hand's shape (it has no relationship
  tokens to take the angles);
- ``mmitf3-hand-loc``: ``mmitf3-hand`` whose relationship tokens also carry their object's
  location, so that two objects on one line of pointing differ to the decoder;
- ``mmitf3-gated``: ``mmitf3-hand-loc`` with a pointing-shape head, an MLP over the hand's shape
  trained on the real recorders, that decides whether the hand points; the transformer ranks the
  objects (``model_export/pointing.py``, ``model.gate``);
- ``baseline``: the line baseline of Ali et al. (an MLP on the hand, the line geometry).
"""

from __future__ import annotations

from typing import Any

from app.inference.engine import MODEL_NAMES, ModelName

_HAND = {"hand_shape": "token"}
MODELS: dict[ModelName, dict[str, Any]] = {
    "mmitf3": {"modalities": 3},
    "mmitf2": {"modalities": 2},
    "mmitf3-hand": {"modalities": 3, **_HAND, "finger_angles": True},
    "mmitf2-hand": {"modalities": 2, **_HAND},
    "mmitf3-hand-loc": {"modalities": 3, **_HAND, "finger_angles": True, "relation_location": True},
    "mmitf3-gated": {
        "modalities": 3,
        **_HAND,
        "finger_angles": True,
        "relation_location": True,
        "pointing_head": True,
    },
}
KINDS = MODEL_NAMES  # the transformers above, and the baseline
FILE_NAMES = {k: "baseline_mlp.onnx" if k == "baseline" else f"{k}.onnx" for k in KINDS}
TITLES: dict[ModelName, str] = {
    "baseline": "Baseline (Ali et al.)",
    "mmitf2": "MM-ITF, 2 modalities",
    "mmitf3": "MM-ITF, 3 modalities",
    "mmitf2-hand": "MM-ITF 2 + hand",
    "mmitf3-hand": "MM-ITF 3 + hand",
    "mmitf3-hand-loc": "MM-ITF 3 + hand + location",
    "mmitf3-gated": "MM-ITF 3 + hand + location, gated",
}
ORDER = KINDS  # as reports list them

"""MM-ITF's input features: pixel landmarks and object centroids -> the model's tensors.

This is the one implementation of the paper's input pipeline; training (``model_export``) and
serving (``app``) both call it, so what the model learned on is exactly what it is served.

Per hand (Müller et al., "Pointing-Guided Target Estimation via Transformer-Based Attention"):

- ``pose``     [21, 2]  the MediaPipe landmarks, x / width and y / height;
- ``objects``  [T, 2]   the object centroids normalised the same way, then the non-object token
                        (-1, -1) that stands for "this hand points at no object"; T = N + 1;
- ``relation`` [T, 1]   the angle θ ∈ [0, π] between the finger vector (index TIP − index DIP,
                        landmarks 8 and 7) and the vector from the index tip to the centroid,
                        computed in pixels (normalising x and y by different sizes would bend
                        angles);
                        −1 for the non-relation token.

Not in the paper, for the models that read it (``weights/manifest.json`` names each model's inputs):

- ``angles``   [T, 3]   θ of each object from three lines of the index finger through its tip:
                        DIP -> TIP (``relation``), PIP -> TIP and MCP -> TIP; −1 for the
                        non-relation token. The two longer lines are steadier than the
                        DIP -> TIP segment, whose two landmarks lie a few pixels apart;
- ``hand``     [21, 2]  the hand's shape: the landmarks relative to the wrist, divided by the
                        largest wrist-to-landmark distance, so position and size drop out and the
                        orientation in the image stays (a unit disc about the wrist). In ``pose``
                        a hand 60 px tall in a 1280-pixel-wide frame spans 0.05, and its finger
                        joints differ by thousandths: too little for a model to read a fist from a
                        pointing hand. The baseline's MLP reads the same values (``hand_vector``).

A batch pads every item to the longest T and carries ``mask`` [B, T], true where a token is padding.

Degenerate geometry is defined, never NaN:

- a centroid on the fingertip (|centroid − tip| ≈ 0) has θ = 0: the finger touches it;
- a zero-length finger vector falls back to the next joint down the finger (TIP − PIP, then
  TIP − MCP); if the whole index finger collapses to a point, θ = π/2 for every object, the
  expectation of θ when the direction is unknown.

Invalid input (wrong shapes, NaN or infinite values, a non-positive image size, coordinates far
outside the image) raises :class:`FeatureError`, which the service answers with a 422.

The package is that one implementation: ``geometry`` (the finger's lines, the angles, the
hand's shape), ``checks`` (what input is refused) and ``encoding`` (the tensors, one hand or a
batch); its names are imported from here.
"""

from app.features.checks import DEFAULT_MARGIN, FeatureError, check_coordinates
from app.features.encoding import (
    NON_OBJECT_CENTROID,
    NON_RELATION,
    FeatureBatch,
    HandFeatures,
    collate,
    encode_batch,
    encode_hand,
)
from app.features.geometry import (
    INDEX_DIP,
    INDEX_MCP,
    INDEX_PIP,
    INDEX_TIP,
    NUM_LANDMARKS,
    WRIST,
    box_centroids,
    finger_angles,
    finger_vectors,
    hand_shape,
    relation_angles,
)

__all__ = [
    "DEFAULT_MARGIN", "INDEX_DIP", "INDEX_MCP", "INDEX_PIP", "INDEX_TIP", "NON_OBJECT_CENTROID",
    "NON_RELATION", "NUM_LANDMARKS", "WRIST", "FeatureBatch", "FeatureError", "HandFeatures",
    "box_centroids", "check_coordinates", "collate", "encode_batch", "encode_hand",
    "finger_angles", "finger_vectors", "hand_shape", "relation_angles",
]  # fmt: skip

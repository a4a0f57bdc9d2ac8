"""A 3D hand skeleton in MediaPipe's 21-landmark layout, posed by joint angles.

Landmarks: 0 wrist; thumb 1 CMC, 2 MCP, 3 IP, 4 tip; index 5 MCP, 6 PIP, 7 DIP, 8 tip; middle 9–12;
ring 13–16; little 17–20.

Local frame of a right hand, in units of the palm length P (wrist to middle-finger MCP):
a radial (towards the thumb), b distal (wrist -> middle MCP), c palmar (the way the palm faces).
A left hand is the mirror image (a -> -a). ``to_world`` maps it with the palm's distal and palmar
directions; the radial axis follows from the hand's chirality.

Proportions: segment lengths relative to P follow the medians of MediaPipe landmarks on real open
hands in ``shared/data/hand_shapes`` (index 0.47 / 0.29 / 0.25 P, middle 0.53 / 0.34 / 0.28 P),
which agree with the phalanx ratios of anthropometry (Buryanov & Kotiuk 2010, "Proportions of hand
segments", Int. J. Morphol. 28(3)); P ≈ 0.47 of hand length, hand length ≈ 0.108 of stature
(Drillis & Contini 1966).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]

# (a, b, c) of the index, middle, ring and little MCP joints, in palm lengths.
_MCP = np.array([[0.28, 0.98, 0.0], [0.0, 1.0, 0.0], [-0.25, 0.93, 0.0], [-0.48, 0.83, 0.0]])
# proximal, middle, distal (to the tip) segment lengths per finger
_SEGMENTS = np.array(
    [[0.47, 0.29, 0.25], [0.53, 0.34, 0.28], [0.49, 0.32, 0.27], [0.38, 0.25, 0.22]]
)
# direction of each finger in the palm plane at full spread, degrees towards the radial side
_SPREAD_DEG = np.array([10.0, 0.0, -9.0, -20.0])
# extra palmar offset of each MCP in a closed hand: the palm arches when the fingers curl
_ARCH = np.array([0.0, 0.0, 0.03, 0.07])
_THUMB_CMC = np.array([0.30, 0.32, 0.06])
_THUMB_SEGMENTS = np.array([0.42, 0.36, 0.29])  # CMC -> MCP -> IP -> tip

KINDS = ("point", "flat", "relaxed", "fist", "open", "half", "ok", "thumbs_up", "grasp", "hold",
         "peace", "horns", "three", "pinch", "measure", "point_flexed")  # fmt: skip
# which fingers (index, middle, ring, little) are out in the shapes with the index out with others
_OUT_FINGERS = {"peace": (0, 1), "horns": (0, 3), "three": (0, 1, 2)}
# the gap between the thumb's and the index finger's tips, palm lengths: a pinch closes it, the C
# of "measure" (a size shown between finger and thumb) holds it open
_TIP_GAP = {"pinch": (0.0, 0.15), "measure": (0.25, 0.7)}


@dataclass(frozen=True)
class HandPose:
    """Joint angles in degrees. Flexion bends a finger towards the palm."""

    flexion: Array  # (4, 3): MCP, PIP, DIP for index, middle, ring, little
    spread: float  # 0 = fingers together, 1 = fully spread
    thumb_abduction: float  # metacarpal angle away from the index in the palm plane
    thumb_palmar: float  # metacarpal angle out of the palm plane, towards the palmar side
    thumb_flexion: tuple[float, float]  # MCP, IP


def _u(rng: np.random.Generator, lo: float, hi: float, size: int | None = None) -> Any:
    return rng.uniform(lo, hi, size)


def _curled(rng: np.random.Generator, fingers: int) -> Any:
    """MCP, PIP and DIP flexion of ``fingers`` fingers folded into the palm, (fingers, 3)."""
    return np.stack([_u(rng, 50, 95, fingers), _u(rng, 70, 110, fingers),
                     _u(rng, 25, 65, fingers)], axis=1)  # fmt: skip


def _tucked_thumb(rng: np.random.Generator) -> Any:
    """(abduction, palmar, (MCP, IP)) of a thumb tucked over the curled middle finger."""
    return (_u(rng, 8, 25), _u(rng, 35, 55), (_u(rng, 20, 45), _u(rng, 15, 40)))


def _stuck_out_thumb(rng: np.random.Generator) -> Any:
    """... of a thumb stuck out from the hand."""
    return (_u(rng, 40, 70), _u(rng, 5, 30), (_u(rng, 0, 15), _u(rng, 0, 20)))


def sample_pose(kind: str, rng: np.random.Generator) -> HandPose:
    """Joint angles of a hand shape: ``point`` (index out, others curled), ``flat`` (on a table),
    ``relaxed``, ``fist``, ``open`` (fingers out and spread, as a hand hanging by the body),
    ``half`` (half closed), ``ok`` (index curled onto the thumb, the others out), ``thumbs_up`` (a
    fist with the thumb out), ``grasp`` (the open C of a hand about to take an object) or ``hold``
    (the closed C of a hand holding one), or the index finger out with others: ``peace`` (V),
    ``horns`` (index and little finger; the thumb out too, "I love you", a third of the time) or
    ``three``; or the thumb and the index curled towards each other, the others folded: ``pinch``
    (their tips together) or ``measure`` (a C, a size held between them). ``point`` and
    ``point_flexed`` (the index bent at its knuckle alone, as a finger pointed at the camera
    with the palm towards it is) are the pointing shapes."""
    if kind == "point":
        index = [_u(rng, -5, 30), _u(rng, 0, 15), _u(rng, 0, 10)]
        curled = _curled(rng, 3)
        flexion = np.vstack([index, curled])
        style = rng.choice(3, p=[0.5, 0.3, 0.2])
        if style == 0:  # tucked over the curled middle finger
            thumb = _tucked_thumb(rng)
        elif style == 1:  # along the side of the hand
            thumb = (_u(rng, 15, 35), _u(rng, 15, 40), (_u(rng, 0, 20), _u(rng, 0, 25)))
        else:  # stuck out
            thumb = _stuck_out_thumb(rng)
        spread = _u(rng, 0.0, 0.3)
    elif kind == "flat":
        flexion = np.stack([_u(rng, -10, 15, 4), _u(rng, 0, 15, 4), _u(rng, 0, 10, 4)], axis=1)
        thumb = (_u(rng, 30, 55), _u(rng, 0, 20), (_u(rng, 0, 15), _u(rng, 0, 15)))
        spread = _u(rng, 0.2, 1.0)
    elif kind == "relaxed":
        base = np.array([0.0, 5.0, 10.0, 15.0])  # the ulnar fingers curl more when relaxed
        flexion = np.stack(
            [base + _u(rng, 10, 40, 4), base + _u(rng, 20, 55, 4), base + _u(rng, 10, 35, 4)],
            axis=1,
        )
        thumb = (_u(rng, 20, 45), _u(rng, 15, 35), (_u(rng, 10, 30), _u(rng, 10, 30)))
        spread = _u(rng, 0.1, 0.5)
    elif kind == "fist":
        flexion = np.stack([_u(rng, 70, 95, 4), _u(rng, 90, 115, 4), _u(rng, 40, 70, 4)], axis=1)
        thumb = (_u(rng, 5, 20), _u(rng, 30, 45), (_u(rng, 30, 50), _u(rng, 20, 45)))
        spread = _u(rng, 0.0, 0.2)
    elif kind == "open":
        flexion = np.stack([_u(rng, 0, 20, 4), _u(rng, 0, 25, 4), _u(rng, 0, 15, 4)], axis=1)
        thumb = (_u(rng, 35, 60), _u(rng, 5, 25), (_u(rng, 0, 15), _u(rng, 0, 20)))
        spread = _u(rng, 0.4, 1.0)
    elif kind == "half":
        flexion = np.stack([_u(rng, 30, 65, 4), _u(rng, 45, 85, 4), _u(rng, 20, 50, 4)], axis=1)
        thumb = (_u(rng, 15, 35), _u(rng, 25, 45), (_u(rng, 15, 40), _u(rng, 15, 40)))
        spread = _u(rng, 0.0, 0.3)
    elif kind == "ok":
        index = [_u(rng, 25, 45), _u(rng, 45, 70), _u(rng, 25, 45)]  # curled onto the thumb
        out = np.stack([_u(rng, 0, 20, 3), _u(rng, 0, 25, 3), _u(rng, 0, 15, 3)], axis=1)
        flexion = np.vstack([index, out])
        thumb = (_u(rng, 30, 50), _u(rng, 35, 55), (_u(rng, 20, 40), _u(rng, 10, 30)))
        spread = _u(rng, 0.3, 0.8)
    elif kind == "thumbs_up":
        flexion = np.stack([_u(rng, 70, 95, 4), _u(rng, 90, 115, 4), _u(rng, 40, 70, 4)], axis=1)
        thumb = (_u(rng, 5, 25), _u(rng, 0, 20), (_u(rng, 0, 15), _u(rng, 0, 15)))
        spread = _u(rng, 0.0, 0.2)
    elif kind == "grasp":
        flexion = np.stack([_u(rng, 15, 40, 4), _u(rng, 15, 45, 4), _u(rng, 5, 25, 4)], axis=1)
        thumb = (_u(rng, 40, 70), _u(rng, 30, 60), (_u(rng, 5, 25), _u(rng, 5, 25)))
        spread = _u(rng, 0.2, 0.6)
    elif kind == "hold":
        flexion = np.stack([_u(rng, 35, 60, 4), _u(rng, 45, 75, 4), _u(rng, 20, 40, 4)], axis=1)
        thumb = (_u(rng, 30, 55), _u(rng, 40, 65), (_u(rng, 15, 35), _u(rng, 10, 30)))
        spread = _u(rng, 0.0, 0.3)
    elif kind in _OUT_FINGERS:
        flexion = _curled(rng, 4)
        for f in _OUT_FINGERS[kind]:  # the fingers out, nearly straight
            flexion[f] = [_u(rng, -5, 20), _u(rng, 0, 15), _u(rng, 0, 10)]
        if kind == "horns" and rng.random() < 1 / 3:  # "I love you": the thumb out as well
            thumb = (_u(rng, 45, 75), _u(rng, 5, 25), (_u(rng, 0, 15), _u(rng, 0, 15)))
        else:  # tucked over the curled fingers
            thumb = _tucked_thumb(rng)
        spread = _u(rng, 0.3, 1.0)
    elif kind == "point_flexed":  # the finger bent at its knuckle alone, straight beyond it
        index = [_u(rng, 40, 95), _u(rng, 0, 20), _u(rng, 0, 15)]
        curled = _curled(rng, 3)
        flexion = np.vstack([index, curled])
        # tucked over the curled middle finger, or stuck out
        thumb = _tucked_thumb(rng) if rng.random() < 0.5 else _stuck_out_thumb(rng)
        spread = _u(rng, 0.0, 0.3)
    elif kind in _TIP_GAP:
        return _thumb_to_index(kind, rng)
    else:
        raise ValueError(f"unknown hand kind {kind!r}; expected one of {KINDS}")
    abduction, palmar, thumb_flex = thumb
    return HandPose(
        flexion=np.asarray(flexion, dtype=np.float64),
        spread=float(spread),
        thumb_abduction=float(abduction),
        thumb_palmar=float(palmar),
        thumb_flexion=(float(thumb_flex[0]), float(thumb_flex[1])),
    )


@lru_cache(maxsize=1)
def _thumbs() -> tuple[Array, Array]:
    """20,000 thumbs drawn once, (abduction, palmar, MCP, IP) degrees (N, 4), and their tips in
    the hand's frame (N, 3): a thumb's tip does not depend on the fingers."""
    rng = np.random.default_rng(21)
    angles = np.stack([rng.uniform(10, 80, 20000), rng.uniform(0, 70, 20000),
                       rng.uniform(0, 50, 20000), rng.uniform(0, 50, 20000)], axis=1)  # fmt: skip
    flat = np.zeros((4, 3))
    tips = np.array([skeleton(HandPose(flat, 0.0, a[0], a[1], (a[2], a[3])))[4] for a in angles])
    return angles, tips


def _thumb_to_index(kind: str, rng: np.random.Generator) -> HandPose:
    """A ``pinch`` or ``measure`` pose: the index finger curled (a pinch more), the others folded
    tight or half, and a thumb drawn from those (:func:`_thumbs`) whose tip lies ``_TIP_GAP``
    from the index tip; the index is drawn again while no thumb reaches it."""
    lo, hi = _TIP_GAP[kind]
    angles, tips = _thumbs()
    for _ in range(100):
        if kind == "pinch":
            index = [_u(rng, 20, 55), _u(rng, 35, 75), _u(rng, 15, 45)]
        else:
            index = [_u(rng, 20, 50), _u(rng, 45, 75), _u(rng, 20, 45)]
        if rng.random() < 0.7:  # the others folded into the palm
            others = _curled(rng, 3)
        else:  # half closed, loosely
            others = np.stack([_u(rng, 20, 60, 3), _u(rng, 30, 80, 3), _u(rng, 10, 45, 3)], 1)
        flexion = np.vstack([index, others])
        spread = float(_u(rng, 0.0, 0.3))
        tip = skeleton(HandPose(flexion, spread, 0.0, 0.0, (0.0, 0.0)))[8]
        gap = np.linalg.norm(tips - tip, axis=1)
        fits = np.flatnonzero((gap >= lo) & (gap <= hi))
        if fits.size:
            a = angles[int(rng.choice(fits))]
            return HandPose(flexion, spread, float(a[0]), float(a[1]), (float(a[2]), float(a[3])))
    raise RuntimeError(f"no thumb reaches the index finger for {kind!r}")  # pragma: no cover


def skeleton(pose: HandPose) -> Array:
    """The 21 landmarks of a right hand in its local frame (a, b, c), in palm lengths."""
    out = np.zeros((21, 3))
    palmar = np.array([0.0, 0.0, 1.0])
    for f in range(4):
        mcp_flex = pose.flexion[f, 0]
        arch = _ARCH[f] * np.clip(np.mean(pose.flexion[:, 0]) / 90.0, 0.0, 1.0)
        base = _MCP[f] + [0.0, 0.0, arch]
        # flexed fingers converge towards the base of the thumb
        psi = np.deg2rad(_SPREAD_DEG[f] * (0.3 + 0.7 * pose.spread) * (1 - 0.5 * mcp_flex / 90))
        along = np.array([np.sin(psi), np.cos(psi), 0.0])
        joints = [base]
        phi = 0.0
        for k in range(3):
            phi += np.deg2rad(pose.flexion[f, k])
            joints.append(
                joints[-1] + _SEGMENTS[f, k] * (np.cos(phi) * along + np.sin(phi) * palmar)
            )
        out[5 + 4 * f : 9 + 4 * f] = joints

    alpha, beta = np.deg2rad(pose.thumb_abduction), np.deg2rad(pose.thumb_palmar)
    meta = np.cos(beta) * np.array([np.sin(alpha), np.cos(alpha), 0.0]) + np.sin(beta) * palmar
    # the thumb flexes across the palm, towards its ulnar side
    bend = np.array([-1.0, 0.0, 0.15])
    bend -= bend.dot(meta) * meta
    bend /= np.linalg.norm(bend)
    out[1] = _THUMB_CMC
    out[2] = out[1] + _THUMB_SEGMENTS[0] * meta
    phi = 0.0
    for k, flex in enumerate(pose.thumb_flexion):
        phi += np.deg2rad(flex)
        out[3 + k] = out[2 + k] + _THUMB_SEGMENTS[1 + k] * (np.cos(phi) * meta + np.sin(phi) * bend)
    return out


def chiral(local: Array, handedness: str) -> Array:
    """The right-hand local skeleton as the given hand ("Right" or "Left")."""
    if handedness == "Right":
        return local
    if handedness == "Left":
        mirrored: Array = local * np.array([-1.0, 1.0, 1.0])
        return mirrored
    raise ValueError(f"handedness must be 'Right' or 'Left', got {handedness!r}")


def frame_rotation(distal: npt.ArrayLike, palmar: npt.ArrayLike) -> Array:
    """Rotation from local (a, b, c) to world given the palm's distal and palmar directions.

    The palmar direction is made orthogonal to the distal one; for a left hand, apply it to the
    mirrored skeleton from :func:`chiral`.
    """
    u = np.asarray(distal, dtype=np.float64)
    u = u / np.linalg.norm(u)
    n = np.asarray(palmar, dtype=np.float64) - np.dot(palmar, u) * u
    n /= np.linalg.norm(n)
    r = np.cross(u, n)
    return np.stack([r, u, n], axis=1)


def align_rotation(
    local_dir: Array, local_normal: Array, world_dir: Array, world_normal: Array
) -> Array:
    """The rotation that takes ``local_dir`` to ``world_dir`` and turns ``local_normal`` as close
    to ``world_normal`` as that allows."""

    def basis(d: Array, n: Array) -> Array:
        e1 = d / np.linalg.norm(d)
        e2 = n - np.dot(n, e1) * e1
        norm = np.linalg.norm(e2)
        if norm < 1e-9:  # the normal is parallel to the direction: take any perpendicular
            e2 = np.cross(e1, [1.0, 0.0, 0.0] if abs(e1[0]) < 0.9 else [0.0, 1.0, 0.0])
            norm = np.linalg.norm(e2)
        e2 = e2 / norm
        return np.stack([e1, e2, np.cross(e1, e2)], axis=1)

    rotation: Array = basis(world_dir, world_normal) @ basis(local_dir, local_normal).T
    return rotation


def rotate_about(vector: Array, axis: Array, angle: float) -> Array:
    """Rodrigues' rotation of ``vector`` about the unit ``axis`` by ``angle`` radians."""
    k = axis / np.linalg.norm(axis)
    rotated: Array = (
        vector * np.cos(angle)
        + np.cross(k, vector) * np.sin(angle)
        + k * np.dot(k, vector) * (1 - np.cos(angle))
    )
    return rotated


def seen_from(world: Array, rng: np.random.Generator) -> tuple[Array, Array]:
    """A hand's landmarks (21, 3) seen through a pinhole from a random side (every direction
    alike), at 3 to 8 palm lengths from the palm's middle, the image turned any way about its
    axis: (21, 2) in image units (the ``hand`` feature drops the scale), and the unit direction
    the camera looks in (in ``world``'s frame)."""
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    x = np.cross(d, rng.normal(size=3))
    x /= np.linalg.norm(x)
    y = np.cross(d, x)
    centre = (world[0] + world[9]) / 2
    rel = world - (centre - d * rng.uniform(3.0, 8.0))
    z = rel @ d
    out: Array = np.stack([rel @ x / z, rel @ y / z], axis=-1)
    return out, d

"""Who recorded each real hand shape, which family of hand shape it is, and the leave-recorder-out
folds over the recorders.

The real shapes (``shared/data/hand_shapes``) come from 31 sources: kinivi's ``keypoint.csv`` (a
few people at one webcam) and the 30 files of ``recorders/``, each one person or one team at one
webcam. Their rows are consecutive video frames, so a recorder is one group: every figure on real
shapes is measured on recorders the scored model did not train on, and folds split recorders,
never rows.

A recorder's own class name says which shape its rows show (``recorders/INDEX.csv`` maps each to
pointing or not); :data:`FAMILY_OF` groups the names into families, so that a model's failures can
be read by kind of hand and the simulator can ask for a kind:

- ``point``: the index finger out, the others curled (the only pointing family);
- ``fist``, ``palm``, ``half_open`` (a C or O), ``ok``, ``thumb`` (thumbs up / down, shaka);
- ``v`` (peace, scissors, ASL U / V / H / K / R), ``horns`` (index and little finger, "I love
  you"), ``three`` (index, middle and ring): **the index finger out with one or two others**, the
  not-pointing shapes that a rule reading the index finger alone takes for pointing;
- ``four`` (four fingers, the thumb folded), ``middle`` (the middle finger alone), ``other``
  (shapes with the index finger curled that fit none of the above: ASL I, J, ...).
"""

from __future__ import annotations

from collections.abc import Sequence

KINIVI = "kinivi/hand-gesture-recognition-mediapipe"  # ../keypoint.csv
KINIVI_LABELS = {0: "Open", 1: "Close", 2: "Pointer", 3: "OK"}  # keypoint_labels.csv

FAMILIES = ("point", "fist", "palm", "half_open", "ok", "thumb", "v", "horns", "three", "four",
            "middle", "other")  # fmt: skip
INDEX_WITH_OTHERS = ("v", "horns", "three")
# pointing classes whose finger points at the webcam, foreshortened (the others point up or aside)
TOWARDS_CAMERA = ("pointIn", "You")

_NAMES: dict[str, tuple[str, ...]] = {
    "point": ("D", "Gear 1", "One", "Pointer", "You", "pointIn", "pointUp"),
    "fist": ("A", "Close", "Fist", "Letra_A", "E", "M", "N", "S", "T", "Yes", "SORRY"),
    "palm": ("B", "Hello", "hello", "Hi-Five", "Open", "Palm", "Palm_Open", "openPalmUp",
             "Forward", "Letra_B", "Stop", "Thanks", "Thank you", "Thankyou", "THANK YOU",
             "PLEASE"),
    "half_open": ("C", "O"),
    "ok": ("OK", "Ok", "F"),
    "thumb": ("Thumbs Up", "Thumbs\xa0Up", "Thumbs up", "thumbs up", "ThumbsUp", "Thumbsup",
              "THUMB UP", "THUMB DOWN", "Thumbs Down", "ThumbsDown", "Call me", "Shaka", "Y"),
    "v": ("Peace", "PointerAndMiddle", "Scissor", "V", "Victory", "Gear 2", "U", "H", "K", "R"),
    "horns": ("I Love You", "I love you", "I_love_You", "Rock", "Roll n Rock", "Spiderman?"),
    "three": ("Three", "Gear 3", "W"),
    "four": ("Gear 4", "Four"),
    "middle": ("Fuck", "I love you SO much"),
    "other": ("I", "J"),
}  # fmt: skip
# A class name that one recorder used for another shape (recorders/INDEX.csv says which)
_OVERRIDES: dict[tuple[str, str], str] = {
    ("huyg1108/hand-gesture-recognition-mediapipe-for-car", "Stop"): "horns",  # index + little
    ("huyg1108/hand-gesture-recognition-mediapipe-for-car", "Left"): "thumb",  # thumb held out
    ("abhiramvad/hand-gesture-recognition-mediapipe", "Three"): "other",  # middle, ring, little
}
FAMILY_OF: dict[str, str] = {name: fam for fam, names in _NAMES.items() for name in names}


def family(recorder: str, orig_class: str) -> str:
    """The family of one recorder's class (module docstring); KeyError for a name not mapped."""
    fam = _OVERRIDES.get((recorder, orig_class)) or FAMILY_OF.get(orig_class)
    if fam is None:
        raise KeyError(f"{recorder}: class {orig_class!r} has no hand-shape family; add it")
    return fam


def recorder_folds(
    pointing_rows: dict[str, int], total_rows: dict[str, int], k: int
) -> list[tuple[str, ...]]:
    """``k`` groups of recorders, fixed by the counts alone (no seed): the recorders with pointing
    rows dealt out first, most rows first, in snake order so that every fold holds pointing
    hands of about as many people; then the others, most rows first, each to the fold with the
    fewest rows so far."""
    names = sorted(total_rows)
    if not 1 < k <= len(names):
        raise ValueError(f"{len(names)} recorders cannot be cut into {k} folds")
    folds: list[list[str]] = [[] for _ in range(k)]
    rows = [0] * k
    pointers = sorted((n for n in names if pointing_rows.get(n, 0) > 0),
                      key=lambda n: (-pointing_rows[n], n))  # fmt: skip
    for i, name in enumerate(pointers):
        lap, pos = divmod(i, k)
        f = pos if lap % 2 == 0 else k - 1 - pos
        folds[f].append(name)
        rows[f] += total_rows[name]
    for name in sorted((n for n in names if n not in pointers), key=lambda n: (-total_rows[n], n)):
        f = min(range(k), key=lambda j: (rows[j], j))
        folds[f].append(name)
        rows[f] += total_rows[name]
    return [tuple(sorted(f)) for f in folds]


def fold_of(folds: Sequence[Sequence[str]], recorder: str) -> int:
    for i, f in enumerate(folds):
        if recorder in f:
            return i
    raise KeyError(f"{recorder} is in no fold")

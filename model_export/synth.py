"""A seeded simulator of MM-ITF's scene: a person across a table pointing at objects, seen by a
robot's eye camera. Built in 3D, projected through the camera, then made to look like what
MediaPipe and an object detector report.

A scene is one table layout, one camera and one person; its frames share them and differ in what the
hands do. Per frame, each hand is one of

- pointing: the fingertip lies on the line from the person's dominant eye to the target (people
  point along the eye–fingertip line), the index finger extended and the others curled;
- resting: flat, relaxed or in a fist on the table, hanging open or relaxed by the body (standing
  people only), or held near the body.

Frames hold one or two hands: one pointing, one pointing and one resting, both pointing at
different targets, one resting, or both resting.

World frame (metres): table top z = 0, robot side y = 0, x to the robot's right, z up; the person
stands or sits at y > depth facing the robot, so their right hand is at -x (the image's left).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from app.features import INDEX_TIP, relation_angles
from model_export.camera import Camera
from model_export.dataset import HandRecord, ObjectRecord, Sample, Split, make_split
from model_export.hand import (
    align_rotation,
    chiral,
    frame_rotation,
    rotate_about,
    sample_pose,
    skeleton,
)
from model_export.recorders import KINIVI
from model_export.shapes import HandShapes, place_shape

Array = npt.NDArray[np.float64]
# 2: hard negatives (hands held up, reaching, grasping, holding); 3: raised; 4: real shapes of all
# 31 recorders, by family (``shape_sources="all"``); 5: the pinch and the C of "measure"
GENERATOR_VERSION = 5


def seed_version(cfg: SimConfig) -> int:
    """The version in the scenes' seeds: without raised hands (``raised=0``) generator 3 draws
    what generator 2 did, seeds included, so that the first models' data regenerate. Generators
    4 and 5 keep generator 3's seeds: their scenes are laid out the same; only real shapes (4)
    and hard negatives (5) differ."""
    return 3 if cfg.raised > 0 else 2


# Household objects of the YCB set (Calli et al. 2015) and the cubes of the real frames:
# (label, width, depth, height) in metres.
CATALOGUE: tuple[tuple[str, float, float, float], ...] = (
    ("cracker box", 0.16, 0.06, 0.21),
    ("sugar box", 0.09, 0.04, 0.175),
    ("soup can", 0.066, 0.066, 0.10),
    ("mustard bottle", 0.095, 0.058, 0.19),
    ("tuna can", 0.085, 0.085, 0.033),
    ("pudding box", 0.11, 0.089, 0.035),
    ("gelatin box", 0.085, 0.07, 0.028),
    ("meat can", 0.10, 0.05, 0.083),
    ("banana", 0.19, 0.06, 0.036),
    ("apple", 0.075, 0.075, 0.075),
    ("lemon", 0.054, 0.054, 0.068),
    ("orange", 0.073, 0.073, 0.073),
    ("pear", 0.066, 0.066, 0.10),
    ("pitcher", 0.14, 0.14, 0.24),
    ("bleach cleanser", 0.10, 0.068, 0.25),
    ("bowl", 0.16, 0.16, 0.055),
    ("mug", 0.117, 0.081, 0.081),
    ("scissors", 0.20, 0.087, 0.014),
    ("marker", 0.12, 0.02, 0.02),
    ("wood block", 0.085, 0.085, 0.20),
    ("tennis ball", 0.065, 0.065, 0.065),
    ("red cube", 0.07, 0.07, 0.07),
    ("green cube", 0.07, 0.07, 0.07),
    ("yellow cube", 0.07, 0.07, 0.07),
    ("blue cube", 0.07, 0.07, 0.07),
)

# (width, height) and relative frequency; robot eye cameras, webcams, and portrait frames like
# the real tabletop photos (700 x 950)
IMAGE_SIZES: tuple[tuple[int, int, float], ...] = (
    (640, 480, 3.0),
    (800, 600, 2.0),
    (1280, 720, 2.0),
    (960, 720, 1.0),
    (960, 960, 1.0),
    (700, 950, 2.0),
    (480, 640, 1.0),
    (720, 1280, 1.0),
)

# Objects per scene: mostly about ten, as in the paper, sometimes few, now and then one.
_COUNT_WEIGHTS = {1: 6, 2: 3, 3: 3, 4: 4, 5: 4, 6: 5, 7: 7, 8: 10, 9: 14, 10: 17, 11: 15, 12: 12}

FRAME_TYPES: tuple[tuple[tuple[str, ...], float], ...] = (
    (("point",), 0.40),
    (("point", "rest"), 0.20),
    (("point", "point"), 0.10),
    (("rest",), 0.12),
    (("rest", "rest"), 0.18),
)

ALIGNED_DEG = 10.0  # another object this close to the pointing line is a hard case
MANY_OBJECTS = 10
MAX_OBJECTS = 12  # detections per frame, false ones included


@dataclass(frozen=True)
class SimConfig:
    """What the simulator varies and how much. The defaults are the shipped dataset's."""

    n_scenes: int = 30  # the protocol's scenes: test, and the folds' training and validation
    frames_per_scene: int = 20
    seed: int = 0
    extra_train_scenes: int = 0  # more scenes for training only, never tested or validated on
    n_test: int = 6
    n_folds: int = 8
    real_shapes: float = 0.25  # share of hands whose configuration is a real MediaPipe hand
    jitter_px: tuple[float, float] = (1.0, 3.0)  # MediaPipe landmark noise, σ range per hand
    outlier_rate: float = 0.06  # hands with a larger landmark error (a finger, or the scale)
    miss_rate: float = 0.03  # a visible non-target object the detector misses
    occluded_miss_rate: float = 0.5  # ... when a hand hides its centre
    spurious_rate: float = 0.08  # frames with a false detection
    centroid_noise: float = 0.03  # detector box-edge noise, as a share of the box size
    finger_error_deg: float = 3.0  # per-gesture random error of the finger's direction
    person_bias_deg: float = 2.0  # σ of each person's systematic finger offset, per axis
    hard_negatives: float = 0.5  # share of non-pointing hands held up, reaching or grasping
    # the weight of the "raised" hard negatives (HARD_NEGATIVES): 1 as listed there; 0 none,
    # which draws exactly what generator 2 drew (the first models' data)
    raised: float = 1.0
    # where real shapes come from: "all" 31 recorders (generator 4), or "kinivi" alone (3)
    shape_sources: str = "all"
    # the recorders real shapes may be drawn from (None: every one of ``shape_sources``): a
    # leave-recorder-out fold trains on data without its held-out recorders
    shape_recorders: tuple[str, ...] | None = None
    # generator 4, each 0 in a config stored before it (``from_json``): the share of scenes seen
    # by a camera beside the person instead of across the table; the share of pointing hands
    # whose index finger is bent at its DIP, so that DIP -> TIP leaves the finger's line; the
    # weight of the hard negatives with the index finger out with others (HARD_NEGATIVES)
    side_cameras: float = 0.25
    bent_fingers: float = 0.2
    index_out: float = 1.0
    # generator 5 (0 in a config stored before it): the weight of the hard negatives with the
    # thumb and the index curled towards each other, a pinch or a C (HARD_NEGATIVES)
    pinch: float = 1.0

    def to_json(self) -> dict[str, Any]:
        d = self.__dict__.copy()
        d["jitter_px"] = list(self.jitter_px)
        if self.shape_recorders is not None:
            d["shape_recorders"] = list(self.shape_recorders)
        return d

    def recorders(self) -> tuple[str, ...] | None:
        """The recorders real shapes are drawn from; None: all of a table of every recorder."""
        if self.shape_recorders is not None:
            return self.shape_recorders
        return (KINIVI,) if self.shape_sources == "kinivi" else None

    @staticmethod
    def from_json(d: dict[str, Any]) -> SimConfig:
        """The config a dataset's ``meta.json`` or a manifest stored; one written before generator
        4 drew kinivi's shapes alone."""
        args = dict(d)
        args["jitter_px"] = tuple(args.get("jitter_px", (1.0, 3.0)))
        for key, legacy in (("shape_sources", "kinivi"), ("side_cameras", 0.0),
                            ("bent_fingers", 0.0), ("index_out", 0.0), ("pinch", 0.0)):  # fmt: skip
            args.setdefault(key, legacy)
        if args.get("shape_recorders") is not None:
            args["shape_recorders"] = tuple(args["shape_recorders"])
        return SimConfig(**args)


@dataclass(frozen=True)
class Table:
    half_width: float
    depth: float
    height: float  # above the floor

    def outline(self) -> Array:
        hw, d = self.half_width, self.depth
        return np.array([[-hw, 0, 0], [hw, 0, 0], [hw, d, 0], [-hw, d, 0]], dtype=np.float64)


@dataclass(frozen=True)
class Person:
    height: float  # stature, m
    standing: bool
    x: float  # torso centre
    y: float
    dominant_hand: str  # "Right" or "Left"
    dominant_eye: str
    shoulder_width: float
    upper_arm: float
    forearm: float
    palm: float  # wrist to middle-finger MCP, m
    follow_arm: float  # how far the finger's direction leans from the eye line to the arm line
    bias: tuple[float, float]  # systematic finger offset, degrees: yaw, pitch
    table_height: float

    def side_x(self, side: str) -> float:
        """World x direction of the person's ``side``: they face the robot, so right is -x."""
        return -1.0 if side == "Right" else 1.0

    def _heights(self) -> tuple[float, float, float]:
        """(hip, shoulder, eye) heights above the table top."""
        h = self.height
        if self.standing:  # Drillis & Contini 1966 segment proportions
            hip, shoulder, eye = 0.53 * h, 0.818 * h, 0.936 * h
        else:
            seat = 0.45
            hip, shoulder, eye = seat + 0.05, seat + 0.34 * h, seat + 0.455 * h
        return hip - self.table_height, shoulder - self.table_height, eye - self.table_height

    def _lean(self, point: Array, lean_deg: float) -> Array:
        hip = self._heights()[0]
        lam = np.deg2rad(lean_deg)
        up = point[2] - hip
        return np.array([point[0], point[1] - up * np.sin(lam), hip + up * np.cos(lam)])

    def shoulder(self, side: str, lean_deg: float) -> Array:
        _, shoulder, _ = self._heights()
        p = np.array([self.x + self.side_x(side) * self.shoulder_width / 2, self.y, shoulder])
        return self._lean(p, lean_deg)

    def eye(self, lean_deg: float) -> Array:
        _, _, eye = self._heights()
        # the dominant eye, 3.2 cm off the midline; the eyes sit ahead of the shoulders' plane
        p = np.array([self.x + self.side_x(self.dominant_eye) * 0.032, self.y - 0.09, eye])
        return self._lean(p, lean_deg)

    def torso(self) -> Array:
        _, shoulder, _ = self._heights()
        return np.array([self.x, self.y, shoulder - 0.2])

    def waist(self) -> Array:
        """Just above the hips (seated: just above the table top), where resting hands are."""
        hip, _, _ = self._heights()
        return np.array([self.x, self.y, max(hip + 0.1, 0.1)])

    @property
    def arm(self) -> float:
        return self.upper_arm + self.forearm


@dataclass(frozen=True)
class SimulatedObject:
    label: str
    x: float
    y: float
    size: tuple[float, float, float]  # width, depth, height
    yaw: float  # radians

    def corners(self) -> Array:
        w, d, h = self.size
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        pts = []
        for dx in (-w / 2, w / 2):
            for dy in (-d / 2, d / 2):
                for z in (0.0, h):
                    pts.append([self.x + c * dx - s * dy, self.y + s * dx + c * dy, z])
        return np.array(pts)

    def aim_point(self) -> Array:
        """Where a person aims when pointing at the object: its middle."""
        return np.array([self.x, self.y, self.size[2] / 2])

    @property
    def radius(self) -> float:
        return float(np.hypot(self.size[0], self.size[1]) / 2)


@dataclass(frozen=True)
class SimulatedScene:
    scene_id: int
    camera: Camera
    table: Table
    person: Person
    objects: tuple[SimulatedObject, ...]

    def to_json(self) -> dict[str, Any]:
        table_px, _ = self.camera.project(self.table.outline())
        return {
            "scene": self.scene_id,
            "camera": self.camera.to_dict(),
            "table": self.table.__dict__,
            "table_outline_px": np.round(table_px, 1).tolist(),
            "person": {k: v for k, v in self.person.__dict__.items()},
            "objects": [
                {"label": o.label, "x": o.x, "y": o.y, "size": list(o.size), "yaw": o.yaw}
                for o in self.objects
            ],
        }


@dataclass
class _Hand:
    """A hand in the making: its world landmarks and what it does."""

    side: str
    world: Array  # (21, 3)
    target: int | None  # index into scene.objects
    kind: str
    placement: str
    pixels: Array = field(default_factory=lambda: np.zeros((21, 2)))
    eye: Array | None = None  # the eye a pointing hand aligned its fingertip with
    decoy: int | None = None  # a hard negative's index finger line was aimed at this object


# --------------------------------------------------------------------------- scenes


def sample_scene(
    scene_id: int, rng: np.random.Generator, cfg: SimConfig | None = None
) -> SimulatedScene:
    """A table, a camera looking at it and a person across it, and a layout of objects.

    The object count is drawn first and kept while the rest is redrawn, so that views too narrow
    for many objects do not bias the counts towards few. ``cfg.side_cameras`` of the scenes are
    seen by a camera beside the person, at the table's side."""
    beside = cfg is not None and cfg.side_cameras > 0 and rng.random() < cfg.side_cameras
    count = _sample_count(rng)
    for _ in range(500):
        table = Table(
            half_width=rng.uniform(0.45, 0.75),
            depth=rng.uniform(0.5, 0.9),
            height=rng.uniform(0.45, 0.78),
        )
        person = _sample_person(rng, table)
        camera = _sample_camera(rng, table, beside)
        # the camera must see the table's middle, where the objects are, and the person's waist
        checks = np.array([[0, 0.15, 0], [0, table.depth * 0.85, 0], person.waist()])
        px, front = camera.project(checks)
        if not (
            front.all() and camera.inside(px, margin=0.03 * min(camera.width, camera.height)).all()
        ):
            continue
        objects = _place_objects(rng, table, camera, count)
        if objects is not None:
            return SimulatedScene(scene_id, camera, table, person, objects)
    raise RuntimeError("could not sample a scene whose camera sees the table and the person")


def _sample_count(rng: np.random.Generator) -> int:
    counts = np.array(list(_COUNT_WEIGHTS))
    weights = np.array(list(_COUNT_WEIGHTS.values()), dtype=np.float64)
    return int(rng.choice(counts, p=weights / weights.sum()))


def _sample_person(rng: np.random.Generator, table: Table) -> Person:
    height = float(np.clip(rng.normal(1.72, 0.09), 1.52, 1.98))
    standing = bool(rng.random() < 0.75)  # more are drawn than kept: the camera must see the waist
    dominant = "Right" if rng.random() < 0.88 else "Left"
    eye = dominant if rng.random() < 0.75 else ("Left" if dominant == "Right" else "Right")
    scale = rng.normal(1.0, 0.04)  # limb proportions vary a little from person to person
    hand_length = 0.108 * height * rng.normal(1.0, 0.05)
    return Person(
        height=height,
        standing=standing,
        x=rng.uniform(-0.15, 0.15),
        y=table.depth + (rng.uniform(0.1, 0.3) if standing else rng.uniform(0.2, 0.35)),
        dominant_hand=dominant,
        dominant_eye=eye,
        shoulder_width=0.23 * height * rng.normal(1.0, 0.05),
        upper_arm=0.186 * height * scale,
        forearm=0.146 * height * scale,
        palm=0.47 * hand_length,
        follow_arm=rng.uniform(0.05, 0.3),
        bias=(float(rng.normal(0, 1)), float(rng.normal(0, 1))),  # scaled by the config
        table_height=table.height,
    )


def _sample_camera(rng: np.random.Generator, table: Table, beside: bool = False) -> Camera:
    """The robot's eye camera: across the table from the person, at its near edge, looking down
    across it; or, ``beside``, at the table's left or right end looking across it at the objects
    and the person, so that their pointing runs across its image rather than towards it."""
    sizes = np.array([s[2] for s in IMAGE_SIZES])
    w, h, _ = IMAGE_SIZES[int(rng.choice(len(IMAGE_SIZES), p=sizes / sizes.sum()))]
    end = float(rng.choice([-1.0, 1.0])) if beside else 0.0
    fov = rng.uniform(70 if beside else 65, 110)
    fisheye = rng.uniform(0.2, 0.7)
    if beside:
        position = [end * (table.half_width + rng.uniform(0.05, 0.3)),
                    table.depth * rng.uniform(0.3, 0.8), rng.uniform(0.25, 0.5)]  # fmt: skip
        target = [rng.uniform(-0.1, 0.1), table.depth * rng.uniform(0.4, 0.9),
                  rng.uniform(-0.1, 0.1)]  # fmt: skip
    else:
        position = [rng.uniform(-0.05, 0.05), rng.uniform(-0.15, -0.03), rng.uniform(0.22, 0.45)]
        target = [rng.uniform(-0.08, 0.08), table.depth * rng.uniform(0.15, 0.8),
                  rng.uniform(-0.15, 0.1)]  # fmt: skip
    return Camera.looking_at(
        width=w,
        height=h,
        diagonal_fov_deg=fov,
        fisheye=fisheye,
        position=position,
        target=target,
        roll_deg=rng.normal(0, 2),
        principal_offset=(rng.normal(0, 0.01), rng.normal(0, 0.01)),
    )


def _place_objects(
    rng: np.random.Generator, table: Table, camera: Camera, n: int
) -> tuple[SimulatedObject, ...] | None:
    labels = rng.choice(len(CATALOGUE), size=n, replace=n > len(CATALOGUE))
    placed: list[SimulatedObject] = []
    x_max = min(table.half_width - 0.08, 0.55)
    margin = 0.03 * min(camera.width, camera.height)
    for li in labels:
        label, w, d, h = CATALOGUE[int(li)]
        for _ in range(300):
            obj = SimulatedObject(
                label=label,
                x=rng.uniform(-x_max, x_max),
                y=rng.uniform(0.1, table.depth - 0.1),
                size=(w, d, h),
                yaw=rng.uniform(0, np.pi),
            )
            # at least 3 cm of table between any two objects
            if any(
                np.hypot(obj.x - o.x, obj.y - o.y) < obj.radius + o.radius + 0.03 for o in placed
            ):
                continue
            px, front = camera.project(obj.corners())
            if front.all() and camera.inside(px, margin).all():
                placed.append(obj)
                break
        else:
            return None
    return tuple(placed)


# --------------------------------------------------------------------------- hands


def _pointing_hand(
    scene: SimulatedScene, side: str, target: int, rng: np.random.Generator, cfg: SimConfig
) -> _Hand | None:
    """A hand pointing at ``scene.objects[target]`` with the fingertip on the eye–target line.

    The fingertip sits on the line from the eye to the target, between 30 % and 98 % of the arm's
    full reach from the shoulder. Half the gestures lean in close, the fingertip 4–15 cm from
    the target's middle as in the real tabletop frames, bending over the table as far as that
    takes (standing up to 60°, seated up to 30°); the rest point from 15–50 cm, leaning less.
    """
    person = scene.person
    obj = scene.objects[target]
    aim = obj.aim_point()
    full = person.arm + 2.0 * person.palm  # shoulder to the index tip, arm stretched
    close = rng.random() < 0.5
    max_lean = 60.0 if person.standing else 30.0
    for _ in range(30):
        standoff = rng.uniform(0.04, 0.15) if close else rng.uniform(0.15, 0.5)
        lean = rng.uniform(0, 0.75 * max_lean) if close else rng.uniform(0, 0.5 * max_lean)
        while True:
            shoulder, eye = person.shoulder(side, lean), person.eye(lean)
            dist = float(np.linalg.norm(aim - eye))
            u = (aim - eye) / dist
            t_far = _reach_along(eye, shoulder, u, 0.98 * full)
            if not close or lean >= max_lean or (np.isfinite(t_far) and t_far >= dist - standoff):
                break
            lean = min(lean + 5.0, max_lean)
        if not np.isfinite(t_far):
            continue
        t_near = _reach_along(eye, shoulder, u, 0.3 * full)
        t = float(np.clip(dist - standoff, t_near if np.isfinite(t_near) else 0.0, t_far))
        tip = eye + t * u
        if tip[2] < obj.size[2] + 0.02 or dist - t < 0.04:
            continue
        direction = _finger_direction(tip, aim, shoulder, person, rng, cfg)
        pose = sample_pose("point", rng)
        if cfg.bent_fingers > 0 and rng.random() < cfg.bent_fingers:
            # the last joint bent: the whole finger still aims, its DIP -> TIP segment does not
            flexion = pose.flexion.copy()
            flexion[0, 2] += rng.uniform(15, 35)
            pose = replace(pose, flexion=flexion)
        local = chiral(skeleton(pose) * person.palm, side)
        # pointing is done palm down, the hand rolled a little, now and then thumb up
        medial = np.array([-person.side_x(side), 0.0, 0.0])
        roll = np.deg2rad(rng.uniform(50, 90) if rng.random() < 0.25 else rng.normal(0, 20))
        normal = np.cos(roll) * np.array([0.0, 0.0, -1.0]) + np.sin(roll) * medial
        rot = align_rotation(local[8] - local[5], np.array([0.0, 0.0, 1.0]), direction, normal)
        world = tip + (local - local[INDEX_TIP]) @ rot.T
        if not _arm_can_hold(world, shoulder, person):
            continue
        return _Hand(
            side=side, world=world, target=target, kind="point", placement="pointing", eye=eye
        )
    return None


def _reach_along(eye: Array, shoulder: Array, u: Array, radius: float) -> float:
    """How far along the ray eye + t·u (t ≥ 0) the sphere of ``radius`` about the shoulder ends;
    NaN when the ray never comes within reach."""
    w = eye - shoulder
    b = float(u @ w)
    disc = b * b - (float(w @ w) - radius**2)
    if disc < 0:
        return float("nan")
    t = -b + float(np.sqrt(disc))
    return t if t >= 0 else float("nan")


def _finger_direction(
    tip: Array,
    aim: Array,
    shoulder: Array,
    person: Person,
    rng: np.random.Generator,
    cfg: SimConfig,
) -> Array:
    """The index finger's direction: not the eye–target line the fingertip lies on.

    People align the fingertip with the line from the eye to the target (Henriques & Crawford
    2002, J. Neurophysiol. 87(4); Herbort & Kunde 2016, J. Exp. Psychol. Hum. Percept. Perform.
    42(4)), and rays cast along the finger or the arm then miss the target by several degrees,
    with offsets systematic for each person (Mayer et al., "Modeling distant pointing for
    compensating systematic displacements", CHI 2015). We lean the finger from the eye–target line
    towards the shoulder–fingertip line by a per-person share (0.05–0.3, 1–7° in this geometry),
    add each person's fixed offset (σ = 2° in yaw and pitch) and a per-gesture random error
    (σ = 3°): the finger ends up 1.8° / 5.2° / 10.1° (10th / 50th / 90th percentile) off the line
    to the target (bench/realism.py).
    """
    to_aim = (aim - tip) / np.linalg.norm(aim - tip)
    arm = (tip - shoulder) / np.linalg.norm(tip - shoulder)
    d = (1 - person.follow_arm) * to_aim + person.follow_arm * arm
    d /= np.linalg.norm(d)
    yaw, pitch = (np.deg2rad(cfg.person_bias_deg * b) for b in person.bias)
    d = rotate_about(d, np.array([0.0, 0.0, 1.0]), yaw)
    side_axis = np.cross(d, [0.0, 0.0, 1.0])
    if np.linalg.norm(side_axis) > 1e-6:
        d = rotate_about(d, side_axis, pitch)
    perp = np.cross(d, rng.normal(size=3))
    perp /= np.linalg.norm(perp)
    return rotate_about(d, perp, np.deg2rad(rng.normal(0, cfg.finger_error_deg)))


def _arm_can_hold(world: Array, shoulder: Array, person: Person) -> bool:
    """The wrist is within the arm's reach and the hand continues the forearm without bending the
    wrist more than 75°."""
    to_wrist = world[0] - shoulder
    if np.linalg.norm(to_wrist) > person.arm + 0.02:
        return False
    hand = world[9] - world[0]
    cos = to_wrist @ hand / (np.linalg.norm(to_wrist) * np.linalg.norm(hand))
    return bool(cos > np.cos(np.deg2rad(75)))


RESTING = (("table", "flat", 0.22), ("table", "relaxed", 0.22), ("table", "fist", 0.13),
           ("hanging", "open", 0.13), ("hanging", "relaxed", 0.12), ("body", "relaxed", 0.11),
           ("body", "fist", 0.07))  # fmt: skip


def _resting_hand(
    scene: SimulatedScene, side: str, rng: np.random.Generator, placement: str | None = None
) -> _Hand | None:
    """A hand that points at nothing: on the table, hanging by the body, or held near it."""
    person = scene.person
    options = [r for r in RESTING if (r[0] != "hanging" or person.standing)]
    if placement is not None:
        options = [r for r in options if r[0] == placement] or options
    weights = np.array([r[2] for r in options])
    where, kind, _ = options[int(rng.choice(len(options), p=weights / weights.sum()))]
    sx = person.side_x(side)
    medial = np.array([-sx, 0.0, 0.0])
    shoulder = person.shoulder(side, rng.uniform(0, 8))
    local = chiral(skeleton(sample_pose(kind, rng)) * person.palm, side)
    if where == "table":
        yaw = np.deg2rad(rng.uniform(-10, 50))
        distal = np.array([-sx * np.sin(yaw), -np.cos(yaw), -0.05])
        palmar = np.array([0.0, 0.0, -1.0])
        if kind == "fist":  # a fist rests on its little-finger side as often as on its knuckles
            palmar = rotate_about(palmar, distal, -sx * np.deg2rad(rng.uniform(0, 90)))
        wrist = np.array(
            [
                shoulder[0] * rng.uniform(0.3, 1.2) + rng.normal(0, 0.05),
                scene.table.depth - rng.uniform(0.05, 0.35),
                0.0,
            ]
        )
        world = wrist + local @ frame_rotation(distal, palmar).T
        world[:, 2] -= world[:, 2].min() - 0.008  # the lowest point touches the table top
        if np.linalg.norm(world[0] - shoulder) > person.arm:
            return None
    elif where == "hanging":
        distal = np.array([sx * rng.uniform(0, 0.25), rng.uniform(-0.25, 0.1), -1.0])
        turn = np.deg2rad(rng.uniform(0, 90))  # palm forward, towards the robot, or to the thigh
        palmar = np.cos(turn) * np.array([0.0, -1.0, 0.0]) + np.sin(turn) * medial
        wrist = np.array(
            [
                shoulder[0] + sx * rng.uniform(0.0, 0.06),
                person.y - rng.uniform(-0.04, 0.15),  # the arms straight down or a little forward
                shoulder[2] - person.arm * rng.uniform(0.8, 1.0),
            ]
        )
        world = wrist + local @ frame_rotation(distal, palmar).T
    else:  # held in front of the body
        distal = np.array([-sx, -rng.uniform(0, 0.5), -rng.uniform(0, 0.4)])
        palmar = np.array([0.0, 1.0, -rng.uniform(0, 1)])
        wrist = np.array(
            [
                person.x + sx * rng.uniform(0.05, 0.2),
                person.y - rng.uniform(0.12, 0.3),
                # in front of the belly or the chest when standing, at the table's edge when seated
                rng.uniform(0.03, 0.45 if person.standing else 0.25),
            ]
        )
        world = wrist + local @ frame_rotation(distal, palmar).T
        world[:, 2] = np.maximum(world[:, 2], 0.008)
    return _Hand(side=side, world=world, target=None, kind=kind, placement=where)


# Hands that point at nothing but are held where pointing hands are: up in the air over and beside
# the table, reaching towards an object, about to grasp one or holding one. (placement, shape,
# weight.) A share of the "air" hands have their index finger's DIP -> TIP line aimed at an
# object, the case that fools a rule reading the finger's angle; a reach aims the hand, and so
# often that line, at its object by itself.
# "raised" hands are held up in front of the person with the forearm near upright and shown to
# the camera (the real photos' fists and open palms, which a camera looking down onto the table
# never saw in version 2).
HARD_NEGATIVES = (("air", "fist", 0.17), ("air", "open", 0.10), ("air", "relaxed", 0.09),
                  ("air", "half", 0.11), ("air", "ok", 0.08), ("air", "thumbs_up", 0.06),
                  ("reach", "open", 0.06), ("reach", "relaxed", 0.05), ("reach", "grasp", 0.08),
                  ("pregrasp", "grasp", 0.11), ("hold", "hold", 0.09),
                  ("raised", "fist", 0.12), ("raised", "open", 0.05), ("raised", "half", 0.03),
                  ("raised", "relaxed", 0.02), ("raised", "ok", 0.02),
                  ("raised", "thumbs_up", 0.02),
                  ("air", "peace", 0.06), ("air", "horns", 0.04), ("air", "three", 0.03),
                  ("raised", "peace", 0.04), ("raised", "horns", 0.03),
                  ("raised", "three", 0.02),
                  ("air", "pinch", 0.04), ("air", "measure", 0.04),
                  ("raised", "pinch", 0.03), ("raised", "measure", 0.03))  # fmt: skip
INDEX_OUT = ("peace", "horns", "three")  # the index finger out with others (SimConfig.index_out)
PINCH = ("pinch", "measure")  # the thumb and the index towards each other (SimConfig.pinch)
AIMED_SHARE = 0.6  # of the "air" hands: the DIP -> TIP line aimed at an object


def _random_unit(rng: np.random.Generator) -> Array:
    v = rng.normal(size=3)
    out: Array = v / np.linalg.norm(v)
    return out


def _in_cone(axis: Array, rng: np.random.Generator, max_deg: float) -> Array:
    """A random direction within ``max_deg`` of ``axis``, uniform over the cone's solid angle."""
    axis = axis / np.linalg.norm(axis)
    cos_t = rng.uniform(np.cos(np.deg2rad(max_deg)), 1.0)
    perp = np.cross(axis, _random_unit(rng))
    perp /= np.linalg.norm(perp)
    out: Array = cos_t * axis + np.sqrt(1.0 - cos_t**2) * perp
    return out


def _hard_negative_kind(
    rng: np.random.Generator, raised: float = 1.0, index_out: float = 0.0, pinch: float = 0.0
) -> tuple[str, str, bool]:
    """(placement, shape, aimed) of a hard negative, drawn from ``HARD_NEGATIVES``, the raised
    hands' weights scaled by ``raised`` (``SimConfig.raised``), those with the index finger out
    with others by ``index_out`` and the pinches by ``pinch`` (each listed after the hands
    before them, so that 0 draws as the table without them did)."""
    weights = np.array([r[2] * (raised if r[0] == "raised" else 1.0)
                        * (index_out if r[1] in INDEX_OUT else 1.0)
                        * (pinch if r[1] in PINCH else 1.0)
                        for r in HARD_NEGATIVES])  # fmt: skip
    where, kind, _ = HARD_NEGATIVES[int(rng.choice(len(HARD_NEGATIVES), p=weights / weights.sum()))]
    return where, kind, where == "air" and rng.random() < AIMED_SHARE


def _hard_negative_hand(
    scene: SimulatedScene, side: str, variant: tuple[str, str, bool], rng: np.random.Generator
) -> _Hand | None:
    """A non-pointing hand held where a pointing hand could be: ``variant`` is its placement,
    shape, and whether its DIP -> TIP line is aimed at an object (``HARD_NEGATIVES``).

    The forearm is taken along the shoulder -> wrist line, as ``_arm_can_hold`` does: the hand's
    axis stays within 70° of it, and the wrist within the arm's reach."""
    person = scene.person
    where, kind, aimed = variant
    # leaning over the table as far as a reach for an object takes
    shoulder = person.shoulder(side, rng.uniform(0, 50 if person.standing else 25))
    local = chiral(skeleton(sample_pose(kind, rng)) * person.palm, side)
    up = np.array([0.0, 0.0, 1.0])
    reach = person.arm + person.palm
    near = [j for j, o in enumerate(scene.objects)
            if np.linalg.norm(o.aim_point() - shoulder) < reach]  # fmt: skip
    free = where in ("air", "raised")  # held up, not at an object
    if not free and not near:
        return None
    j = int(rng.integers(len(scene.objects))) if free else int(rng.choice(near))
    obj = scene.objects[j]
    aim = obj.aim_point()
    flat = aim - shoulder
    flat[2] = 0.0
    ahead = flat / max(float(np.linalg.norm(flat)), 1e-9)  # from the person towards the object
    for _ in range(12):
        if aimed:
            # the fingertip in the air in reach, its DIP -> TIP line through the object's middle
            # in the image: the finger along any direction in the plane of the camera, the tip and
            # the object that heads towards the object, the hand rolled any way about it
            u = _random_unit(rng)
            u[1] = -abs(u[1])
            u[2] = np.clip(u[2], -0.85, 0.4)
            tip = shoulder + u * rng.uniform(0.4, 1.0) * reach
            to_object = (aim - tip) / np.linalg.norm(aim - tip)
            camera = scene.camera.position - tip
            along = float(camera @ to_object)  # a move towards the camera does not show
            to_camera = camera - along * to_object
            k = along / float(np.linalg.norm(to_camera))
            to_camera /= np.linalg.norm(to_camera)
            beta = np.deg2rad(rng.uniform(-75, 75))
            if np.cos(beta) - k * np.sin(beta) < 0.2:  # its image would not head at the object
                continue
            direction = np.cos(beta) * to_object + np.sin(beta) * to_camera
            rot = align_rotation(local[INDEX_TIP] - local[7], _random_unit(rng), direction,
                                 _random_unit(rng))  # fmt: skip
            world = tip + (local - local[INDEX_TIP]) @ rot.T
        elif where == "raised":
            world = _raised(scene, side, shoulder, local, rng)
            # the elbow is bent: the hand need not continue the shoulder -> wrist line
            if np.linalg.norm(world[0] - shoulder) <= person.arm and world[:, 2].min() >= 0.005:
                return _Hand(side=side, world=world, target=None, kind=kind, placement=where)
            continue
        elif where == "air":  # anywhere in reach in front of the person, any orientation
            u = _random_unit(rng)
            u[1] = -abs(u[1])  # forwards, over the table, from below the shoulder to above it
            u[2] = np.clip(u[2], -0.85, 0.4)
            wrist = shoulder + u * rng.uniform(0.35, 0.95) * person.arm
            distal = _in_cone(wrist - shoulder, rng, 70.0)
            world = wrist + local @ frame_rotation(distal, _random_unit(rng)).T
        else:
            if where == "pregrasp":  # the palm over the object, facing down onto it
                distal = _in_cone(ahead - up * rng.uniform(0.0, 0.6), rng, 35.0)
                palmar = _in_cone(-up, rng, 20.0)
                lift = obj.size[2] + rng.uniform(0.04, 0.14)
                at = np.array([obj.x, obj.y, 0.0]) + up * lift
            else:
                # a reach on its way to the object, or a hand around it: the fingers towards it, the
                # palm down onto it or turned sideways to take it
                distal = _in_cone(ahead - up * rng.uniform(0.0, 1.0), rng, 15.0)
                turn = np.deg2rad(rng.uniform(60, 95) if rng.random() < 0.5 else rng.normal(0, 20))
                palmar = np.cos(turn) * -up + np.sin(turn) * np.cross(up, ahead)
                gap = rng.uniform(0.12, 0.35) if where == "reach" else obj.radius * 0.6
                at = aim - ahead * (gap + person.palm * 0.5)
                at[2] = max(at[2], 0.02) + (rng.uniform(0.0, 0.12) if where == "reach" else 0.0)
            rot = frame_rotation(distal, palmar)
            centre = (local[0] + local[9]) / 2 @ rot.T  # the palm's middle, where ``at`` is
            world = at - centre + local @ rot.T
            # fingers that would reach under the table top rest on it: the hand is lifted
            world[:, 2] += max(0.0, 0.008 - float(world[:, 2].min()))
        if world[:, 2].min() >= 0.005 and _arm_can_hold(world, shoulder, person):
            return _Hand(side=side, world=world, target=None, kind=kind, placement=where,
                         decoy=j if aimed else None)  # fmt: skip
    return None


def _raised(
    scene: SimulatedScene, side: str, shoulder: Array, local: Array, rng: np.random.Generator
) -> Array:
    """A hand held up in front of the shoulder, the forearm within 30° of upright, shown to the
    camera: the palm towards it (half), the back (a quarter) or sideways (a quarter)."""
    up = np.array([0.0, 0.0, 1.0])
    ahead = scene.camera.position - shoulder
    ahead[2] = 0.0
    ahead /= np.linalg.norm(ahead)
    outward = np.array([scene.person.side_x(side), 0.0, 0.0])
    wrist = (shoulder + ahead * rng.uniform(0.12, 0.45) + outward * rng.uniform(-0.12, 0.25)
             + up * rng.uniform(-0.35, 0.1))  # fmt: skip
    distal = _in_cone(up + ahead * rng.uniform(-0.2, 0.5), rng, 30.0)
    r = rng.random()
    if r < 0.5:
        turn = rng.normal(0, 30)
    elif r < 0.75:
        turn = rng.normal(180, 30)
    else:
        turn = float(rng.choice([-1, 1])) * rng.uniform(60, 120)
    t = np.deg2rad(turn)
    # the palmar direction: towards the camera, turned about the vertical
    palmar = np.cos(t) * ahead + np.sin(t) * np.cross(up, ahead)
    out: Array = wrist + local @ frame_rotation(distal, palmar).T
    return out


def _visible(hand: _Hand, scene: SimulatedScene) -> bool:
    """Would MediaPipe report this hand: in the image, not hidden by the table, big enough."""
    cam = scene.camera
    px, front = cam.project(hand.world)
    hand.pixels = px
    if not front.all() or not cam.inside(px, margin=1.0).all():
        return False
    hidden = cam.occluded_by_table(hand.world, scene.table.half_width, scene.table.depth)
    if hidden.sum() > 2:
        return False
    return bool(np.linalg.norm(px[9] - px[0]) >= 12.0)


# MediaPipe regresses the hand as a whole, so its errors are correlated. Measured on the real
# photos of shared/data (bench/mediapipe_jitter.py: small shifts, scalings, noise and JPEG
# re-encodings of each photo): landmarks move by about 1 px (median 1.2, up to 2.7), a sixth of
# that variance a translation of the whole hand, while the index DIP -> TIP direction turns by only
# 0.7° (median): DIP and TIP move nearly together. So most of the jitter here is shared by a
# finger's joints, a little by the hand, and only 5 % is each landmark's own; with σ = 1–3 px that
# still turns a 16 px DIP -> TIP (the simulated median) by 1–3.5°, more than measured.
_SHARED_HAND, _SHARED_FINGER, _OWN = 0.2, 0.75, 0.05  # shares of the variance
_FINGER_OF = np.array([0] + [1 + j // 4 for j in range(20)])  # the wrist is a group of its own


def _mediapipe_noise(px: Array, rng: np.random.Generator, cfg: SimConfig) -> tuple[Array, bool]:
    """Landmark jitter of σ = 1–3 px per landmark, correlated across the hand and along each
    finger, and now and then a larger error of one finger or of the scale."""
    sigma = rng.uniform(*cfg.jitter_px)
    hand = rng.normal(0, sigma * np.sqrt(_SHARED_HAND), size=2)
    finger = rng.normal(0, sigma * np.sqrt(_SHARED_FINGER), size=(6, 2))
    own = rng.normal(0, sigma * np.sqrt(_OWN), size=px.shape)
    out = px + hand + finger[_FINGER_OF] + own
    if rng.random() >= cfg.outlier_rate:
        return out, False
    if rng.random() < 0.6:  # one finger drifts, more at its tip
        drifting = int(rng.integers(0, 5))
        joints = np.arange(1, 5) + 4 * drifting
        size = np.linalg.norm(px[9] - px[0])
        shift = rng.normal(size=2)
        shift *= rng.uniform(0.1, 0.3) * size / np.linalg.norm(shift)
        out[joints] += np.linspace(0.25, 1.0, 4)[:, None] * shift
    else:  # the whole hand is estimated a little too big or small and turned
        s = rng.uniform(0.88, 1.12)
        a = np.deg2rad(rng.normal(0, 4))
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        out = out[0] + s * (out - out[0]) @ rot.T
    return out, True


# --------------------------------------------------------------------------- frames


def simulate_frame(
    scene: SimulatedScene,
    frame: int,
    rng: np.random.Generator,
    cfg: SimConfig,
    shapes: HandShapes | None = None,
    shape_pool: str = "train",
) -> Sample:
    """One frame of ``scene``: hands, what the detector reports, and the hard-case tags."""
    return simulate_frame_in_3d(scene, frame, rng, cfg, shapes, shape_pool)[0]


@dataclass(frozen=True)
class FrameTruth:
    """What a frame is in 3D, beside what it reports: each hand's world landmarks (21, 3), in the
    sample's order, and for each of the sample's objects the scene object it shows (None: a
    false detection)."""

    hands: tuple[Array, ...]
    objects: tuple[int | None, ...]


def simulate_frame_in_3d(
    scene: SimulatedScene,
    frame: int,
    rng: np.random.Generator,
    cfg: SimConfig,
    shapes: HandShapes | None = None,
    shape_pool: str = "train",
) -> tuple[Sample, FrameTruth]:
    """:func:`simulate_frame`, and the frame's truth in 3D (the same draws: the same sample)."""
    for _ in range(100):
        hands = _frame_hands(scene, rng, cfg)
        if hands is not None:
            break
    else:
        raise RuntimeError(f"scene {scene.scene_id}: no visible hands after 100 tries")
    sample, objects = _observe(scene, frame, hands, rng, cfg, shapes, shape_pool)
    return sample, FrameTruth(tuple(h.world.copy() for h in hands), objects)


def _frame_hands(
    scene: SimulatedScene, rng: np.random.Generator, cfg: SimConfig
) -> list[_Hand] | None:
    person = scene.person
    n = len(scene.objects)
    types = [t for t, _ in FRAME_TYPES if n >= t.count("point")]
    probs = np.array([p for t, p in FRAME_TYPES if n >= t.count("point")])
    roles = types[int(rng.choice(len(types), p=probs / probs.sum()))]
    other = {"Right": "Left", "Left": "Right"}

    if roles.count("point") == 2:
        a, b = (int(i) for i in rng.choice(n, size=2, replace=False))
        # each hand takes the target on its own side: the right hand the one at smaller x
        right, left = (a, b) if scene.objects[a].x <= scene.objects[b].x else (b, a)
        sides_targets: list[tuple[str, int | None]] = [("Right", right), ("Left", left)]
    elif "point" in roles:
        chosen = int(rng.integers(0, n))
        dom = person.dominant_hand
        off_side = np.sign(scene.objects[chosen].x - person.x) == person.side_x(other[dom])
        side = dom if rng.random() < (0.5 if off_side else 0.85) else other[dom]
        sides_targets = [(side, chosen)]
        if "rest" in roles:
            sides_targets.append((other[side], None))
    else:
        first = "Right" if rng.random() < 0.5 else "Left"
        sides_targets = [(first, None)]
        if len(roles) == 2:
            sides_targets.append((other[first], None))

    hands: list[_Hand] = []
    placement: str | None = None
    hard: dict[str, tuple[str, str, bool] | None] = {
        side: _hard_negative_kind(rng, cfg.raised, cfg.index_out, cfg.pinch)
        if rng.random() < cfg.hard_negatives
        else None
        for side, _ in sides_targets
    }
    for side, target in sides_targets:
        hand = None
        for attempt in range(40 if hard[side] is not None and target is None else 10):
            if target is None and attempt == 30:
                hard[side] = None  # no hard negative fits here: a resting hand instead
            if target is not None:
                hand = _pointing_hand(scene, side, target, rng, cfg)
            elif (variant := hard[side]) is not None:
                hand = _hard_negative_hand(scene, side, variant, rng)
            else:
                # two resting hands are often alike: both on the table, or both hanging
                same = placement if (placement and rng.random() < 0.6) else None
                hand = _resting_hand(scene, side, rng, same)
            if hand is not None and _visible(hand, scene):
                break
            hand = None
        if hand is None:
            if target is not None:
                return None  # this target cannot be pointed at visibly: draw the frame again
            continue
        placement = hand.placement
        hands.append(hand)
    return hands or None


def _observe(
    scene: SimulatedScene,
    frame: int,
    hands: list[_Hand],
    rng: np.random.Generator,
    cfg: SimConfig,
    shapes: HandShapes | None,
    shape_pool: str,
) -> tuple[Sample, tuple[int | None, ...]]:
    cam = scene.camera
    targets = {h.target for h in hands if h.target is not None}

    # --- hands as MediaPipe reports them
    records: list[HandRecord] = []
    for h in hands:
        px = h.pixels
        shape = "sim"
        families = REAL_SHAPE_FAMILIES[cfg.shape_sources].get(h.kind)
        if shapes is not None and families and rng.random() < cfg.real_shapes:
            pointing = h.target is not None
            row_id, row = shapes.draw(families, shape_pool, rng, cfg.recorders(),
                                      clean=cfg.shape_sources != "kinivi")  # fmt: skip
            placed: Array | None = place_shape(row, px, pointing)
            if placed is not None and h.decoy is not None:  # its own finger aimed again
                placed = _aim_at(placed, _box_centre(cam, scene.objects[h.decoy]))
            if placed is not None and cam.inside(placed, margin=1.0).all():
                px, shape = placed, f"real:{row_id}"
        if shape == "sim" and h.decoy is not None:  # undo the fisheye's bend of the aimed line
            aimed = _aim_at(px, _box_centre(cam, scene.objects[h.decoy]))
            if aimed is not None and cam.inside(aimed, margin=1.0).all():
                px = aimed
        noisy, outlier = _mediapipe_noise(px, rng, cfg)
        noisy = np.clip(noisy, 0.0, [cam.width - 1e-3, cam.height - 1e-3])
        tags = ["outlier"] if outlier else []
        if shape != "sim":
            tags.append("real_shape")
        if h.placement in HARD_PLACEMENTS:
            tags.append("hard_negative")
        records.append(
            HandRecord(
                handedness=h.side,
                landmarks=noisy,
                target=h.target,
                kind=h.kind,
                placement=h.placement,
                shape=shape,
                tags=tags,
            )
        )

    # --- objects as the detector reports them
    detected: list[tuple[ObjectRecord, int | None]] = []
    # a hand hides an object whose centre is inside the hand's box and farther from the camera
    hand_boxes = [
        (r.landmarks.min(0) - 5, r.landmarks.max(0) + 5, cam.to_camera(h.world)[:, 2].mean())
        for r, h in zip(records, hands, strict=True)
    ]
    for i, obj in enumerate(scene.objects):
        corners, _ = cam.project(obj.corners())
        lo, hi = corners.min(0), corners.max(0)
        centre = (lo + hi) / 2
        if i not in targets:
            depth = cam.to_camera(obj.aim_point())[2]
            hidden = any(
                (centre >= b_lo).all() and (centre <= b_hi).all() and depth > b_depth
                for b_lo, b_hi, b_depth in hand_boxes
            )
            if rng.random() < (cfg.occluded_miss_rate if hidden else cfg.miss_rate):
                continue
        detected.append((_detection(obj.label, lo, hi, rng, cfg, cam), i))
    if not detected:  # the detector found nothing: keep one, so a frame has 1 to 12 objects
        i = int(rng.integers(len(scene.objects)))
        corners, _ = cam.project(scene.objects[i].corners())
        detected.append(
            (_detection(scene.objects[i].label, corners.min(0), corners.max(0), rng, cfg, cam), i)
        )
    if len(detected) < MAX_OBJECTS and rng.random() < cfg.spurious_rate:
        detected.append((_spurious(scene, rng, cfg), None))

    order = rng.permutation(len(detected))
    objects = [detected[k][0] for k in order]
    scene_to_frame = {detected[k][1]: j for j, k in enumerate(order) if detected[k][1] is not None}
    for r in records:
        if r.target is not None:
            r.target = scene_to_frame[r.target]

    shown = tuple(detected[k][1] for k in order)
    sample = Sample(
        id=f"s{scene.scene_id:03d}-f{frame:03d}",
        scene=scene.scene_id,
        frame=frame,
        width=cam.width,
        height=cam.height,
        objects=objects,
        hands=records,
    )
    return tag_sample(sample), shown


# The real shapes' families (model_export/recorders.py) a simulated hand kind may take, for each
# ``SimConfig.shape_sources``; the kinds with no real counterpart keep the simulated configuration.
# "kinivi" is generator 3's table (kinivi's Open, Close, Pointer and OK), which draws what it drew.
REAL_SHAPE_FAMILIES: dict[str, dict[str, tuple[str, ...]]] = {
    "kinivi": {"point": ("point",), "fist": ("fist",), "half": ("fist",), "flat": ("palm",),
               "open": ("palm",), "relaxed": ("palm", "fist", "ok"), "ok": ("ok",)},
    "all": {"point": ("point",), "fist": ("fist",), "half": ("fist", "half_open"),
            "flat": ("palm",), "open": ("palm", "four"), "ok": ("ok",), "thumbs_up": ("thumb",),
            "relaxed": ("palm", "fist", "ok", "half_open", "thumb", "other", "middle"),
            "peace": ("v",), "horns": ("horns",), "three": ("three",)},
}  # fmt: skip
HARD_PLACEMENTS = ("air", "reach", "pregrasp", "hold", "raised")
MAX_AIM_TURN_DEG = 60.0


def _box_centre(cam: Camera, obj: SimulatedObject) -> Array:
    corners, _ = cam.project(obj.corners())
    out: Array = (corners.min(0) + corners.max(0)) / 2
    return out


def _aim_at(px: Array, point: Array) -> Array | None:
    """The hand (21, 2) turned about its wrist in the image so that its DIP -> TIP line passes
    through ``point`` beyond the tip; None when that takes more than MAX_AIM_TURN_DEG (a real
    shape whose finger lies otherwise than the simulated one's)."""
    wrist, tip = px[0], px[INDEX_TIP]
    d = tip - px[7]
    if np.linalg.norm(d) < 1e-6:
        return None
    d = d / np.linalg.norm(d)
    r = float(np.linalg.norm(point - wrist))
    # points tip + s·d (s > 0) at the target's distance r from the wrist
    b = float(d @ (tip - wrist))
    disc = b * b - (float((tip - wrist) @ (tip - wrist)) - r * r)
    if disc < 0:
        return None
    best: float | None = None
    for s in (-b + np.sqrt(disc), -b - np.sqrt(disc)):
        if s <= 0:
            continue
        q = tip + s * d - wrist
        c = point - wrist
        turn = float(np.arctan2(q[0] * c[1] - q[1] * c[0], q @ c))
        if best is None or abs(turn) < abs(best):
            best = turn
    if best is None or abs(np.degrees(best)) > MAX_AIM_TURN_DEG:
        return None
    rot = np.array([[np.cos(best), -np.sin(best)], [np.sin(best), np.cos(best)]])
    out: Array = (px - wrist) @ rot.T + wrist
    return out


def _detection(
    label: str, lo: Array, hi: Array, rng: np.random.Generator, cfg: SimConfig, cam: Camera
) -> ObjectRecord:
    size = hi - lo
    box = np.concatenate([lo, hi]) + rng.normal(0, cfg.centroid_noise, 4) * np.tile(size, 2)
    box[[0, 2]] = np.clip(box[[0, 2]], 0, cam.width)
    box[[1, 3]] = np.clip(box[[1, 3]], 0, cam.height)
    x0, x1 = sorted(box[[0, 2]])
    y0, y1 = sorted(box[[1, 3]])
    return ObjectRecord(label=label, centroid=((x0 + x1) / 2, (y0 + y1) / 2), box=(x0, y0, x1, y1))


def _spurious(scene: SimulatedScene, rng: np.random.Generator, cfg: SimConfig) -> ObjectRecord:
    """A false detection: a patch of the table or of the person's clothes taken for an object."""
    cam = scene.camera
    for _ in range(100):
        if rng.random() < 0.7:
            p = np.array([rng.uniform(-0.5, 0.5), rng.uniform(0.1, scene.table.depth), 0.02])
        else:
            p = scene.person.torso() + np.array([rng.uniform(-0.2, 0.2), 0, rng.uniform(-0.3, 0.1)])
        (px,), (front,) = cam.project(p[None])
        if front and cam.inside(px, margin=20):
            break
    half = rng.uniform(0.015, 0.05) * min(cam.width, cam.height)
    label = CATALOGUE[int(rng.integers(len(CATALOGUE)))][0]
    det = _detection(label, px - half, px + half, rng, cfg, cam)
    return replace(det, spurious=True)


# --------------------------------------------------------------------------- tags


def hand_tags(
    landmarks: Array, centroids: Array, target: int | None, cone_deg: float = ALIGNED_DEG
) -> list[str]:
    """Hard-case tags of one hand, from what the model sees (pixels).

    ``pointing`` or ``resting``; for pointing hands ``aligned`` when another object's centroid lies
    within ``cone_deg`` of the pointing line (fingertip -> target centroid), ``aligned_front`` when
    it lies before the target along that line (between the hand and the target) and
    ``aligned_behind`` when beyond it; for resting hands ``finger_on_object`` when an object's
    centroid lies within ``cone_deg`` of the finger vector (the feature's DIP -> TIP angle θ), so
    that a rule reading θ would call the hand pointing.
    """
    if target is None:
        tags = ["resting"]
        if len(centroids) and np.degrees(relation_angles(landmarks, centroids).min()) <= cone_deg:
            tags.append("finger_on_object")
        return tags
    tags = ["pointing"]
    tip = landmarks[INDEX_TIP]
    to_target = centroids[target] - tip
    dist_target = float(np.linalg.norm(to_target))
    for j, c in enumerate(centroids):
        if j == target:
            continue
        v = c - tip
        dist = float(np.linalg.norm(v))
        if dist < 1e-9 or dist_target < 1e-9:
            continue
        cos = float(v @ to_target) / (dist * dist_target)
        if np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) <= cone_deg:
            tags.append("aligned_front" if dist < dist_target else "aligned_behind")
    if len(tags) > 1:
        tags = ["pointing", "aligned", *sorted(set(tags[1:]))]
    return tags


def tag_sample(sample: Sample) -> Sample:
    """Fill in the frame's and each hand's tags (keeping tags the simulator set, e.g. outlier)."""
    centroids = sample.centroids()
    n = len(sample.objects)
    frame_tags = []
    if n == 1:
        frame_tags.append("one_object")
    if n >= MANY_OBJECTS:
        frame_tags.append("many_objects")
    if len(sample.hands) == 2:
        frame_tags.append("two_hands")
    if sum(h.pointing for h in sample.hands) == 2:
        frame_tags.append("bimanual")
    if any(o.spurious for o in sample.objects):
        frame_tags.append("spurious_object")
    for h in sample.hands:
        own = [t for t in h.tags if t in ("outlier", "real_shape", "hard_negative")]
        h.tags = [*hand_tags(h.landmarks, centroids, h.target), *own, *frame_tags]
    sample.tags = frame_tags
    return sample


# --------------------------------------------------------------------------- datasets


def generate(
    cfg: SimConfig, shapes: HandShapes | None = None, *, only: Iterable[int] | None = None
) -> tuple[list[SimulatedScene], list[Sample], Split]:
    """The whole dataset: ``cfg.n_scenes`` scenes of ``cfg.frames_per_scene`` frames and the split,
    then ``cfg.extra_train_scenes`` more (ids after the protocol's) for training only.

    Every scene draws from its own random stream (seeded by the config's seed and its id), so a
    scene does not change when others are added, and ``only`` (scene ids) simulates just those,
    exactly as they are in the whole. Test scenes take real hand shapes from the test pool only.
    """
    split = make_split(range(cfg.n_scenes), n_test=cfg.n_test, n_folds=cfg.n_folds, seed=cfg.seed)
    extra = tuple(range(cfg.n_scenes, cfg.n_scenes + cfg.extra_train_scenes))
    split = replace(split, extra_train=extra)
    test = set(split.test)
    scenes, samples = [], []
    wanted = None if only is None else set(only)
    for sid in range(cfg.n_scenes + cfg.extra_train_scenes):
        if wanted is not None and sid not in wanted:
            continue
        rng = np.random.default_rng([cfg.seed, seed_version(cfg), sid])
        scene = sample_scene(sid, rng, cfg)
        scenes.append(scene)
        pool = "test" if sid in test else "train"
        for f in range(cfg.frames_per_scene):
            samples.append(simulate_frame(scene, f, rng, cfg, shapes, pool))
    return scenes, samples, split

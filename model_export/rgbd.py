"""Simulated RGB-D frames: the simulator's scenes (``model_export/synth.py``) seen by a depth
camera, with what is true in 3D beside what a client would send.

A frame is the simulator's frame (its hands' pixels with MediaPipe's noise, the detector's boxes)
through a pinhole camera (the scene's, its fisheye set to 0 and its field of view a depth
camera's, 65–90° diagonal), moved back along its axis so that the hands are 0.5–2.5 m away; its
depth rendered and given a depth camera's faults (``model_export/depth_sim.py``); and each hand's
metric shape as MediaPipe's landmark model reports it (its "world landmarks"), simulated: the
true shape seen along the ray through the hand's centre (the model sees a crop, not the camera),
scaled by a per-hand error (σ ``shape_scale``), turned by a per-hand error (σ
``shape_turn_deg``) and with a per-landmark error (σ ``shape_noise_m``). The truth: each hand's
landmarks in the camera frame, a pointing hand's finger ray (index MCP → tip) and where it meets
the table, and each object's centre. The simulator's world (table top z = 0, x right, y away from
the robot, z up) stands for the robot's base frame.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from app.depth.hand import view_rotation
from model_export.camera import Camera
from model_export.dataset import Sample
from model_export.depth_sim import (
    HAND0,
    NO_FAULTS,
    OBJECT0,
    Box,
    Capsule,
    FaultConfig,
    arm_capsules,
    hand_capsules,
    render,
    with_faults,
)
from model_export.synth import SimConfig, SimulatedScene, sample_scene, simulate_frame_in_3d

Array = npt.NDArray[np.float64]
SIZES = ((640, 480), (1280, 720))
INDEX_BONES = ((5, 6), (6, 7), (7, 8))


@dataclass(frozen=True)
class RgbdConfig:
    n_scenes: int = 40
    frames_per_scene: int = 5
    # scenes 7000 on: none of the simulator's datasets draws them (their scenes count from 0)
    first_scene: int = 7000
    seed: int = 37
    fov_deg: tuple[float, float] = (65.0, 90.0)
    pull_back: tuple[float, float] = (1.0, 2.4)  # the camera moved back along its axis, ×
    shape_noise_m: float = 0.006
    shape_scale: float = 0.08
    shape_turn_deg: float = 6.0
    faults: FaultConfig = field(default_factory=FaultConfig)


@dataclass
class RgbdFrame:
    sample: Sample
    scene: SimulatedScene
    depth: npt.NDArray[np.float32]  # with faults, metres (0: no reading)
    clean: npt.NDArray[np.float32]  # without
    intrinsics: tuple[float, float, float, float]  # fx, fy, cx, cy
    to_robot: Array  # (4, 4) camera -> the simulator's world
    hands: list[Array]  # each hand's true landmarks, camera frame (21, 3)
    shapes: list[Array]  # each hand's metric shape as the landmark model would give it (21, 3)
    rays: list[tuple[Array, Array] | None]  # a pointing hand's true finger ray (origin, unit)
    places: list[Array | None]  # where that ray meets the table top, camera frame
    objects: list[Array | None]  # each of the sample's objects' true centre, camera frame
    viewpoint: str  # "across" the table from the person, or "beside" it
    finger_dropout: list[int]  # hands whose index finger gives no reading


def frames(cfg: RgbdConfig = RgbdConfig(), faults: bool = True) -> Iterator[RgbdFrame]:
    """The evaluation's frames, the same for the same config (``faults=False``: the same
    frames without the depth camera's faults)."""
    sim = SimConfig()
    for k in range(cfg.n_scenes):
        sid = cfg.first_scene + k
        rng = np.random.default_rng([cfg.seed, sid])
        scene = _depth_camera(sample_scene(sid, rng, sim), rng, cfg)
        for f in range(cfg.frames_per_scene):
            frame_rng = np.random.default_rng([cfg.seed, sid, f])
            yield _frame(scene, f, frame_rng, sim, cfg, faults)


def _depth_camera(scene: SimulatedScene, rng: np.random.Generator,
                  cfg: RgbdConfig) -> SimulatedScene:  # fmt: skip
    """The scene's camera as a depth camera's colour stream: a pinhole of a sampled field of view
    and size, moved back along its axis, still seeing the table's middle and the person."""
    cam = scene.camera
    forward = cam.rotation[2]
    checks = np.array([[0, 0.15, 0], [0, scene.table.depth * 0.85, 0], scene.person.waist()])
    for _ in range(100):
        w, h = SIZES[int(rng.integers(len(SIZES)))]
        fov = np.deg2rad(rng.uniform(*cfg.fov_deg))
        focal = float(np.hypot(w, h) / 2 / np.tan(fov / 2))
        back = rng.uniform(*cfg.pull_back)
        reach = float(np.linalg.norm(scene.person.torso() - cam.position))
        position = cam.position - (back - 1.0) * reach * forward
        new = replace(cam, width=w, height=h, focal=focal, cx=w / 2 + rng.normal(0, 3),
                      cy=h / 2 + rng.normal(0, 3), fisheye=0.0, position=position)  # fmt: skip
        px, front = new.project(checks)
        if front.all() and new.inside(px, margin=0.03 * min(w, h)).all():
            return replace(scene, camera=new)
    return replace(scene, camera=replace(cam, fisheye=0.0))


def _frame(scene: SimulatedScene, index: int, rng: np.random.Generator, sim: SimConfig,
           cfg: RgbdConfig, faults: bool) -> RgbdFrame:  # fmt: skip
    cam = scene.camera
    sample, truth = simulate_frame_in_3d(scene, index, rng, sim)
    boxes = [Box(o.x, o.y, o.yaw, o.size, OBJECT0 + i) for i, o in enumerate(scene.objects)]
    capsules: list[Capsule] = []
    person = scene.person
    head = person.eye(0.0) + np.array([0.0, 0.06, 0.05])
    capsules.append(Capsule(head, head, 0.1, 3))
    capsules.append(Capsule(person.torso() + [0, 0, 0.12], person.waist(), 0.16, 3))
    for j, (rec, world) in enumerate(zip(sample.hands, truth.hands, strict=True)):
        capsules += arm_capsules(person.shoulder(rec.handedness, 0.0), world[0],
                                 person.upper_arm, person.forearm)  # fmt: skip
        capsules += hand_capsules(world, HAND0 + j)
    table = (scene.table.half_width, scene.table.depth, scene.table.height)
    clean, label = render(cam, table, boxes, capsules)
    fingers = []
    for j, world in enumerate(truth.hands):
        own = [c for c in hand_capsules(world, HAND0 + j) if c.bone in INDEX_BONES]
        alone, _ = render(cam, (0.0, 0.0, 1e3), [], own)
        fingers.append((alone > 0) & (np.abs(alone - clean) < 1e-4))
    fault_cfg = cfg.faults if faults else NO_FAULTS
    depth, done = with_faults(clean, label, cam.focal, rng, fault_cfg, fingers)
    to_cam = cam.rotation
    hands = [cam.to_camera(w) for w in truth.hands]
    shapes = [_metric_shape(h, cam, rng, cfg) for h in hands]
    rays: list[tuple[Array, Array] | None] = []
    places: list[Array | None] = []
    for rec, world in zip(sample.hands, truth.hands, strict=True):
        if rec.target is None:
            rays.append(None)
            places.append(None)
            continue
        d_w = (world[8] - world[5]) / np.linalg.norm(world[8] - world[5])
        rays.append((cam.to_camera(world[8]), d_w @ to_cam.T))
        places.append(cam.to_camera(world[8] - world[8, 2] / d_w[2] * d_w) if d_w[2] < 0 else None)
    objects: list[Array | None] = [
        None if i is None else cam.to_camera(scene.objects[i].aim_point()) for i in truth.objects
    ]
    to_robot = np.eye(4)
    to_robot[:3, :3], to_robot[:3, 3] = to_cam.T, cam.position
    return RgbdFrame(
        sample=sample,
        scene=scene,
        depth=depth,
        clean=clean,
        intrinsics=(cam.focal, cam.focal, cam.cx, cam.cy),
        to_robot=to_robot,
        hands=hands,
        shapes=shapes,
        rays=rays,
        places=places,
        objects=objects,
        viewpoint="beside" if abs(cam.position[0]) > scene.table.half_width else "across",
        finger_dropout=list(done["finger_dropout"]),  # type: ignore[call-overload]
    )


def _metric_shape(hand: Array, cam: Camera, rng: np.random.Generator, cfg: RgbdConfig) -> Array:
    """The hand's shape (camera frame, 21 × 3) as the landmark model reports it (module
    docstring): centred, in the frame of the ray through its centre, with the model's errors."""
    centre = hand.mean(axis=0)
    local = (hand - centre) @ view_rotation(centre)  # into the view ray's frame
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(rng.normal(0, cfg.shape_turn_deg))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    turn = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    scale = max(0.5, rng.normal(1.0, cfg.shape_scale))
    noisy = scale * local @ turn.T + rng.normal(0, cfg.shape_noise_m, local.shape)
    return np.asarray(noisy, dtype=np.float64)


def as_request(fr: RgbdFrame) -> tuple[dict[str, Any], bytes, dict[str, Any]]:
    """A frame as a client with a depth camera sends it: ``POST /predict``'s keypoints JSON (its
    hands' pixels and world landmarks, the objects' boxes, the camera with its transform to the
    robot), the depth as a 16-bit PNG in millimetres; and what is true, in the robot's frame."""
    import cv2

    fx, fy, cx, cy = fr.intrinsics
    s = fr.sample
    hands = [
        {
            "landmarks": np.round(h.landmarks, 2).tolist(),
            "handedness": h.handedness,
            "world_landmarks": np.round(shape, 5).tolist(),
        }
        for h, shape in zip(s.hands, fr.shapes, strict=True)
    ]
    objects = [{"label": o.label, "box": [round(float(v), 2) for v in o.box]} for o in s.objects]
    camera = {"fx": fx, "fy": fy, "cx": cx, "cy": cy}
    request = {
        "image": {"width": s.width, "height": s.height},
        "hands": hands,
        "objects": objects,
        "camera": {
            **{k: round(v, 3) for k, v in camera.items()},
            "to_robot": np.round(fr.to_robot, 6).tolist(),
        },
    }
    mm = np.clip(np.round(fr.depth * 1000.0), 0, 65535).astype(np.uint16)
    ok, png = cv2.imencode(".png", mm)
    if not ok:
        raise RuntimeError("OpenCV could not encode the depth PNG")
    rot, t = fr.to_robot[:3, :3], fr.to_robot[:3, 3]

    def robot(p: Array | None) -> list[float] | None:
        return None if p is None else np.round(rot @ p + t, 4).tolist()

    truth = {
        "frame": "robot",
        "hands": [
            {
                "target": h.target,
                "ray": None
                if r is None
                else {"origin": robot(r[0]), "direction": np.round(rot @ r[1], 5).tolist()},
                "pointed_place": robot(p),
            }
            for h, r, p in zip(s.hands, fr.rays, fr.places, strict=True)
        ],
        "objects": [robot(o) for o in fr.objects],
        "viewpoint": fr.viewpoint,
    }
    return request, bytes(png), truth


def frame_of(scene: int, index: int, faults: bool = True) -> RgbdFrame:
    """One frame of the evaluation's (``frames``): scene ``scene``'s ``index``-th."""
    cfg = RgbdConfig(n_scenes=1, frames_per_scene=index + 1, first_scene=scene)
    for i, fr in enumerate(frames(cfg, faults)):
        if i == index:
            return fr
    raise ValueError(f"scene {scene} has no frame {index}")

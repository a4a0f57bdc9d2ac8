"""Depth images of the simulator's scenes, and the faults of a real depth camera.

:func:`render` casts one ray a pixel through a pinhole camera (the scene's, its fisheye set to 0:
a depth camera's colour stream is close to a pinhole) against the scene in 3D: the table top and
the floor, each object as its box, the person as capsules (head, torso, arms) and each hand as a
capsule a bone with the palm filled in. Each pixel holds z in the camera frame (metres) of the
nearest surface, 0 where the ray meets nothing within range, and which surface it is.

:func:`with_faults` then does to it what a structured-light or stereo camera does
(``FaultConfig``): noise of 1 σ = 1.5 mm at 1 m growing with z² (a part of it correlated over a
few pixels, as block matching makes it), flying pixels at depth edges (values between the near and
the far side), holes along edges, the missing band beside an occluding edge on the side away from
the second imager (its width the disparity difference: f · baseline · (1/z_near − 1/z_far)),
surfaces that give no reading (dark or shiny objects lose most of theirs), readings beyond the
range dropped, and the millimetre steps of a 16-bit PNG.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from model_export.camera import Camera

Array = npt.NDArray[np.float64]

# surface ids of the label image
NOTHING, TABLE, FLOOR, PERSON = 0, 1, 2, 3
OBJECT0 = 10  # object i is OBJECT0 + i
HAND0 = 100  # hand j is HAND0 + j

FINGERS = ((1, 2, 3, 4), (5, 6, 7, 8), (9, 10, 11, 12), (13, 14, 15, 16), (17, 18, 19, 20))
FINGER_RADIUS = (0.0100, 0.0085, 0.0090, 0.0085, 0.0075)  # thumb .. little, for a 9 cm palm
PALM_CAPSULES = ((0, 5, 0.013), (0, 9, 0.014), (0, 13, 0.014), (0, 17, 0.013), (5, 9, 0.011),
                 (9, 13, 0.011), (13, 17, 0.011), (1, 5, 0.011), (0, 1, 0.013))  # fmt: skip


@dataclass(frozen=True)
class Capsule:
    a: Array
    b: Array
    radius: float
    surface: int
    bone: tuple[int, int] = (-1, -1)  # a hand's: the landmarks it joins


@dataclass(frozen=True)
class Box:
    """An object's box: its footprint's centre on the table, yaw, and size (width, depth,
    height)."""

    x: float
    y: float
    yaw: float
    size: tuple[float, float, float]
    surface: int


def hand_capsules(world: Array, surface: int, palm_m: float = 0.09) -> list[Capsule]:
    """A hand's 21 world landmarks as capsules: a bone each, the palm filled in."""
    scale = float(np.linalg.norm(world[9] - world[0])) / palm_m if palm_m > 0 else 1.0
    out = []
    for chain, r in zip(FINGERS, FINGER_RADIUS, strict=True):
        joints = (0, *chain) if chain[0] != 1 else chain
        for i, j in itertools.pairwise(joints):
            out.append(Capsule(world[i], world[j], r * scale, surface, (i, j)))
    for i, j, r in PALM_CAPSULES:
        out.append(Capsule(world[i], world[j], r * scale, surface, (i, j)))
    return out


def arm_capsules(shoulder: Array, wrist: Array, upper: float, fore: float) -> list[Capsule]:
    """An arm from the shoulder to the wrist, its elbow hanging below the line between them."""
    span = wrist - shoulder
    d = float(np.linalg.norm(span))
    u = span / max(d, 1e-9)
    cos_a = np.clip((upper**2 + d**2 - fore**2) / (2 * upper * max(d, 1e-9)), -1.0, 1.0)
    down = np.array([0.0, 0.0, -1.0]) - u[2] * u
    if np.linalg.norm(down) < 1e-6:
        down = np.array([1.0, 0.0, 0.0]) - u[0] * u
    down /= np.linalg.norm(down)
    elbow = shoulder + upper * (cos_a * u + np.sqrt(1 - cos_a**2) * down)
    return [Capsule(shoulder, elbow, 0.045, PERSON), Capsule(elbow, wrist, 0.035, PERSON)]


def plane_image(
    normal: npt.ArrayLike, offset: float, intrinsics: Sequence[float], width: int, height: int
) -> npt.NDArray[np.float32]:
    """The depth (z, metres) a pinhole of ``intrinsics`` (fx, fy, cx, cy) sees of the plane
    ``normal · X + offset = 0`` (camera frame), 0 where it does not see it."""
    fx, fy, cx, cy = intrinsics
    ys, xs = np.mgrid[0:height, 0:width]
    rays = np.stack([(xs - cx) / fx, (ys - cy) / fy, np.ones((height, width))], -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = -offset / (rays @ np.asarray(normal, dtype=np.float64))
    z[(z <= 0) | ~np.isfinite(z)] = 0
    return z.astype(np.float32)


def table_image(
    intrinsics: Sequence[float], to_robot: npt.ArrayLike, width: int, height: int
) -> npt.NDArray[np.float32]:
    """The depth of the robot's z = 0 plane (the table top) through a camera ``to_robot`` (4 × 4,
    camera → robot) places, as far as 5 m."""
    m = np.asarray(to_robot, dtype=np.float64)
    z = plane_image(m[2, :3], float(m[2, 3]), intrinsics, width, height)
    return np.where(z < 5, z, 0).astype(np.float32)


def hand_raised(
    depth: npt.NDArray[np.float32], landmarks: npt.ArrayLike, by_m: float, grow_px: int = 4
) -> npt.NDArray[np.float32]:
    """``depth`` with the hand's outline (its landmarks' hull, grown by ``grow_px``) ``by_m``
    nearer the camera: a hand held over the table, for a photo that has no depth of its own."""
    import cv2

    mask = np.zeros(depth.shape, np.uint8)
    hull = cv2.convexHull(np.asarray(landmarks, dtype=np.float64).astype(np.int32))
    cv2.fillConvexPoly(mask, hull, (1,))
    grown = cv2.dilate(mask, np.ones((2 * grow_px + 1, 2 * grow_px + 1), np.uint8))
    return np.where((grown > 0) & (depth > 0), depth - by_m, depth).astype(np.float32)


def _pixel_rays(cam: Camera) -> tuple[Array, Array]:
    """Each pixel's ray in the world, scaled so that its camera-frame z is 1 (H, W, 3), and the
    camera-frame rays (H, W, 3)."""
    if cam.fisheye != 0:
        raise ValueError("depth is rendered through a pinhole: set the camera's fisheye to 0")
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    rays_cam = np.stack([(u - cam.cx) / cam.focal, (v - cam.cy) / cam.focal, np.ones(u.shape)], -1)
    return rays_cam @ cam.rotation, rays_cam


def render(
    cam: Camera,
    table: tuple[float, float, float],
    boxes: Sequence[Box],
    capsules: Sequence[Capsule],
    max_range_m: float = 12.0,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int16]]:
    """The clean depth (H, W) float32, camera-frame z in metres (0: nothing within range), and
    the surface each pixel shows (H, W). ``table``: its half width, depth and height above the
    floor (the top is z = 0 between x = ±half width and y = 0 .. depth, the floor below it)."""
    world, _ = _pixel_rays(cam)
    h, w = cam.height, cam.width
    z = np.full((h, w), np.inf)
    label = np.zeros((h, w), np.int16)
    c = cam.position
    dz = world[..., 2]
    half, depth, height = table
    with np.errstate(divide="ignore", invalid="ignore"):
        for level, surface in ((0.0, TABLE), (-height, FLOOR)):
            s = (level - c[2]) / dz
            hit = np.isfinite(s) & (s > 0)
            if surface == TABLE:
                x = c[0] + s * world[..., 0]
                y = c[1] + s * world[..., 1]
                hit &= (np.abs(x) <= half) & (y >= 0) & (y <= depth)
            nearer = hit & (s < z)
            z[nearer], label[nearer] = s[nearer], surface
    for box in boxes:
        _box(cam, world, box, z, label)
    for cap in capsules:
        _capsule(cam, world, cap, z, label)
    z[~np.isfinite(z) | (z > max_range_m)] = 0
    label[z == 0] = NOTHING
    return z.astype(np.float32), label


def _bounds(cam: Camera, points: Array, grow_m: float) -> tuple[int, int, int, int] | None:
    """The pixel rectangle (x0, y0, x1, y1) that holds ``points`` grown by ``grow_m``; None when
    it lies off the image, the whole image when a point is behind the camera."""
    pc = cam.to_camera(points)
    if (pc[:, 2] < 0.05).any():
        return 0, 0, cam.width, cam.height
    u = cam.cx + cam.focal * pc[:, 0] / pc[:, 2]
    v = cam.cy + cam.focal * pc[:, 1] / pc[:, 2]
    g = cam.focal * grow_m / pc[:, 2].min() + 2
    x0, x1 = int(max(0, np.floor(u.min() - g))), int(min(cam.width, np.ceil(u.max() + g)))
    y0, y1 = int(max(0, np.floor(v.min() - g))), int(min(cam.height, np.ceil(v.max() + g)))
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, y0, x1, y1


def _box(cam: Camera, world: Array, box: Box, z: Array, label: npt.NDArray[np.int16]) -> None:
    w, d, hgt = box.size
    cs, sn = np.cos(box.yaw), np.sin(box.yaw)
    corners = np.array([[box.x + cs * dx - sn * dy, box.y + sn * dx + cs * dy, dz]
                        for dx in (-w / 2, w / 2) for dy in (-d / 2, d / 2)
                        for dz in (0, hgt)])  # fmt: skip
    rect = _bounds(cam, corners, 0.0)
    if rect is None:
        return
    x0, y0, x1, y1 = rect
    r = world[y0:y1, x0:x1]
    o = cam.position - np.array([box.x, box.y, 0.0])
    rot = np.array([[cs, sn, 0], [-sn, cs, 0], [0, 0, 1]])  # world -> the box's frame
    ol, rl = rot @ o, r @ rot.T
    lo, hi = np.array([-w / 2, -d / 2, 0.0]), np.array([w / 2, d / 2, hgt])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - ol) / rl, (hi - ol) / rl
    tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
    hit = (tmax >= np.maximum(tmin, 0)) & (tmin > 0)
    sub_z, sub_l = z[y0:y1, x0:x1], label[y0:y1, x0:x1]
    nearer = hit & (tmin < sub_z)
    sub_z[nearer], sub_l[nearer] = tmin[nearer], box.surface


def _capsule(
    cam: Camera, world: Array, cap: Capsule, z: Array, label: npt.NDArray[np.int16]
) -> None:
    rect = _bounds(cam, np.stack([cap.a, cap.b]), cap.radius)
    if rect is None:
        return
    x0, y0, x1, y1 = rect
    rs = world[y0:y1, x0:x1]
    norm = np.linalg.norm(rs, axis=-1)
    rd = rs / norm[..., None]
    o = cam.position
    ba, oa = cap.b - cap.a, o - cap.a
    baba, baoa, oaoa = float(ba @ ba), float(ba @ oa), float(oa @ oa)
    bard, rdoa = rd @ ba, rd @ oa
    r2 = cap.radius**2
    t = np.full(rd.shape[:2], np.inf)
    if baba > 1e-12:  # the cylinder's side
        a = baba - bard * bard
        b = baba * rdoa - baoa * bard
        c = baba * oaoa - baoa * baoa - r2 * baba
        disc = b * b - a * c
        with np.errstate(divide="ignore", invalid="ignore"):
            side = (-b - np.sqrt(np.maximum(disc, 0))) / a
        y = baoa + side * bard
        ok = (disc >= 0) & (a > 1e-12) & (y > 0) & (y < baba) & (side > 0)
        t = np.where(ok, side, t)
    for centre in (cap.a, cap.b):  # the two ends
        oc = o - centre
        b = rd @ oc
        c = float(oc @ oc) - r2
        disc = b * b - c
        cap_t = -b - np.sqrt(np.maximum(disc, 0))
        ok = (disc >= 0) & (cap_t > 0)
        t = np.where(ok & (cap_t < t), cap_t, t)
    s = t / norm  # along the ray to camera-frame z
    sub_z, sub_l = z[y0:y1, x0:x1], label[y0:y1, x0:x1]
    nearer = np.isfinite(s) & (s < sub_z)
    sub_z[nearer], sub_l[nearer] = s[nearer], cap.surface


@dataclass(frozen=True)
class FaultConfig:
    """What :func:`with_faults` does, and how much."""

    noise_at_1m: float = 0.0015  # 1 σ, metres, growing with z²
    correlated: float = 0.5  # the share of the noise's variance correlated over a few pixels
    flying: float = 0.6  # the chance a pixel at a depth edge takes a value between its sides
    edge_holes: float = 0.4  # the chance a pixel at a depth edge gives no reading
    baseline_m: float = 0.05  # the stereo baseline: the occlusion band's width
    dark_objects: float = 0.25  # the share of objects dark or shiny: most of their readings lost
    dark_loss: tuple[float, float] = (0.5, 0.95)
    speckle_holes: float = 0.01  # scattered pixels with no reading
    max_range_m: float = 4.0
    finger_dropout: float = 0.1  # the chance a hand's index finger gives no reading at all


NO_FAULTS = FaultConfig(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, (0.0, 0.0), 0.0, 12.0, 0.0)


def with_faults(
    clean: npt.NDArray[np.float32],
    label: npt.NDArray[np.int16],
    focal: float,
    rng: np.random.Generator,
    cfg: FaultConfig = FaultConfig(),
    index_fingers: Sequence[npt.NDArray[np.bool_]] = (),
) -> tuple[npt.NDArray[np.float32], dict[str, object]]:
    """``clean`` with a real depth camera's faults (module docstring), in millimetre steps; and
    what was done (which hands lost their index finger's readings). ``index_fingers``: for each
    hand, the pixels its index finger covers (its dropout takes them)."""
    import cv2

    z = clean.astype(np.float64).copy()
    valid = z > 0
    h, w = z.shape
    sigma = cfg.noise_at_1m * z * z
    if cfg.noise_at_1m > 0:
        white = rng.normal(size=(h, w))
        smooth = np.asarray(cv2.GaussianBlur(rng.normal(size=(h, w)), (0, 0), 2.0), np.float64)
        smooth = smooth / max(float(smooth.std()), 1e-9)
        noise = np.sqrt(1 - cfg.correlated) * white + np.sqrt(cfg.correlated) * smooth
        z = np.where(valid, z + sigma * noise, 0)
    # depth edges: a pixel whose right or lower neighbour differs by over 3 cm
    edge = np.zeros((h, w), bool)
    jump = 0.03
    dx = np.abs(np.diff(clean, axis=1)) > jump
    dy = np.abs(np.diff(clean, axis=0)) > jump
    edge[:, :-1] |= dx
    edge[:, 1:] |= dx
    edge[:-1] |= dy
    edge[1:] |= dy
    edge &= valid
    if cfg.flying > 0:
        near = cv2.erode(np.where(valid, clean, 99).astype(np.float32), np.ones((3, 3)))
        far = cv2.dilate(clean, np.ones((3, 3)))
        mix = rng.uniform(0.1, 0.9, (h, w))
        fly = edge & (rng.random((h, w)) < cfg.flying)
        z = np.where(fly, near + mix * (far - near), z)
    holes = edge & (rng.random((h, w)) < cfg.edge_holes)
    if cfg.baseline_m > 0:
        holes |= _occlusion_band(clean, focal, cfg.baseline_m)
    for s in np.unique(label):
        if s < OBJECT0 or s >= HAND0 or rng.random() >= cfg.dark_objects:
            continue
        blobs = cv2.GaussianBlur(rng.random((h, w)), (0, 0), 3.0)
        loss = rng.uniform(*cfg.dark_loss)
        threshold = np.quantile(blobs[label == s], 1 - loss)
        holes |= (label == s) & (blobs > threshold)
    holes |= rng.random((h, w)) < cfg.speckle_holes
    dropped = []
    for j, finger in enumerate(index_fingers):
        if cfg.finger_dropout > 0 and rng.random() < cfg.finger_dropout:
            holes |= finger
            dropped.append(j)
    z[holes | (z > cfg.max_range_m) | (z <= 0)] = 0
    z = np.round(z * 1000) / 1000  # a 16-bit PNG's millimetres
    return z.astype(np.float32), {"finger_dropout": dropped}


def _occlusion_band(
    clean: npt.NDArray[np.float32], focal: float, baseline: float
) -> npt.NDArray[np.bool_]:
    """The pixels the second imager (to the right) cannot see: left of each step from far to
    near along a row, as wide as the step's disparity difference."""
    h, w = clean.shape
    out = np.zeros((h, w), bool)
    z = np.where(clean > 0, clean, np.inf).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        disparity = np.where(np.isfinite(z), focal * baseline / z, 0.0)
    step = disparity[:, 1:] - disparity[:, :-1]  # > 0: the right pixel is nearer
    rows, cols = np.nonzero(step > 1.0)
    for r, c in zip(rows, cols, strict=True):
        width = round(step[r, c])
        out[r, max(0, c + 1 - width) : c + 1] = True
    return out

"""The depth geometry (``app/depth/``) on scenes built here in closed form: a tilted table, a
finger above it, a wall; what each step must recover and how each bad input is refused."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from app.depth.camera import Intrinsics, Transform
from app.depth.depthmap import DepthMap
from app.depth.hand import place, view_rotation
from app.depth.ray import LINES, Ray, ray
from app.depth.table import Plane, fit_table, hit, plane_from
from app.errors import InvalidInput

W, H = 640, 480
CAM = Intrinsics.checked(600.0, 600.0, 320.0, 240.0, W, H)


def rotation(axis: str, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def plane_depth(normal: np.ndarray, offset: float) -> np.ndarray:
    """The depth image of the plane normal · X + offset = 0."""
    from model_export.depth_sim import plane_image

    return plane_image(normal, offset, (CAM.fx, CAM.fy, CAM.cx, CAM.cy), W, H)


def png16(a: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", a)
    assert ok
    return bytes(buf)


# --------------------------------------------------------------------------- the camera


@pytest.mark.parametrize(
    ("args", "says"),
    [
        ((600, 600, 700, 240), "principal point"),
        ((600, 600, 320, -1), "principal point"),
        ((0, 600, 320, 240), "focal"),
        ((600, float("nan"), 320, 240), "finite"),
        ((600, 600, 320, 240, (0.1, 0.2, 0.3)), "4 or 5"),
        ((True, 600, 320, 240), "finite"),
    ],
)
def test_intrinsics_that_cannot_be_a_camera_are_refused(args: tuple, says: str) -> None:
    fx, fy, cx, cy, *dist = args
    with pytest.raises(InvalidInput, match=says) as err:
        Intrinsics.checked(fx, fy, cx, cy, W, H, *(dist or [()]))
    assert err.value.code == "invalid_camera"


def test_unproject_inverts_project_with_and_without_distortion() -> None:
    pts = np.array([[0.1, -0.05, 0.8], [-0.3, 0.2, 1.5], [0.0, 0.0, 0.6]])
    for cam in (CAM, Intrinsics.checked(610, 605, 318, 244, W, H, (-0.12, 0.05, 0.001, -0.002))):
        px = cam.project(pts)
        back = cam.unproject(px, pts[:, 2])
        assert np.abs(back - pts).max() < 1e-6
    # distortion moves an off-centre point
    bent = Intrinsics.checked(600, 600, 320, 240, W, H, (-0.3, 0.0, 0.0, 0.0))
    assert np.abs(bent.project(pts[1:2]) - CAM.project(pts[1:2])).max() > 1


@pytest.mark.parametrize(
    ("matrix", "says"),
    [
        (np.diag([2.0, 2.0, 2.0, 1.0]), "not a rigid"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "not a rigid"),  # a reflection
        (np.eye(3), "4 x 4"),
        (np.r_[np.eye(4)[:3], [[0, 0, 1, 1]]], "last row"),
        ([[1, 0, 0, "x"]] * 4, "4 x 4"),
        (np.full((4, 4), np.inf), "finite"),
    ],
)
def test_a_transform_that_is_not_rigid_is_refused(matrix: object, says: str) -> None:
    with pytest.raises(InvalidInput, match=says) as err:
        Transform.checked(matrix)
    assert err.value.code == "invalid_camera"


def test_a_rigid_transform_maps_points_and_directions() -> None:
    m = np.eye(4)
    m[:3, :3] = rotation("x", -120) @ rotation("z", 30)
    m[:3, 3] = [0.2, -0.1, 0.9]
    t = Transform.checked(m.astype(np.float32).tolist())  # float32 round trips are rigid enough
    p = np.array([[0.1, 0.2, 0.7]])
    assert np.allclose(t.points(p), p @ m[:3, :3].T + m[:3, 3], atol=1e-6)
    assert np.allclose(t.directions([0, 0, 1]), m[:3, 2], atol=1e-6)


# --------------------------------------------------------------------------- the depth image


def test_a_16_bit_png_in_millimetres_reads_as_metres() -> None:
    mm = np.full((H, W), 800, np.uint16)
    mm[:10] = 0
    d = DepthMap.from_png(png16(mm), W, H)
    assert d.metres.dtype == np.float32
    assert d.metres[100, 100] == pytest.approx(0.8)
    assert d.metres[0, 0] == 0


@pytest.mark.parametrize(
    ("make", "says"),
    [
        (lambda: png16(np.full((H, W), 80, np.uint8)), "16-bit single-channel"),
        (lambda: png16(np.full((H, W, 3), 800, np.uint16)), "16-bit single-channel"),
        (lambda: png16(np.full((H // 2, W // 2), 800, np.uint16)), "aligned"),
        (lambda: png16(np.zeros((H, W), np.uint16)), "no reading"),
        (lambda: cv2.imencode(".jpg", np.zeros((H, W), np.uint8))[1].tobytes(), "16-bit PNG"),
        (lambda: b"\x89PNG\r\n\x1a\n" + b"\x00" * 40, "could not be decoded"),
    ],
)
def test_depth_that_is_not_an_aligned_depth_image_is_refused(make, says: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(InvalidInput, match=says) as err:
        DepthMap.from_png(make(), W, H)
    assert err.value.code == "invalid_depth"


def test_a_depth_tensor_in_metres_drops_what_is_no_reading() -> None:
    a = np.full((1, H, W), 0.9, np.float32)
    a[0, 0, :4] = [np.nan, np.inf, -1.0, 50.0]
    d = DepthMap.from_array(a, W, H)
    assert (d.metres[0, :4] == 0).all() and d.metres[1, 1] == pytest.approx(0.9)
    with pytest.raises(InvalidInput, match="no reading"):
        DepthMap.from_array(np.full((H, W), 900.0), W, H)  # millimetres sent as metres
    with pytest.raises(InvalidInput, match="numbers"):
        DepthMap.from_array(np.full((H, W), "x"), W, H)


def test_a_point_reads_its_nearest_supported_surface_not_the_background_or_a_flyer() -> None:
    m = np.full((H, W), 0.80, np.float32)
    m[100:130, 200:206] = 0.55  # a finger, 6 px wide, in front of the table
    m[300, 300] = 0.65  # a flying pixel
    m[400:420, 400:420] = 0  # a hole
    d = DepthMap(m)
    z, ok = d.at([[203, 128], [300, 300], [410, 410], [-50, -50]], radius=4)
    assert ok.tolist() == [True, True, False, False]
    assert z[0] == pytest.approx(0.55) and z[1] == pytest.approx(0.80)


# --------------------------------------------------------------------------- the table


def test_the_table_is_fitted_around_hands_and_objects_and_a_wall_is_not_taken_for_it() -> None:
    # a table seen from 0.5 m above, tilted 35 degrees: normal . X + offset = 0
    normal = rotation("x", 35) @ np.array([0.0, -1.0, 0.0])
    m = plane_depth(normal, 0.5)
    m[200:260, 250:330] = 0.3  # an object standing on it
    box = (250.0, 200.0, 330.0, 260.0)
    plane = fit_table(DepthMap(m), CAM, [box])
    assert plane is not None and plane.source == "fitted"
    assert math.degrees(math.acos(abs(plane.normal @ normal))) < 0.5
    assert plane.offset == pytest.approx(0.5, abs=0.005)
    # a wall over 60 % of the frame outvotes the table, unless the robot's up is known
    wall = plane_depth(np.array([0.0, 0.0, -1.0]), 1.2)
    m2 = np.where(np.arange(H)[:, None] < 0.6 * H, wall, plane_depth(normal, 0.5))
    no_up = fit_table(DepthMap(m2.astype(np.float32)), CAM, [])
    assert no_up is not None and abs(no_up.normal @ [0, 0, -1]) > 0.99
    r1 = np.array([1.0, 0.0, 0.0]) - normal[0] * normal
    r1 /= np.linalg.norm(r1)
    up = Transform(np.stack([r1, np.cross(normal, r1), normal]), np.zeros(3))  # normal -> up
    assert np.allclose(up.directions(normal), [0, 0, 1])
    with_up = fit_table(DepthMap(m2.astype(np.float32)), CAM, [], up)
    assert with_up is not None and abs(with_up.normal @ normal) > 0.999


def test_the_table_is_the_highest_large_level_not_the_floor_beyond_it() -> None:
    normal = rotation("x", 35) @ np.array([0.0, -1.0, 0.0])
    r1 = np.array([1.0, 0.0, 0.0]) - normal[0] * normal
    r1 /= np.linalg.norm(r1)
    up = Transform(np.stack([r1, np.cross(normal, r1), normal]), np.zeros(3))
    # the far 60 % of the frame is the floor, 0.75 m below the table top (level too, and larger)
    floor, top = plane_depth(normal, 1.25), plane_depth(normal, 0.5)
    m = np.where(np.arange(H)[:, None] < 0.6 * H, floor, top).astype(np.float32)
    m[330:360, 300:340] = plane_depth(normal, 0.42)[330:360, 300:340]  # a box's level top, 8 cm up
    box = (300.0, 330.0, 340.0, 360.0)
    by_count = fit_table(DepthMap(m), CAM, [box])
    assert by_count is not None and by_count.offset == pytest.approx(1.25, abs=0.01)
    plane = fit_table(DepthMap(m), CAM, [box], up)
    assert plane is not None and plane.offset == pytest.approx(0.5, abs=0.005)
    assert abs(plane.normal @ normal) > 0.9999
    # a level too small to be the table (under LEVEL_SHARE of the most readings) is passed over
    m[:, :] = floor
    m[400:420, 100:140] = top[400:420, 100:140]
    low = fit_table(DepthMap(m), CAM, [], up)
    assert low is not None and low.offset == pytest.approx(1.25, abs=0.01)


def test_an_object_centre_lies_behind_its_visible_surface() -> None:
    from app.depth.targets import positions

    m = np.full((H, W), 0.80, np.float32)  # a wall behind, 0.8 m away
    m[200:260, 300:360] = 0.50  # a box 60 px (5 cm at 0.5 m) wide, its face 0.5 m away
    box = (300.0, 200.0, 360.0, 260.0)
    got = positions([box, None], [[330, 230], [100, 100]], CAM, DepthMap(m))
    assert got[0] is not None and got[1] is not None
    assert got[0][2] == pytest.approx(0.50 + 0.025, abs=1e-3)  # half of 5 cm behind the face
    assert CAM.project(got[0][None])[0] == pytest.approx([330, 230], abs=0.5)
    assert got[1][2] == pytest.approx(0.80, abs=0.02)  # no box: read around the centroid
    holes = m.copy()
    holes[200:260, 300:360] = 0  # a dark object: no reading in its box
    assert positions([box], [[330, 230]], CAM, DepthMap(holes))[0] is None


def test_a_ray_meets_the_table_in_front_of_the_hand_with_its_spread() -> None:
    table = plane_from([0, -1, 0], [0, 0.3, 0], "client")  # the plane y = 0.3, below the camera
    assert isinstance(table, Plane) and table.offset > 0
    down = np.array([0.0, 1.0, 1.0]) / math.sqrt(2)
    place_ = hit(Ray(np.array([0.0, 0.0, 0.5]), down, "index_line"), table, 5.0)
    assert not isinstance(place_, str)
    assert np.allclose(place_.point, [0.0, 0.3, 0.8])
    assert place_.distance_m == pytest.approx(0.3 * math.sqrt(2))
    assert place_.across_m == pytest.approx(place_.distance_m * math.tan(math.radians(5)))
    assert place_.along_m == pytest.approx(place_.across_m * math.sqrt(2))
    up = Ray(np.array([0.0, 0.0, 0.5]), -down, "index_line")
    level = Ray(np.array([0.0, 0.0, 0.5]), np.array([0.0, 0.0, 1.0]), "index_line")
    assert hit(up, table, 5.0) == "the ray points away from the table"
    assert hit(level, table, 5.0) == "the ray runs parallel to the table"
    assert plane_from([0, 0, 0], [0, 0, 1], "client") is None


# --------------------------------------------------------------------------- a hand


def finger_scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, DepthMap]:
    """A hand's 21 true landmarks (camera frame), the index finger pointing down and away across
    a table behind it, their pixels, and the depth: the hand as the simulator renders one (a
    capsule a bone, ``model_export/depth_sim.py``) in front of the table."""
    from model_export.camera import Camera
    from model_export.depth_sim import hand_capsules, render

    hand = np.zeros((21, 3))
    hand[:, 0] = np.linspace(-0.04, 0.04, 21)
    hand[:, 1] = -0.08 + rng.normal(0, 0.008, 21)  # the palm, above the finger in the image
    hand[0] = [0.0, -0.13, 0.0]
    index = np.array([0.0, 0.5, 0.6])
    index /= np.linalg.norm(index)
    mcp = np.array([0.02, -0.05, 0.0])
    for k, j in enumerate((5, 6, 7, 8)):
        hand[j] = mcp + (0.0, 0.04, 0.065, 0.085)[k] * index
    hand += [0.0, 0.0, 0.55]
    px = CAM.project(hand)
    cam = Camera(W, H, CAM.fx, CAM.cx, CAM.cy, 0.0, np.zeros(3), np.eye(3))  # world = camera
    z, _ = render(cam, (0.0, 0.0, 1e3), [], hand_capsules(hand, 100))  # no table top, no floor
    table = plane_depth(np.array([0.0, -0.6, -0.8]), 0.55)
    return hand, px, DepthMap(np.where(z > 0, z, table).astype(np.float32))


def test_a_hand_placed_by_depth_and_shape_gives_the_finger_line() -> None:
    rng = np.random.default_rng(3)
    truth, px, depth = finger_scene(rng)
    true_dir = (truth[8] - truth[5]) / np.linalg.norm(truth[8] - truth[5])
    centre = truth.mean(axis=0)  # the model's shape: seen along the ray through the hand
    shape = (truth - centre) @ view_rotation(centre) + rng.normal(0, 0.003, (21, 3))
    for shape_in, depth_in, placed_by in ((shape, depth, "depth"), (None, depth, "depth only"),
                                          (shape, None, "pixels")):  # fmt: skip
        hand = place(px + rng.normal(0, 0.5, px.shape), CAM, depth_in, shape_in)
        assert hand is not None and hand.placed_by == placed_by
        err = np.linalg.norm(hand.points - truth, axis=1)
        assert np.median(err) < (0.02 if depth_in is None else 0.006)
        for line in LINES:
            r = ray(hand, line)
            assert r is not None and r.line == line
            off = math.degrees(math.acos(np.clip(r.direction @ true_dir, -1, 1)))
            # with depth the finger's own readings; without, the shape's own error (3 mm)
            assert off < (8.0 if depth_in is None else 4.0), (placed_by, line, off)
    # the finger's tip read on the table behind it (a hole on the finger): the shape holds it
    m = depth.metres.copy()
    tip = px[8].round().astype(int)
    m[tip[1] - 8 : tip[1] + 9, tip[0] - 8 : tip[0] + 9] = 0.8
    hand = place(px, CAM, DepthMap(m), shape)
    assert hand is not None and hand.sources[8] == "shape"
    assert np.linalg.norm(hand.points[8] - truth[8]) < 0.01
    # neither depth nor shape: nothing to place
    assert place(px, CAM, None, None) is None


def test_a_flat_objects_centre_stays_above_the_table_it_lies_on() -> None:
    from app.depth.targets import positions

    normal = rotation("x", 35) @ np.array([0.0, -1.0, 0.0])
    m = plane_depth(normal, 0.5)
    top = plane_depth(normal, 0.49)  # a plate 1 cm thick lying on the table
    m[260:300, 270:370] = top[260:300, 270:370]
    box, centre = (270.0, 260.0, 370.0, 300.0), [[320.0, 280.0]]
    table = fit_table(DepthMap(m), CAM, [box])
    assert table is not None
    (free,) = positions([box], centre, CAM, DepthMap(m))
    (held,) = positions([box], centre, CAM, DepthMap(m), table)
    assert free is not None and held is not None
    assert float(table.normal @ free + table.offset) < 0  # pushed back by its width: under it
    assert float(table.normal @ held + table.offset) == pytest.approx(0.005, abs=1e-3)

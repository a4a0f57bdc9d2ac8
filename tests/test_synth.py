from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from app.features import INDEX_TIP, relation_angles
from model_export.camera import Camera
from model_export.dataset import HandRecord, ObjectRecord, Sample
from model_export.hand import KINDS
from model_export.synth import (
    ALIGNED_DEG,
    GENERATOR_VERSION,
    HARD_NEGATIVES,
    HARD_PLACEMENTS,
    MAX_OBJECTS,
    SimConfig,
    SimulatedObject,
    SimulatedScene,
    Table,
    _aim_at,
    _box_centre,
    _hard_negative_hand,
    _pointing_hand,
    _sample_person,
    generate,
    hand_tags,
    sample_scene,
    seed_version,
    tag_sample,
)

SMALL = SimConfig(n_scenes=10, frames_per_scene=8, n_test=2, n_folds=4, real_shapes=0.0)


@pytest.fixture(scope="module")
def small():
    return generate(SMALL)


def as_json(samples: list[Sample]) -> str:
    return json.dumps([s.to_json() for s in samples])


@pytest.mark.slow
def test_same_seed_same_data(small) -> None:
    _, samples, split = small
    _, again, split_again = generate(SMALL)
    assert as_json(samples) == as_json(again)
    assert split == split_again
    _, other, _ = generate(SimConfig(**{**SMALL.__dict__, "seed": 1}))
    assert as_json(samples) != as_json(other)


@pytest.mark.slow
def test_a_scene_does_not_change_when_scenes_are_added(small) -> None:
    _, samples, _ = small
    _, more, _ = generate(SimConfig(**{**SMALL.__dict__, "n_scenes": 12}))
    first = [s for s in more if s.scene < 10]
    assert as_json(samples) == as_json(first)
    _, some, _ = generate(SMALL, only=[3, 7])
    assert as_json(some) == as_json([s for s in samples if s.scene in (3, 7)])


def test_samples_are_what_mediapipe_and_a_detector_report(small) -> None:
    _, samples, _ = small
    assert len(samples) == 80 and {s.scene for s in samples} == set(range(10))
    for s in samples:
        assert 1 <= len(s.objects) <= MAX_OBJECTS
        assert 1 <= len(s.hands) <= 2
        assert len({h.handedness for h in s.hands}) == len(s.hands)  # one left, one right
        for o in s.objects:
            x0, y0, x1, y1 = o.box
            assert 0 <= x0 <= x1 <= s.width and 0 <= y0 <= y1 <= s.height
            np.testing.assert_allclose(o.centroid, ((x0 + x1) / 2, (y0 + y1) / 2))
        for h in s.hands:
            assert h.landmarks.shape == (21, 2)
            assert (h.landmarks >= 0).all() and (h.landmarks <= [s.width, s.height]).all()
            if h.target is not None:
                assert not s.objects[h.target].spurious  # a false detection is never the target
                assert h.kind == "point" and "pointing" in h.tags
            else:
                assert "resting" in h.tags
        targets = [h.target for h in s.hands if h.target is not None]
        assert len(targets) == len(set(targets))  # two hands point at different objects


def test_frames_of_a_scene_share_camera_and_layout(small) -> None:
    scenes, samples, _ = small
    for sc in scenes:
        frames = [s for s in samples if s.scene == sc.scene_id]
        assert {(s.width, s.height) for s in frames} == {(sc.camera.width, sc.camera.height)}
        labels = {o.label for o in sc.objects}
        for s in frames:
            assert {o.label for o in s.objects if not o.spurious} <= labels


@pytest.mark.slow
def test_the_mix_of_frames_over_a_full_dataset() -> None:
    _, samples, _ = generate(SimConfig(real_shapes=0.0))
    hands = [h for s in samples for h in s.hands]
    pointing = [h for h in hands if h.target is not None]
    assert 0.4 < len(pointing) / len(hands) < 0.65
    placements = {h.placement for h in hands}
    assert placements == {"pointing", "table", "hanging", "body", *HARD_PLACEMENTS}
    assert {h.kind for h in hands} == set(KINDS) - {"point_flexed"}  # the head's poses alone
    tags = {t for h in hands for t in h.tags}
    for tag in ("bimanual", "aligned_front", "aligned_behind", "one_object", "many_objects",
                "hard_negative", "finger_on_object"):  # fmt: skip
        assert tag in tags
    resting = [h for h in hands if h.target is None]
    hard = [h for h in resting if "hard_negative" in h.tags]
    # about half the hands that point at nothing are held up, reaching or grasping (a few fall
    # back to resting where no such hand fits the scene), and many of those line up with an object
    assert 0.35 < len(hard) / len(resting) < 0.55
    assert sum("finger_on_object" in h.tags for h in hard) / len(hard) > 0.3
    counts = np.array([len(s.objects) for s in samples])
    assert counts.min() == 1 and counts.max() <= MAX_OBJECTS
    assert 8 <= np.median(counts) <= 11  # most often about ten
    sizes = {(s.width, s.height) for s in samples}
    assert any(h > w for w, h in sizes) and any(w > h for w, h in sizes)  # portrait and landscape


@pytest.mark.slow
def test_raised_hands_and_the_first_generator() -> None:
    """Hands raised before the camera are a share of the hard negatives (fists the most of
    them); ``raised=0`` draws none, with generator 2's seeds (the first models' data)."""
    cfg = SimConfig(real_shapes=0.0, n_scenes=12, n_test=2, n_folds=2)
    _, samples, _ = generate(cfg)
    raised = [h for s in samples for h in s.hands if h.placement == "raised"]
    assert raised and all(h.target is None and "hard_negative" in h.tags for h in raised)
    kinds = [h.kind for h in raised]
    assert max(set(kinds), key=kinds.count) == "fist"
    assert seed_version(cfg) == 3 and GENERATOR_VERSION == 5  # 4 and 5 lay out 3's scenes
    off = replace(cfg, raised=0.0)
    assert seed_version(off) == 2
    _, samples, _ = generate(off)
    assert all(h.placement != "raised" for s in samples for h in s.hands)


def constructed_scene(objects: list[SimulatedObject]) -> SimulatedScene:
    rng = np.random.default_rng(0)
    table = Table(half_width=0.6, depth=0.8, height=0.75)
    camera = Camera.looking_at(
        width=800, height=600, diagonal_fov_deg=90, fisheye=0.4,
        position=[0, -0.1, 0.4], target=[0, 0.55, 0.05],
    )  # fmt: skip
    person = _sample_person(rng, table)
    return SimulatedScene(
        scene_id=0, camera=camera, table=table, person=person, objects=tuple(objects)
    )


def test_the_fingertip_lies_on_the_eye_target_line_and_the_finger_is_off_it() -> None:
    cube = SimulatedObject("red cube", 0.1, 0.4, (0.07, 0.07, 0.07), 0.0)
    scene = constructed_scene([cube, SimulatedObject("mug", -0.2, 0.3, (0.1, 0.08, 0.08), 0.3)])
    rng = np.random.default_rng(1)
    offsets = []
    for _ in range(50):
        hand = _pointing_hand(scene, "Right", 0, rng, SimConfig())
        assert hand is not None and hand.eye is not None
        tip, aim = hand.world[INDEX_TIP], cube.aim_point()
        line = (aim - hand.eye) / np.linalg.norm(aim - hand.eye)
        off_line = (tip - hand.eye) - np.dot(tip - hand.eye, line) * line
        assert np.linalg.norm(off_line) < 1e-9
        assert np.dot(aim - tip, line) > 0.03  # the tip is before the target, not through it
        finger = hand.world[8] - hand.world[5]
        cos = np.dot(finger, aim - tip) / (np.linalg.norm(finger) * np.linalg.norm(aim - tip))
        offsets.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    # the finger is never exactly on the line, and off it by several degrees, not tens
    assert 2.0 < np.median(offsets) < 15.0


def frame(landmarks: np.ndarray, centroids: list[list[float]], targets: list[int | None]) -> Sample:
    objects = [
        ObjectRecord("x", (c[0], c[1]), (c[0] - 5, c[1] - 5, c[0] + 5, c[1] + 5)) for c in centroids
    ]
    hands = [HandRecord("Right" if i == 0 else "Left", landmarks, t) for i, t in enumerate(targets)]
    return tag_sample(Sample("t", 0, 0, 1000, 1000, objects, hands))


def finger_along_x() -> np.ndarray:
    lm = np.full((21, 2), 100.0)
    lm[7], lm[8] = [180.0, 500.0], [200.0, 500.0]  # tip (200, 500), pointing +x
    return lm


def test_aligned_front_and_behind_are_tagged_on_a_constructed_frame() -> None:
    lm = finger_along_x()
    tip = lm[8]
    # target 400 px ahead; one object 5° off the line before it, one 8° off beyond it
    target = tip + [400, 0]
    front = tip + 200 * np.array([np.cos(np.radians(5)), np.sin(np.radians(5))])
    behind = tip + 600 * np.array([np.cos(np.radians(-8)), np.sin(np.radians(-8))])
    wide = tip + 300 * np.array([np.cos(np.radians(15)), np.sin(np.radians(15))])
    s = frame(lm, [list(target), list(front), list(behind), list(wide)], [0])
    assert s.hands[0].tags[:4] == ["pointing", "aligned", "aligned_behind", "aligned_front"]
    s = frame(lm, [list(target), list(wide)], [0])
    assert "aligned" not in s.hands[0].tags
    # the cone is measured from the target's line, wherever the finger itself points
    assert hand_tags(lm, np.array([target, tip + [0, 400]]), 1) == ["pointing"]


def test_frame_tags_on_constructed_frames() -> None:
    lm = finger_along_x()
    one = frame(lm, [[600, 500]], [0])
    assert "one_object" in one.tags and "many_objects" not in one.tags
    assert one.hands[0].tags == ["pointing", "one_object"]
    many = frame(lm, [[100 + 70 * i, 900] for i in range(10)], [None])
    assert "many_objects" in many.tags and many.hands[0].tags[0] == "resting"
    nine = frame(lm, [[100 + 70 * i, 900] for i in range(9)], [None])
    assert "many_objects" not in nine.tags
    both = frame(lm, [[600, 500], [600, 900]], [0, 1])
    assert {"bimanual", "two_hands"} <= set(both.tags)
    assert all("bimanual" in h.tags for h in both.hands)
    one_resting = frame(lm, [[600, 500], [600, 900]], [0, None])
    assert "bimanual" not in one_resting.tags and "two_hands" in one_resting.tags


def test_simulated_tags_match_the_tagging_rule(small) -> None:
    _, samples, _ = small
    for s in samples:
        for h in s.hands:
            assert h.tags[: len(hand_tags(h.landmarks, s.centroids(), h.target))] == hand_tags(
                h.landmarks, s.centroids(), h.target
            )


def test_sample_scene_sees_every_object() -> None:
    for sid in range(5):
        scene = sample_scene(sid, np.random.default_rng(sid))
        cam = scene.camera
        for obj in scene.objects:
            px, front = cam.project(obj.corners())
            assert front.all() and cam.inside(px).all()


def test_real_shapes_in_test_scenes_come_from_the_test_pool(hand_shapes) -> None:
    cfg = SimConfig(n_scenes=10, frames_per_scene=10, n_test=2, n_folds=4, real_shapes=0.5)
    _, samples, split = generate(cfg, hand_shapes)
    used = 0
    for s in samples:
        for h in s.hands:
            if h.shape.startswith("real:"):
                used += 1
                row = int(h.shape.split(":")[1])
                assert hand_shapes.pool[row] == ("test" if s.scene in split.test else "train")
                assert "real_shape" in h.tags
                assert (hand_shapes.family[row] == "point") == (h.target is not None)
    assert used > 20


@pytest.mark.slow
def test_generator_3_s_data_regenerates_from_its_stored_config(hand_shapes) -> None:
    """A config stored before generator 4 (no ``shape_sources``) draws kinivi's shapes alone,
    row for row as generator 3 drew them; generator 4 lays out the same scenes with shapes of
    every recorder, and a fold's data leaves its recorders out."""
    from model_export.recorders import KINIVI
    from model_export.shapes import HandShapes

    from .helpers import HAND_SHAPES

    cfg = SimConfig(n_scenes=10, frames_per_scene=10, n_test=2, n_folds=4, real_shapes=0.5)
    new_keys = ("shape_sources", "shape_recorders", "side_cameras", "bent_fingers", "index_out",
                "pinch")  # fmt: skip
    stored = {k: v for k, v in cfg.to_json().items() if k not in new_keys}
    legacy = SimConfig.from_json(stored)
    assert legacy.shape_sources == "kinivi" and legacy.side_cameras == legacy.index_out == 0
    assert legacy.pinch == 0
    _, old, _ = generate(legacy, HandShapes.load(HAND_SHAPES, "kinivi"))
    _, again, _ = generate(legacy, hand_shapes)  # the same rows, numbered alike
    assert [s.to_json() for s in old] == [s.to_json() for s in again]
    rows = [int(h.shape[5:]) for s in old for h in s.hands if h.shape.startswith("real:")]
    assert rows and set(hand_shapes.recorder[rows].tolist()) == {KINIVI}

    g4 = replace(legacy, shape_sources="all")  # generator 4's shapes in generator 3's scenes
    scenes4, new, _ = generate(g4, hand_shapes)
    scenes3, _, _ = generate(legacy, hand_shapes)
    assert [s.to_json() for s in scenes4] == [s.to_json() for s in scenes3]
    rows = [int(h.shape[5:]) for s in new for h in s.hands if h.shape.startswith("real:")]
    assert len(set(hand_shapes.recorder[rows].tolist())) > 5
    others = tuple(r for r in hand_shapes.recorders if r != KINIVI)
    _, fold, _ = generate(replace(g4, shape_recorders=others), hand_shapes)
    rows = [int(h.shape[5:]) for s in fold for h in s.hands if h.shape.startswith("real:")]
    assert rows and KINIVI not in set(hand_shapes.recorder[rows].tolist())
    assert SimConfig.from_json(replace(cfg, shape_recorders=others).to_json()) == replace(
        cfg, shape_recorders=others
    )


@pytest.mark.slow
def test_hard_negatives_with_real_shapes_keep_their_finger_lines_on_objects(hand_shapes) -> None:
    cfg = SimConfig(n_scenes=12, frames_per_scene=20, n_test=2, n_folds=4, real_shapes=0.6)
    _, samples, _ = generate(cfg, hand_shapes)
    hard = [(s, h) for s in samples for h in s.hands if "hard_negative" in h.tags]
    real = [(s, h) for s, h in hard if h.shape.startswith("real:")]
    assert len(real) > 12
    assert "point" not in {hand_shapes.family[int(h.shape[5:])] for _, h in real}
    assert sum("finger_on_object" in h.tags for _, h in real) / len(real) > 0.25
    for s, h in hard:
        assert h.target is None and "resting" in h.tags and h.placement in HARD_PLACEMENTS
        near = np.degrees(relation_angles(h.landmarks, s.centroids()).min()) <= ALIGNED_DEG
        assert ("finger_on_object" in h.tags) == near  # the tag says what the feature sees


EXACT = SimConfig(
    jitter_px=(0.0, 0.0), outlier_rate=0.0, miss_rate=0.0, occluded_miss_rate=0.0,
    spurious_rate=0.0, centroid_noise=0.0, real_shapes=0.0,
)  # fmt: skip


def test_hard_case_tags_on_a_constructed_scene() -> None:
    """Objects placed by hand around a simulated pointing gesture: one on the pointing line beyond
    the target, one well off it; the simulator's frame must tag exactly the first."""
    target = SimulatedObject("red cube", 0.0, 0.35, (0.07, 0.07, 0.07), 0.0)
    scene = constructed_scene([target])
    rng = np.random.default_rng(4)
    hand = _pointing_hand(scene, "Right", 0, rng, EXACT)
    assert hand is not None
    cam = scene.camera
    tip = cam.project(hand.world[INDEX_TIP][None])[0][0]

    def centre(obj: SimulatedObject) -> np.ndarray:
        corners = cam.project(obj.corners())[0]
        return (corners.min(0) + corners.max(0)) / 2

    line = centre(target) - tip
    best_on, best_off = None, None
    for x in np.linspace(-0.5, 0.5, 41):
        for y in np.linspace(0.05, 0.75, 29):
            cand = SimulatedObject("soup can", float(x), float(y), (0.066, 0.066, 0.1), 0.0)
            if np.hypot(x - target.x, y - target.y) < 0.12:
                continue
            v = centre(cand) - tip
            angle = np.degrees(np.arccos(v @ line / (np.linalg.norm(v) * np.linalg.norm(line))))
            if angle < 3 and np.linalg.norm(v) > np.linalg.norm(line) and best_on is None:
                best_on = cand
            if angle > 25 and best_off is None:
                best_off = cand
    assert best_on is not None and best_off is not None
    from model_export.synth import _observe

    scene = constructed_scene([target, best_on, best_off])
    hand.pixels = cam.project(hand.world)[0]
    sample, _ = _observe(scene, 0, [hand], np.random.default_rng(0), EXACT, None, "train")
    tags = sample.hands[0].tags
    assert "aligned" in tags and "aligned_behind" in tags and "aligned_front" not in tags
    assert sample.objects[sample.hands[0].target].label == "red cube"
    assert "one_object" not in sample.tags and "bimanual" not in sample.tags


def test_one_object_and_bimanual_scenes_are_tagged() -> None:
    from model_export.synth import simulate_frame

    one = constructed_scene([SimulatedObject("mug", 0.0, 0.4, (0.117, 0.081, 0.081), 0.5)])
    rng = np.random.default_rng(0)
    frames = [simulate_frame(one, f, rng, EXACT) for f in range(10)]
    assert all(f.tags[0] == "one_object" for f in frames)
    assert all("bimanual" not in f.tags for f in frames)  # two hands cannot point at one object
    two = constructed_scene([
        SimulatedObject("mug", -0.25, 0.4, (0.117, 0.081, 0.081), 0.5),
        SimulatedObject("bowl", 0.25, 0.4, (0.16, 0.16, 0.055), 0.0),
    ])  # fmt: skip
    frames = [simulate_frame(two, f, rng, EXACT) for f in range(60)]
    both = [f for f in frames if sum(h.target is not None for h in f.hands) == 2]
    assert both and all("bimanual" in f.tags for f in both)
    for f in both:  # each hand points at the object on its own side
        by_side = {h.handedness: f.objects[h.target].label for h in f.hands}
        assert by_side == {"Right": "mug", "Left": "bowl"}


@pytest.mark.parametrize("variant", sorted({(w, k) for w, k, _ in HARD_NEGATIVES}))
def test_a_hard_negative_is_a_hand_an_arm_can_hold_over_the_table(variant) -> None:
    # objects on the person's side of the table, in reach
    objects = [SimulatedObject("red cube", -0.05, 0.68, (0.07, 0.07, 0.07), 0.0),
               SimulatedObject("mug", -0.2, 0.72, (0.1, 0.08, 0.08), 0.3),
               SimulatedObject("bowl", 0.15, 0.7, (0.16, 0.16, 0.055), 0.0)]  # fmt: skip
    scene = constructed_scene(objects)
    rng = np.random.default_rng(2)
    made = []
    for aimed in (False, True) if variant[0] == "air" else (False,):
        for _ in range(2000):
            hand = _hard_negative_hand(scene, "Right", (*variant, aimed), rng)
            if hand is not None:
                made.append((aimed, hand))
                break
    assert len(made) == (2 if variant[0] == "air" else 1), variant
    person = scene.person
    for aimed, hand in made:
        assert hand.target is None and (hand.placement, hand.kind) == variant
        assert hand.world[:, 2].min() >= 0.005  # above the table top
        assert (hand.decoy is not None) == aimed
        if aimed:
            # the 3D finger line heads at the object's middle: in the image it passes through it
            # up to the lens's bend, which _aim_at takes out
            px, _ = scene.camera.project(hand.world)
            centre = _box_centre(scene.camera, scene.objects[hand.decoy])
            assert np.degrees(relation_angles(px, centre[None])[0]) < 8.0
            fixed = _aim_at(px, centre)
            assert fixed is not None
            assert np.degrees(relation_angles(fixed, centre[None])[0]) < 1e-6
        if variant[0] == "raised":  # held up: the fingers above the wrist, nearer upright than 60°
            axis = hand.world[9] - hand.world[0]
            assert axis[2] / np.linalg.norm(axis) > np.cos(np.deg2rad(60))
        wrist = hand.world[0]
        shoulder_reach = min(
            np.linalg.norm(wrist - person.shoulder("Right", lean)) for lean in range(0, 51, 5)
        )
        assert shoulder_reach <= person.arm + 0.02


def test_aim_at_turns_the_hand_about_its_wrist() -> None:
    lm = np.zeros((21, 2))
    lm[:, 0] = np.linspace(0, 40, 21)  # a straight hand along +x from the wrist at the origin
    lm[7], lm[8] = (30, 0), (40, 0)
    point = np.array([0.0, 100.0])  # straight below the wrist: a quarter turn away
    assert _aim_at(lm, point) is None  # more than the hand may be turned
    point = np.array([100.0, 30.0])  # about 17° off the line from the wrist
    turned = _aim_at(lm, point)
    assert turned is not None
    np.testing.assert_allclose(turned[0], lm[0])  # the wrist stays
    np.testing.assert_allclose(np.linalg.norm(turned - turned[0], axis=1),
                               np.linalg.norm(lm - lm[0], axis=1))  # fmt: skip
    assert np.degrees(relation_angles(turned, point[None])[0]) < 1e-6


@pytest.mark.slow
def test_generator_4_s_views_bent_fingers_and_index_out_negatives() -> None:
    """A camera beside the person for a share of the scenes, pointing hands whose last joint is
    bent off the finger's line, and hard negatives with the index finger out with others."""
    from model_export.hand import sample_pose, skeleton
    from model_export.synth import INDEX_OUT

    base = SimConfig(n_scenes=24, frames_per_scene=10, n_test=2, n_folds=4, real_shapes=0.0,
                     hard_negatives=1.0)  # fmt: skip
    scenes, samples, _ = generate(replace(base, side_cameras=0.5, index_out=3.0))
    beside = [abs(s.camera.position[0]) > s.table.half_width for s in scenes]
    assert 4 <= sum(beside) <= 20  # about half
    plain, _, _ = generate(replace(base, side_cameras=0.0))
    assert not any(abs(s.camera.position[0]) > s.table.half_width for s in plain)
    out = [h for s in samples for h in s.hands if h.kind in INDEX_OUT]
    assert len(out) > 10 and all(h.target is None and "hard_negative" in h.tags for h in out)
    for kind, fingers in (("peace", [8, 12]), ("horns", [8, 20]), ("three", [8, 12, 16])):
        sk = skeleton(sample_pose(kind, np.random.default_rng(1)))
        reach = np.linalg.norm(sk[[8, 12, 16, 20]] - sk[0], axis=1)
        out_ = reach[[[8, 12, 16, 20].index(f) for f in fingers]]
        curled = np.delete(reach, [[8, 12, 16, 20].index(f) for f in fingers])
        assert out_.min() > 1.5 * curled.max()  # those fingers out, the others curled

    def dip_off_line(cfg: SimConfig) -> float:
        _, frames, _ = generate(cfg)
        angles = []
        for s in frames:
            for h in s.hands:
                if h.target is not None:
                    a, b = h.landmarks[8] - h.landmarks[7], h.landmarks[8] - h.landmarks[5]
                    cos = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
                    angles.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
        return float(np.percentile(angles, 90))

    # the bent share shows where the DIP -> TIP segment leaves the whole finger's line
    assert (
        dip_off_line(replace(base, bent_fingers=1.0))
        > dip_off_line(replace(base, bent_fingers=0.0)) + 3
    )


def test_a_pinch_and_a_c_hold_their_gap_and_a_flexed_point_bends_at_its_knuckle() -> None:
    from model_export.hand import sample_pose, skeleton

    rng = np.random.default_rng(3)
    for kind, (lo, hi) in (("pinch", (0.0, 0.15)), ("measure", (0.25, 0.7))):
        for _ in range(30):
            pose = sample_pose(kind, rng)
            sk = skeleton(pose)
            assert lo <= np.linalg.norm(sk[4] - sk[8]) <= hi  # the thumb's tip to the index's
            # the index curled: its tip nearer its knuckle than a straight finger's would be
            length = sum(np.linalg.norm(sk[j + 1] - sk[j]) for j in (5, 6, 7))
            assert np.linalg.norm(sk[8] - sk[5]) < 0.9 * length
    for _ in range(30):
        sk = skeleton(sample_pose("point_flexed", rng))
        palm = (sk[9] - sk[0]) / np.linalg.norm(sk[9] - sk[0])
        finger = (sk[8] - sk[5]) / np.linalg.norm(sk[8] - sk[5])
        straight = (sk[8] - sk[6]) / np.linalg.norm(sk[8] - sk[6])
        proximal = (sk[6] - sk[5]) / np.linalg.norm(sk[6] - sk[5])
        assert finger @ palm < np.cos(np.deg2rad(35))  # bent off the palm's line at the knuckle
        assert straight @ proximal > np.cos(np.deg2rad(25))  # and straight beyond it


@pytest.mark.slow
def test_generator_5_s_pinches_are_hard_negatives_and_0_draws_none() -> None:
    from model_export.synth import PINCH

    base = SimConfig(n_scenes=24, frames_per_scene=10, n_test=2, n_folds=4, real_shapes=0.0,
                     hard_negatives=1.0)  # fmt: skip
    _, samples, _ = generate(replace(base, pinch=3.0))
    pinches = [h for s in samples for h in s.hands if h.kind in PINCH]
    assert {h.kind for h in pinches} == set(PINCH)
    assert len(pinches) > 10 and all(h.target is None and "hard_negative" in h.tags
                                      for h in pinches)  # fmt: skip
    assert {h.placement for h in pinches} == {"air", "raised"}
    _, without, _ = generate(replace(base, pinch=0.0))
    assert not any(h.kind in PINCH for s in without for h in s.hands)

"""The fit's depth cues: limb directions (MediaPipe's world landmarks, the limb-direction
network), the face's orientation, the detector's left/right check, and their absence."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from avatar.body.lift import (LIMB_LANDMARKS, limb_directions, mediapipe_directions,
                              network_input)
from avatar.body.model import MEDIAPIPE_FOR_KEYPOINT
from avatar.config import FitConfig
from avatar.fitting.body import (FITTED_BONES, HINGES, WORLD_LIMB_BONES, WORLD_LIMBS, fit_body,
                                  pitch_prior_factors)
from avatar.geometry.camera import Camera
from avatar.stages.detect import (MIRROR, Face, face_yaw_degrees, left_right_swapped,
                                  mirrored_landmarks, sides_swapped)
from synthetic import known_body  # tests/synthetic.py

CAMERA = Camera(260.0, 256.0, 300.0, 512, 512)
#: the left arm swung back (away from the camera): in a frontal photo only its foreshortening
#: shows it, and a fit from 2D alone puts it in front of the body (its mirror image in depth)
REACHING = ({"gender": 0.2}, {"upperarm01.L": [1.0, 0.3, 0.0], "lowerarm01.L": [-0.3, 0, 0]})
FAST = FitConfig(iterations_camera=25, iterations_full=60, iterations_offsets=0)


def _true_directions(data, labels) -> np.ndarray:
    kp = {name: data["keypoints_3d_world"][i] for i, name in enumerate(labels)}
    out = []
    for a, b in WORLD_LIMBS:
        d = kp[b] - kp[a]
        out.append(d / np.linalg.norm(d))
    return np.array(out, np.float32)


@pytest.fixture(scope="module")
def reaching(body_model):
    import torch

    from avatar.body.model import PHENOTYPES

    data = known_body(body_model, *REACHING, CAMERA)
    phen = torch.tensor([[REACHING[0].get(n, 0.5) for n in PHENOTYPES]], dtype=torch.float32)
    with torch.no_grad():
        out = body_model(phen, body_model.pose_from_rotvecs(REACHING[1]))
    data["keypoints_3d_world"] = out.keypoints[0].numpy()
    return data


def test_limb_landmarks_match_the_fit_limbs():
    for (a, b), (i, j) in zip(WORLD_LIMBS, LIMB_LANDMARKS):
        assert (MEDIAPIPE_FOR_KEYPOINT[a], MEDIAPIPE_FOR_KEYPOINT[b]) == (i, j)


def test_the_pitch_prior_relaxes_only_on_bones_a_world_direction_sets():
    import torch

    config = FitConfig(depth_prior_factor=4.0, depth_prior_factor_world=1.5)
    assert len(WORLD_LIMB_BONES) == len(WORLD_LIMBS)
    assert {b for bones in WORLD_LIMB_BONES for b in bones} <= set(FITTED_BONES)
    names = list(FITTED_BONES)
    # no world landmarks: the prior everywhere but on the hinges
    none = pitch_prior_factors(None, config)
    assert [f for n, f in zip(names, none) if n not in HINGES] == [4.0] * (len(names) - 2)
    assert [none[names.index(h)] for h in HINGES] == [1.0, 1.0]
    # only the left forearm's direction is usable
    weights = torch.zeros(len(WORLD_LIMBS))
    weights[WORLD_LIMBS.index(("left_elbow", "left_wrist"))] = 1.0
    one = pitch_prior_factors((None, None, weights), config)
    assert one[names.index("lowerarm01.L")] == 1.5
    assert sum(one == 1.5) == 1
    # every direction usable: the neck, head and clavicles keep the prior
    every = pitch_prior_factors((None, None, torch.ones(len(WORLD_LIMBS))), config)
    kept = {n for n, f in zip(names, every) if f == 4.0}
    assert kept == {"neck01", "head", "clavicle.L", "clavicle.R"}


def test_mediapipe_directions_are_unit_vectors_and_depth_scaled():
    rng = np.random.default_rng(0)
    world = rng.normal(size=(33, 3))
    d = mediapipe_directions(world)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    flat = mediapipe_directions(world, depth_scale=0.0)
    np.testing.assert_allclose(flat[:, 2], 0.0, atol=1e-7)
    i, j = LIMB_LANDMARKS[0]
    e = world[j] - world[i]
    np.testing.assert_allclose(d[0], e / np.linalg.norm(e), atol=1e-6)


def test_network_input_is_invariant_to_where_and_how_large_the_person_is():
    rng = np.random.default_rng(1)
    kp = rng.uniform(100, 300, (1, 33, 2))
    vis = np.ones((1, 33))
    world = rng.normal(size=(1, 33, 3))
    a = network_input(kp, vis, world)
    b = network_input(kp * 2.5 + 40.0, vis, world)
    assert a.shape == (1, 33 * 2 + 33 + 33 * 3 + 14 * 3) and a.dtype == np.float32
    np.testing.assert_allclose(a, b, atol=1e-5)
    hidden = vis.copy()
    hidden[0, 5] = 0.0
    assert not network_input(kp, hidden, world)[0, 10:12].any()  # landmark 5 zeroed


def test_limb_directions_without_world_landmarks_say_so():
    kp, vis = np.zeros((33, 2)), np.ones(33)
    assert limb_directions(kp, vis, None) == (None, "none")
    world = np.full((33, 3), np.nan)
    assert limb_directions(kp, vis, world) == (None, "none")
    d, source = limb_directions(kp, vis, np.random.default_rng(2).normal(size=(33, 3)),
                                network=None)
    assert source == "mediapipe" and d.shape == (14, 3)


def test_the_installed_network_runs_and_gives_unit_directions():
    from avatar.body.lift import lift_available

    if not lift_available():
        pytest.skip("no limb-direction network installed")
    rng = np.random.default_rng(3)
    d, source = limb_directions(rng.uniform(0, 500, (33, 2)), np.ones(33),
                                rng.normal(scale=0.3, size=(33, 3)))
    assert source == "network"
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)


def test_onnx_matches_torch():
    import torch

    from avatar.body.lift import load_limb_lift, lift_available
    from avatar.models.lift import LiftConfig, LimbLift
    from avatar.registry import checked_file

    if not lift_available():
        pytest.skip("no limb-direction network installed")
    path, entry = checked_file("limb_lift", "limb_lift", "torch")
    ckpt = torch.load(path)
    net = LimbLift(LiftConfig(**ckpt["config"]))
    net.load_state_dict(ckpt["state"])
    net.eval()
    rng = np.random.default_rng(4)
    x = network_input(rng.uniform(0, 500, (5, 33, 2)), rng.uniform(0, 1, (5, 33)),
                      rng.normal(scale=0.3, size=(5, 33, 3)))
    with torch.no_grad():
        ref = net(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(load_limb_lift()(x), ref, atol=1e-5)


def test_directions_put_a_limb_on_the_right_side_in_depth(body_model, reaching):
    """2D keypoints alone put the arm swung back in front of the body; its true direction
    puts it behind, where it is."""
    labels = body_model.keypoint_labels
    args = (reaching["keypoints"], reaching["visibility"], reaching["mask"], FAST)
    truth = reaching["keypoints_3d_world"]
    wrist, shoulder = labels.index("left_wrist"), labels.index("left_shoulder")
    assert truth[wrist, 2] - truth[shoulder, 2] < -0.10  # behind the shoulder
    bare = fit_body(body_model, *args).keypoints_3d
    assert bare[wrist, 2] - bare[shoulder, 2] > 0.05  # the wrong side, from 2D alone
    fit = fit_body(body_model, *args, limb_directions=_true_directions(reaching, labels))
    assert "world_landmarks" in fit.cues
    kp = fit.keypoints_3d
    assert kp[wrist, 2] - kp[shoulder, 2] < -0.10
    assert fit.keypoint_error()["median_px"] < 6.0  # the 2D fit is kept


def test_a_missing_or_broken_cue_is_left_out_never_an_error(body_model, reaching):
    args = (reaching["keypoints"], reaching["visibility"], reaching["mask"], FAST)
    bare = fit_body(body_model, *args)
    assert bare.cues == ("keypoints", "silhouette")
    broken = fit_body(body_model, *args, limb_directions=np.full((14, 3), np.nan),
                      face_landmarks=np.full((478, 3), np.nan))
    assert broken.cues == ("keypoints", "silhouette") and np.isfinite(broken.vertices).all()


def _face(left_eye, right_eye) -> Face:
    lm = np.zeros((478, 3), np.float32)
    lm[473, :2], lm[468, :2] = left_eye, right_eye
    return Face(box=np.array([0, 0, 10, 10], np.float32), score=1.0, landmarks=lm)


def test_mirrored_landmarks_swap_sides_and_twice_give_the_landmarks_back():
    rng = np.random.default_rng(0)
    kp, vis = rng.uniform(0, 100, (2, 33, 2)), rng.random((2, 33))
    world = rng.normal(size=(2, 33, 3))
    width = np.array([100.0, 80.0])
    mk, mv, mw = mirrored_landmarks(kp, vis, world, width)
    assert mk[1, 12, 0] == 80.0 - kp[1, 11, 0] and mk[1, 12, 1] == kp[1, 11, 1]
    assert mv[0, 12] == vis[0, 11] and mw[0, 12, 0] == -world[0, 11, 0]
    bk, bv, bw = mirrored_landmarks(mk, mv, mw, width)
    np.testing.assert_allclose(bk, kp, rtol=0, atol=1e-12)  # width - (width - u): rounding
    np.testing.assert_array_equal(bv, vis)
    np.testing.assert_array_equal(bw, world)


def test_left_right_swaps_are_found_through_the_face_mesh():
    kp = np.zeros((33, 2), np.float32)
    vis = np.ones(33, np.float32)
    kp[2], kp[5] = (110, 50), (90, 50)  # the pose's left eye on the image right: facing us
    assert not left_right_swapped(kp, vis, _face((110, 50), (90, 50)), 0.5)
    assert left_right_swapped(kp, vis, _face((90, 50), (110, 50)), 0.5)
    assert not left_right_swapped(kp, vis, None, 0.5)  # no face mesh: nothing to check
    hidden = vis.copy()
    hidden[2] = 0.0
    assert not left_right_swapped(kp, hidden, _face((90, 50), (110, 50)), 0.5)
    assert (MIRROR[MIRROR] == np.arange(33)).all() and MIRROR[11] == 12 and MIRROR[0] == 0


def _turned_face(yaw_degrees: float, score: float = 0.9) -> Face:
    """A face mesh whose eye line turns ``yaw_degrees`` out of the image plane."""
    lm = np.zeros((478, 3), np.float32)
    a = np.radians(yaw_degrees)
    lm[33] = (100 - 10 * np.cos(a), 50, 10 * np.sin(a))  # the right eye's outer corner
    lm[263] = (100 + 10 * np.cos(a), 50, -10 * np.sin(a))
    return Face(box=np.array([80, 30, 120, 80], np.float32), score=score, landmarks=lm)


def test_a_frontal_face_over_a_torso_seen_from_the_back_is_a_side_swap():
    """The pose model's eyes fall together (its eye test cannot tell) and its shoulders and
    hips say the person is seen from the back, while the face mesh sees the face from the
    front: no neck turns that far, the sides are swapped. A profile face over the same torso
    (a person looking over the shoulder), or a face the detector is unsure of, is left as
    it is."""
    kp = np.zeros((33, 2), np.float32)
    vis = np.ones(33, np.float32)
    kp[2] = kp[5] = (100, 50)  # the pose's eyes on one point
    kp[11], kp[12], kp[23], kp[24] = (70, 100), (130, 100), (85, 220), (115, 220)
    assert face_yaw_degrees(_turned_face(20)) == pytest.approx(20, abs=1e-4)
    assert face_yaw_degrees(None) is None
    assert left_right_swapped(kp, vis, _turned_face(20), 0.5)
    assert not left_right_swapped(kp, vis, _turned_face(80), 0.5)  # looking over a shoulder
    # a face the detector is unsure of: the mesh may have fitted one to the back of a head
    assert not left_right_swapped(kp, vis, _turned_face(20, score=0.6), 0.5)
    facing_us = kp[MIRROR]  # the sides labelled as a person facing the camera has them
    assert not left_right_swapped(facing_us, vis, _turned_face(20), 0.5)
    hidden = vis.copy()
    hidden[23] = 0.0  # a hip out of sight: the torso is not clearly turned away
    assert not left_right_swapped(kp, hidden, _turned_face(20), 0.5)


def test_swapped_sides_mirror_the_world_landmarks_in_depth():
    """After the swap each landmark holds its twin's pixels; the world landmarks are the
    person seen from the other side: the face that was behind the head is in front of it."""
    rng = np.random.default_rng(2)
    kp, vis, world = rng.uniform(0, 100, (33, 2)), rng.random(33), rng.normal(size=(33, 3))
    k, v, w = sides_swapped(kp, vis, world)
    np.testing.assert_array_equal(k[11], kp[12])
    np.testing.assert_array_equal(v[12], vis[11])
    np.testing.assert_array_equal(w[11], world[12] * [1, 1, -1])
    assert w[0, 2] == -world[0, 2]  # the nose: no twin, mirrored in depth
    back = sides_swapped(k, v, w)
    for a, b in zip(back, (kp, vis, world)):
        np.testing.assert_array_equal(a, b)
    assert sides_swapped(kp, vis, None)[2] is None


def _bone_head(model, pose: dict, bone: str) -> np.ndarray:
    """(3,) world metres: a bone's head on the mean body posed by ``pose`` (rotation vectors)."""
    import torch

    with torch.no_grad():
        out = model(torch.full((1, 6), 0.5), model.pose_from_rotvecs(pose))
    return out.bone_transforms[0, model.bone(bone), :3, 3].numpy()


def test_hand_points_turn_the_forearm_about_its_axis(body_model):
    """A forearm twisted about its own axis moves the hand's knuckles, not the elbow or the
    wrist: only the hand points see it. With them the fit puts the fingers nearer the truth
    than without; hand points that are not visible are left out (no ``hands`` cue)."""
    from avatar.fitting.body import HAND_KEYPOINTS
    from synthetic import known_body

    camera = Camera(260.0, 256.0, 300.0, 512, 512)
    pose = {"upperarm01.L": [0.0, 0.0, 1.2], "lowerarm01.L": [0.0, 1.2, 0.0]}
    data = known_body(body_model, {}, pose, camera, hands=True)
    data["wrist"] = _bone_head(body_model, pose, "wrist.L")
    args = (data["keypoints"], data["visibility"], data["mask"])
    labels = body_model.bone_labels
    hand = np.flatnonzero([labels[j].startswith(("finger", "metacarpal")) and
                           labels[j].endswith(".L") for j in body_model.vertex_bone])

    def finger_error(config):
        """The fit and the mean distance of the left hand's vertices from the truth (metres,
        both bodies centred on their wrist)."""
        fit = fit_body(body_model, *args, config)
        wrist = body_model.bone("wrist.L")
        got = fit.body_vertices[hand] - fit.bone_transforms[wrist, :3, 3]
        ref = data["vertices"][hand] - data["wrist"]
        return fit, float(np.linalg.norm(got - ref, axis=1).mean())

    with_hands, e_with = finger_error(FAST)
    without, e_without = finger_error(dataclasses.replace(FAST, w_hands=0.0))
    assert "hands" in with_hands.cues and "hands" not in without.cues
    assert e_with < e_without, (e_with, e_without)
    hidden = data["visibility"].copy()
    hidden[list(HAND_KEYPOINTS)] = 0.0
    fit = fit_body(body_model, data["keypoints"], hidden, data["mask"], FAST)
    assert "hands" not in fit.cues


def test_world_lean_is_the_torso_sides_lean_from_the_vertical():
    """sin squared of the torso's lean, from the world term's hip -> shoulder directions
    (weighted); 0 without usable sides, so the upright prior is then what it always was."""
    import torch

    from avatar.fitting.body import world_lean

    n = len(WORLD_LIMBS)
    dirs = torch.zeros(n, 3)
    weights = torch.zeros(n)
    a = np.radians(60.0)
    dirs[n - 2] = torch.tensor([0.0, np.cos(a), np.sin(a)])  # leaning towards the camera
    dirs[n - 1] = torch.tensor([0.0, np.cos(a), np.sin(a)])
    assert world_lean(None) == 0.0
    assert world_lean((None, dirs, weights)) == 0.0  # the sides unusable
    weights[n - 2] = weights[n - 1] = 1.0
    assert world_lean((None, dirs, weights)) == pytest.approx(np.sin(a) ** 2, abs=1e-6)
    dirs[n - 1] = torch.tensor([0.0, 1.0, 0.0])  # one side upright, weighted 3x
    weights[n - 1] = 3.0
    mean = (np.array([0, np.cos(a), np.sin(a)]) + 3 * np.array([0, 1, 0])) / 4
    assert world_lean((None, dirs, weights)) == pytest.approx(
        mean[2] ** 2 / (mean ** 2).sum(), abs=1e-6)

"""The scene plan: which stages run for which framing, and why the others are skipped."""

from __future__ import annotations

import numpy as np
import pytest

from avatar.config import PlanConfig
from avatar.stages.detect import FACE_MESH_FOR_POSE, POSE_LANDMARKS, Face, Person, face_person
from avatar.stages.plan import plan_scene

ALL = frozenset({"body_network", "face", "face_detail"})
IDX = {n: i for i, n in enumerate(POSE_LANDMARKS)}


def _person(visible, face_height=None, landmarks=True, source="pose", back=False):
    kp = np.zeros((33, 2), np.float32)
    vis = np.zeros(33, np.float32)
    layout = {"nose": (100, 40), "left_shoulder": (130, 90), "right_shoulder": (70, 90),
              "left_hip": (120, 200), "right_hip": (80, 200), "left_knee": (120, 300),
              "right_knee": (80, 300)}
    for name in visible:
        kp[IDX[name]] = layout[name]
        vis[IDX[name]] = 1.0
    if back:
        kp[[IDX["left_shoulder"], IDX["right_shoulder"]]] = kp[[IDX["right_shoulder"],
                                                                IDX["left_shoulder"]]]
    face = None
    if face_height is not None:
        face = Face(box=np.array([80, 20, 120, 20 + face_height], np.float32), score=0.9,
                    landmarks=np.zeros((478, 3), np.float32) if landmarks else None)
    return Person(keypoints=kp, visibility=vis, mask=np.ones((400, 200), bool),
                  box=np.array([0, 0, 200, 400], np.float32), prominence=1.0, face=face,
                  source=source)


def _stages(plan):
    return {s.name: s for s in plan.stages}


FULL = ("nose", "left_shoulder", "right_shoulder", "left_hip", "right_hip", "left_knee",
        "right_knee")


def test_full_body_front_runs_everything():
    plan = plan_scene(_person(FULL, face_height=100), (400, 200), available=ALL)
    st = _stages(plan)
    assert plan.framing == "full_body" and plan.view == "front"
    assert st["body_network"].run and st["face"].run and st["face_detail"].run


def test_small_face_skips_detail_only():
    st = _stages(plan_scene(_person(FULL, face_height=40), (400, 200), available=ALL))
    assert st["face"].run and not st["face_detail"].run
    assert "under 80 px" in st["face_detail"].reason


def test_back_view_skips_the_face_stages():
    plan = plan_scene(_person(FULL, back=True), (400, 200), available=ALL)
    st = _stages(plan)
    assert plan.view == "back"
    assert not st["face"].run and st["face"].reason == "back view: the face is not visible"
    assert not st["face_detail"].run and st["body_network"].run


def test_close_up_skips_the_body_network():
    plan = plan_scene(_person(("nose",), face_height=200), (400, 200), available=ALL)
    st = _stages(plan)
    assert plan.framing == "face_closeup"
    assert not st["body_network"].run and st["face"].run and st["face_detail"].run


def test_the_hair_stage_runs_where_the_fitted_body_is_the_surface():
    full = _stages(plan_scene(_person(FULL, face_height=100), (400, 200), available=ALL))
    assert not full["hair"].run
    assert full["hair"].reason == "the body network reconstructs the head and hair"
    close = _stages(plan_scene(_person(("nose",), face_height=200), (400, 200), available=ALL))
    assert close["hair"].run and "the face model's skull" in close["hair"].reason
    back = _stages(plan_scene(_person(FULL, back=True), (400, 200),
                              available=ALL - {"body_network"}))
    assert back["hair"].run and "the body's skull" in back["hair"].reason
    off = _stages(plan_scene(_person(("nose",), face_height=200), (400, 200), available=ALL,
                             disabled=frozenset({"hair"})))
    assert not off["hair"].run and off["hair"].reason == "switched off in the configuration"


def test_a_face_only_person_is_a_close_up():
    plan = plan_scene(_person(("nose",), face_height=30, source="face"), (400, 200),
                      available=ALL)
    assert plan.framing == "face_closeup"


@pytest.mark.parametrize("available, disabled, landmarks, reason", [
    (ALL - {"face", "face_detail"}, frozenset(), True,
     "no face model is installed in this release"),
    (ALL, frozenset({"face", "face_detail"}), True, "switched off in the configuration"),
    (ALL, frozenset(), False, "the face mesh found no landmarks on the detected face"),
])
def test_face_skip_reasons(available, disabled, landmarks, reason):
    st = _stages(plan_scene(_person(FULL, face_height=100, landmarks=landmarks), (400, 200),
                            available=available, disabled=disabled))
    assert not st["face"].run and st["face"].reason == reason
    assert not st["face_detail"].run


def test_detail_not_installed():
    st = _stages(plan_scene(_person(FULL, face_height=100), (400, 200), PlanConfig(),
                            available=ALL - {"face_detail"}))
    assert st["face"].run and not st["face_detail"].run
    assert st["face_detail"].reason == "no face detail network is installed in this release"


def test_face_person_keypoints_come_from_the_face_mesh():
    lm = np.zeros((478, 3), np.float32)
    lm[:, 0] = np.arange(478)
    lm[:, 1] = 50
    face = Face(box=np.array([10, 10, 60, 60], np.float32), score=0.0, landmarks=lm)
    mask = np.zeros((100, 500), bool)
    mask[30:90, 200:480] = True
    person = face_person(face, mask, (100, 500))
    for pose_i, mesh_i in FACE_MESH_FOR_POSE.items():
        if mesh_i < 500:
            assert person.keypoints[pose_i, 0] == mesh_i
    assert person.visibility[IDX["left_shoulder"]] == 0
    assert person.source == "face" and person.face is face
    assert person.mask.any()


@pytest.mark.parametrize("keypoints, face_height, framing, bust", [
    (FULL, 100, "auto", False), (("nose", "left_shoulder", "right_shoulder"), 60, "auto", True),
    (("nose",), 200, "auto", True), (("nose",), 200, "full", False), (FULL, 100, "bust", True),
])
def test_bust_for_portraits_and_upper_body_unless_asked(keypoints, face_height, framing, bust):
    plan = plan_scene(_person(keypoints, face_height=face_height), (400, 200),
                      PlanConfig(framing=framing), available=ALL)
    st = _stages(plan)
    assert st["bust"].run == bust
    if framing == "bust" and plan.framing == "full_body":
        assert not st["body_network"].run and "--framing bust" in st["body_network"].reason
    if bust and framing == "auto":
        assert "--framing full" in st["bust"].reason


def test_unknown_framing_is_a_config_error():
    from avatar.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown framing 'torso': choose one of auto, bust, "
                       "full"):
        PlanConfig(framing="torso")


def test_a_close_ups_fit_is_shorter_with_a_robust_cover_and_held_unseen_limbs():
    from avatar.config import FitConfig
    from avatar.stages.plan import CLOSEUP_FIT, fit_config

    config = FitConfig()
    close = fit_config(plan_scene(_person(("nose",), face_height=200), (400, 200),
                                  available=ALL), config)
    assert close.silhouette_cover_rho == config.closeup_cover_rho == 0.1
    assert close.unseen_limb_prior == config.closeup_unseen_limb_prior == 25.0
    assert close.iterations_full == min(config.iterations_full, CLOSEUP_FIT["iterations_full"])
    full = fit_config(plan_scene(_person(FULL, face_height=100), (400, 200), available=ALL),
                      config)
    assert full == config  # a full body's fit as configured: squared cover, no held limbs
    assert full.silhouette_cover_rho is None and full.unseen_limb_prior == 0.0

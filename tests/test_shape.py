"""The body's shape before the fit: the silhouette's widths (analytic cases), the shape
network's input and export, and the fit started from given phenotypes."""

from __future__ import annotations

import numpy as np
import pytest

from avatar.body.shape import (LIMB_STATIONS, SILHOUETTE_FEATURES, TORSO_STATIONS, WIDTH_LIMBS,
                               estimate_phenotypes, network_input, silhouette_features)


def _upright(torso_px: float = 100.0):
    """Landmarks of a person standing straight (shoulders at y=100, hips at y=100+torso_px),
    arms hanging 60 px from the centre line, legs 20 px from it; every landmark seen."""
    kp = np.zeros((33, 2))
    cx, top = 200.0, 100.0
    kp[:, 0], kp[:, 1] = cx, top - 30  # the face's landmarks above the shoulders
    for side, sign in ((0, -1), (1, 1)):
        kp[11 + side] = (cx + sign * 40, top)
        kp[13 + side] = (cx + sign * 60, top + 0.6 * torso_px)
        kp[15 + side] = (cx + sign * 60, top + 1.2 * torso_px)
        kp[23 + side] = (cx + sign * 20, top + torso_px)
        kp[25 + side] = (cx + sign * 20, top + 1.6 * torso_px)
        kp[27 + side] = (cx + sign * 20, top + 2.2 * torso_px)
    return kp, np.ones(33)


def test_a_rectangle_torso_has_its_width_in_torso_lengths():
    kp, vis = _upright(100.0)
    mask = np.zeros((500, 400), bool)
    mask[90:211, 170:231] = True  # a 61 px wide torso from above the shoulders to below the hips
    f = silhouette_features(kp, vis, mask)
    assert f.shape == (SILHOUETTE_FEATURES,)
    np.testing.assert_allclose(f[:6], 0.61, atol=0.011)  # stations 0 .. 1.0 lie inside
    assert f[6] == 0.0  # station 1.2 (y = 220) is below the rectangle
    at = len(TORSO_STATIONS)
    per = len(LIMB_STATIONS) + 1
    # the upper arms' stations lie outside the mask (the arms are 60 px out): width 0, seen
    for k in range(len(WIDTH_LIMBS)):
        assert f[at + k * per + len(LIMB_STATIONS)] == 1.0
    assert f[-2] == pytest.approx(mask.sum() / 100.0 ** 2)
    assert f[-1] == pytest.approx(121 / 100.0)


def test_widths_do_not_depend_on_the_resolution():
    kp, vis = _upright(100.0)
    mask = np.zeros((500, 400), bool)
    mask[90:211, 170:231] = True
    big = np.repeat(np.repeat(mask, 2, axis=0), 2, axis=1)
    f1 = silhouette_features(kp, vis, mask)
    f2 = silhouette_features(kp * 2 + 0.5, vis, big)
    np.testing.assert_allclose(f1[:6], f2[:6], atol=0.011)


def test_a_limb_across_the_image_is_measured_across_itself():
    """A diagonal thigh 30 px thick: its width is read perpendicular to it, not along a row."""
    kp, vis = _upright(100.0)
    kp[25] = kp[23] + np.array([80.0, 80.0])  # the left thigh at 45 degrees
    yy, xx = np.mgrid[0:500, 0:400]
    a, b = kp[23], kp[25]
    d = (b - a) / np.linalg.norm(b - a)
    rel = np.stack((xx - a[0], yy - a[1]), axis=-1)
    along = rel @ d
    across = np.abs(rel @ np.array([-d[1], d[0]]))
    mask = (along > -5) & (along < np.linalg.norm(b - a) + 5) & (across <= 15)
    f = silhouette_features(kp, vis, mask)
    at = len(TORSO_STATIONS) + WIDTH_LIMBS.index((23, 25)) * (len(LIMB_STATIONS) + 1)
    np.testing.assert_allclose(f[at:at + len(LIMB_STATIONS)], 0.31, atol=0.02)


def test_unseen_limbs_and_an_unseen_torso():
    kp, vis = _upright()
    mask = np.zeros((500, 400), bool)
    mask[90:211, 170:231] = True
    vis[[13, 15]] = 0.0  # the left arm's elbow and wrist
    f = silhouette_features(kp, vis, mask)
    per = len(LIMB_STATIONS) + 1
    for limb in ((11, 13), (13, 15)):
        at = len(TORSO_STATIONS) + WIDTH_LIMBS.index(limb) * per
        assert not f[at:at + per].any()
    vis[23] = 0.0  # a hip: no torso, no features
    assert not silhouette_features(kp, vis, mask).any()
    assert not silhouette_features(kp, np.ones(33), np.zeros((500, 400), bool)).any()
    assert not silhouette_features(np.full((33, 2), np.nan), np.ones(33), mask).any()


def test_network_input_layout():
    kp, vis = _upright()
    mask = np.zeros((500, 400), bool)
    mask[90:211, 170:231] = True
    f = silhouette_features(kp, vis, mask)
    world = np.zeros((33, 3))
    world[11], world[13] = (0.2, 0.5, 0.0), (0.2, 0.2, 0.4)  # the left upper arm: 0.5 m
    x = network_input(kp[None], world[None], f[None])
    from avatar.body.lift import LIMB_LANDMARKS
    from avatar.models.shape import ShapeConfig

    assert x.shape == (1, ShapeConfig().inputs) and x.dtype == np.float32
    np.testing.assert_array_equal(x[0, :SILHOUETTE_FEATURES], f)
    lengths = x[0, SILHOUETTE_FEATURES:]
    arm = LIMB_LANDMARKS.index((11, 13))
    assert lengths[arm] == pytest.approx(0.5)
    # in the photo the upper arm runs from (160, 100) to (140, 160): over a 100 px torso
    assert lengths[len(LIMB_LANDMARKS) + arm] == pytest.approx(np.hypot(20, 60) / 100.0)


def test_no_estimate_without_network_or_world_landmarks():
    kp, vis = _upright()
    mask = np.ones((500, 400), bool)
    assert estimate_phenotypes(kp, vis, np.zeros((33, 3)), mask, network=None) is None
    assert estimate_phenotypes(kp, vis, None, mask) is None
    assert estimate_phenotypes(kp, vis, np.full((33, 3), np.nan), mask) is None
    assert estimate_phenotypes(kp, vis, np.zeros((33, 3)), mask, network="no_such") is None


def test_onnx_matches_torch(tmp_path):
    import torch

    from avatar.body.shape import OnnxShapeNetwork
    from avatar.models.shape import ShapeConfig, ShapeNet, export_onnx

    torch.manual_seed(0)
    net = ShapeNet(ShapeConfig())
    torch.nn.init.normal_(net.head.weight, std=0.1)
    net.set_standardisation(torch.randn(50, ShapeConfig().inputs) * 3 + 1)
    net.eval()
    export_onnx(net, tmp_path / "s.onnx")
    x = np.random.default_rng(1).normal(size=(4, ShapeConfig().inputs)).astype(np.float32)
    with torch.no_grad():
        ref = net(torch.from_numpy(x)).numpy()
    out = OnnxShapeNetwork(tmp_path / "s.onnx")(x)
    np.testing.assert_allclose(out, ref, atol=1e-5)
    assert ((out > 0) & (out < 1)).all()


def test_the_fit_starts_from_given_phenotypes(body_model):
    """With the true phenotypes given and a strong shape prior the fit keeps them; without,
    it starts at 0.5; a wrong length is refused."""
    import dataclasses

    from avatar.body.model import PHENOTYPES
    from avatar.config import FitConfig
    from avatar.fitting.body import fit_body
    from avatar.geometry.camera import Camera
    from synthetic import known_body  # tests/synthetic.py

    phen = {"gender": 0.9, "age": 0.7, "muscle": 0.3, "weight": 0.8, "height": 0.2,
            "proportions": 0.6}
    data = known_body(body_model, phen, {}, Camera(260.0, 256.0, 300.0, 512, 512))
    fast = FitConfig(iterations_camera=10, iterations_full=5, iterations_offsets=0)
    true = np.array([phen[n] for n in PHENOTYPES])
    held = dataclasses.replace(fast, w_shape_estimate=1e4)
    fit = fit_body(body_model, data["keypoints"], data["visibility"], data["mask"], held,
                   phenotypes=true)
    np.testing.assert_allclose([fit.phenotypes[n] for n in PHENOTYPES], true, atol=0.02)
    assert "phenotypes" in fit.cues
    plain = fit_body(body_model, data["keypoints"], data["visibility"], data["mask"],
                     dataclasses.replace(fast, iterations_full=0))
    np.testing.assert_allclose(list(plain.phenotypes.values()), 0.5)
    assert "phenotypes" not in plain.cues
    with pytest.raises(ValueError, match="one per phenotype"):
        fit_body(body_model, data["keypoints"], data["visibility"], data["mask"], fast,
                 phenotypes=np.ones(4))

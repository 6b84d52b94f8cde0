"""The body fit against known Anny bodies: reprojection, recovery, determinism, robustness."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from avatar.config import FitConfig
from avatar.errors import FitError
from avatar.geometry.camera import Camera
from avatar.fitting.body import fit_body
from synthetic import known_body  # tests/synthetic.py

CAMERA = Camera(260.0, 256.0, 300.0, 512, 512)
POSED = ({"gender": 0.9, "weight": 0.3, "height": 0.7},
         {"upperarm01.L": [0, 0.6, 0.3], "lowerleg01.R": [0.5, 0, 0], "upperleg01.R": [-0.4, 0, 0]})
FAST = FitConfig(iterations_camera=25, iterations_full=60, iterations_offsets=20)


@pytest.fixture(scope="module")
def posed(body_model):
    return known_body(body_model, *POSED, CAMERA)


def _image_plane_error_m(fit, truth):
    """Mean distance in the image plane (metres at the true scale) between fitted and true vertices."""
    return float(np.linalg.norm(fit.camera.project(fit.vertices) - CAMERA.project(truth),
                                axis=1).mean() / CAMERA.scale)


def test_fit_reprojects_and_recovers_a_known_body(body_model, posed):
    fit = fit_body(body_model, posed["keypoints"], posed["visibility"], posed["mask"], FAST)
    err = fit.keypoint_error()
    assert err["count"] >= 15
    assert err["median_px"] < 4.0  # body is ~450 px tall
    assert _image_plane_error_m(fit, posed["vertices"]) < 0.02
    centred = lambda v: v - v.mean(axis=0)  # noqa: E731
    v2v = np.linalg.norm(centred(fit.vertices) - centred(posed["vertices"]), axis=1).mean()
    assert v2v < 0.10  # depth is ambiguous in one view: a loose bound in 3D
    assert np.isfinite(fit.vertices).all()
    assert set(fit.phenotypes) == {"gender", "age", "muscle", "weight", "height", "proportions"}
    assert all(0.0 <= v <= 1.0 for v in fit.phenotypes.values())


def test_fit_is_deterministic_for_a_seed(body_model, posed):
    a = fit_body(body_model, posed["keypoints"], posed["visibility"], posed["mask"], FAST)
    b = fit_body(body_model, posed["keypoints"], posed["visibility"], posed["mask"], FAST)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    assert a.camera == b.camera


def test_truncated_person_constrains_nothing_out_of_frame(body_model):
    camera = Camera(700.0, 256.0, 474.0, 512, 512)  # head to hips in frame, legs below it
    data = known_body(body_model, {}, {}, camera)
    assert data["visibility"][25:].sum() == 0  # knees, ankles, feet out of frame
    # With half the body out of frame the fit settles slowly (the keypoint error after 60-170
    # steps ranges over 2-15 px with the step count); 200 steps settle it.
    config = dataclasses.replace(FAST, iterations_full=200)
    fit = fit_body(body_model, data["keypoints"], data["visibility"], data["mask"], config)
    assert np.isfinite(fit.vertices).all()
    assert fit.keypoint_error()["median_px"] < 8.0


def test_back_view_is_detected_from_the_shoulders(body_model):
    data = known_body(body_model, {}, {"root": [0, 0, np.pi]}, CAMERA)
    fit = fit_body(body_model, data["keypoints"], data["visibility"], data["mask"], FAST)
    assert fit.facing == "back"
    assert fit.keypoint_error()["median_px"] < 5.0


def test_too_few_keypoints_is_a_clear_error(body_model, posed):
    vis = np.zeros(33, np.float32)
    vis[[11, 12]] = 1.0
    with pytest.raises(FitError, match=r"only 2 body keypoints are visible; at least 3"):
        fit_body(body_model, posed["keypoints"], vis, posed["mask"], FAST)


def test_degenerate_keypoints_stay_finite(body_model):
    kp = np.full((33, 2), 100.0, np.float32)  # every landmark on one pixel
    vis = np.ones(33, np.float32)
    mask = np.zeros((256, 256), bool)
    fit = fit_body(body_model, kp, vis, mask, FAST)
    assert np.isfinite(fit.vertices).all()


def test_offsets_stay_within_their_bounds(body_model, posed):
    cfg = dataclasses.replace(FAST, max_offset=0.03, max_inset=0.01)
    mask = posed["mask"].copy()
    mask[:, :] = np.roll(mask, 0) | np.roll(mask, 12, axis=1) | np.roll(mask, -12, axis=1)  # "clothes"
    fit = fit_body(body_model, posed["keypoints"], posed["visibility"], mask, cfg)
    assert fit.offsets.max() <= 0.03 + 1e-6 and fit.offsets.min() >= -0.01 - 1e-6
    assert fit.offsets.max() > 0.005  # the wider silhouette was filled


@pytest.mark.slow
def test_stress_random_bodies_never_produce_non_finite_values(body_model):
    rng = np.random.default_rng(0)
    names = ["upperarm01.L", "upperarm01.R", "lowerarm01.L", "lowerarm01.R", "upperleg01.L",
             "upperleg01.R", "lowerleg01.L", "lowerleg01.R", "spine02", "head"]
    for trial in range(40):
        phen = {n: float(rng.choice([0.0, 1.0, rng.uniform()])) for n in
                ("gender", "age", "muscle", "weight", "height", "proportions")}
        pose = {n: rng.normal(0, 0.8, 3).tolist() for n in names}
        pose["root"] = [0, 0, float(rng.uniform(-np.pi, np.pi))]
        cam = Camera(float(rng.uniform(80, 900)), float(rng.uniform(0, 512)),
                     float(rng.uniform(0, 512)), 512, 512)
        data = known_body(body_model, phen, pose, cam, hands=True)
        hands = [17, 18, 19, 20]  # the hand points, good or broken as the other cues
        data["keypoints"][hands] = {0: data["keypoints"][hands], 1: np.nan, 2: np.inf,
                                    3: rng.uniform(-1e4, 1e4, (4, 2))}[trial % 4]
        body_seen = np.delete(data["visibility"], hands) > 0  # hands alone place no body
        if body_seen.sum() < 3:
            with pytest.raises(FitError):
                fit_body(body_model, data["keypoints"], data["visibility"], data["mask"], FAST)
            continue
        fit = fit_body(body_model, data["keypoints"], data["visibility"], data["mask"], FAST,
                       **_random_cues(rng, trial))
        assert np.isfinite(fit.vertices).all(), trial


def _random_cues(rng, trial: int) -> dict:
    """The fit's optional cues as detection gives them, good and broken: limb directions
    (14, 3) (unit, NaN or Inf rows, all missing) and face landmarks (478, 3)."""
    kind = trial % 4
    directions = rng.normal(size=(14, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    face = rng.uniform(0, 512, (478, 3)).astype(np.float32)
    if kind == 1:
        directions[rng.random(14) < 0.4] = np.nan
        face[:] = np.nan
    elif kind == 2:
        directions[rng.random(14) < 0.4] = np.inf
        face[rng.random(478) < 0.5] = -np.inf
    return {} if kind == 3 else {"limb_directions": directions.astype(np.float32),
                                 "face_landmarks": face}


@pytest.mark.slow
@pytest.mark.parametrize("case,root", list(enumerate([[0, 0, np.pi], [np.pi / 2, 0, 0],
                                                       [-np.pi / 2, 0, 0], [np.pi, 0, 0]])),
                         ids=["back", "lying", "lying-face-down", "upside-down"])
def test_back_views_and_people_lying_or_upside_down_fit_to_finite_bodies(body_model, case,
                                                                         root):
    data = known_body(body_model, {}, {"root": root}, CAMERA)
    rng = np.random.default_rng(1)
    for trial in (case, case + 1):  # two of the four cue kinds per case, all four over the cases
        fit = fit_body(body_model, data["keypoints"], data["visibility"], data["mask"], FAST,
                       **_random_cues(rng, trial))
        assert np.isfinite(fit.vertices).all() and np.isfinite(fit.bone_transforms).all()


@pytest.mark.parametrize("yaw,facing", [(np.pi / 2, "right"), (-np.pi / 2, "left")])
def test_profile_view_starts_from_the_right_side(body_model, yaw, facing):
    data = known_body(body_model, {}, {"root": [0, 0, yaw]}, CAMERA)
    fit = fit_body(body_model, data["keypoints"], data["visibility"], data["mask"], FAST)
    assert fit.facing == facing
    assert abs(fit.pose["root"][2] - yaw) < 0.5


def _offset_case(border: bool = False):
    """A sphere of 0.2 m seen through a disc mask of 0.23 m (a garment around a limb), the
    disc touching the photo's edge when ``border``: the offset fit's inputs."""
    import trimesh

    from avatar.fitting.body import Silhouette, uniform_laplacian
    from avatar.geometry.mesh import vertex_normals

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.2)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    camera = Camera(scale=400.0, cx=40.0 if border else 128.0, cy=128.0, width=256, height=256)
    yy, xx = np.mgrid[:256, :256]
    mask = (xx + 0.5 - camera.cx) ** 2 + (yy + 0.5 - 128) ** 2 < (0.23 * 400) ** 2
    silhouette = Silhouette(mask, 128, 400, np.random.default_rng(0))
    normals = np.asarray(vertex_normals(v, f), np.float32).astype(np.float64)
    rim = np.flatnonzero(np.abs(normals[:, 2]) < 0.5)
    return v, f, normals, rim, camera, silhouette, uniform_laplacian(f, len(v))


@pytest.mark.parametrize("border", [False, True])
def test_offset_objective_and_gradient_match_torch_autograd(border):
    """The numpy offset objective against the same terms in torch (float64, autograd):
    grid_sample's bilinear read with border padding, the outline's nearest vertices, the
    uniform Laplacian, the size term."""
    import torch
    import torch.nn.functional as F

    from avatar.fitting.body import offsets_objective

    v, f, normals, rim, camera, sil, lap = _offset_case(border)
    config = FitConfig()
    raw = np.random.default_rng(1).normal(-0.5, 1.5, len(v))
    loss, grad, _ = offsets_objective(raw, v, normals, rim, camera, sil, lap, config)

    t_raw = torch.tensor(raw, requires_grad=True)
    lo, hi = -config.max_inset, config.max_offset
    off = lo + (hi - lo) * torch.sigmoid(t_raw)
    r = torch.from_numpy(rim)
    p = torch.from_numpy(v)[r] + off[r, None] * torch.from_numpy(normals)[r]
    uv = torch.stack((camera.scale * p[:, 0] + camera.cx, -camera.scale * p[:, 1] + camera.cy), 1)
    sh, sw = sil.size
    small = uv * sil.factor
    inside = ((small[:, 0] >= 0) & (small[:, 0] <= sw) & (small[:, 1] >= 0)
              & (small[:, 1] <= sh)).double()
    grid = torch.stack((small[:, 0] / sw * 2 - 1, small[:, 1] / sh * 2 - 1), dim=1)
    dist = F.grid_sample(torch.from_numpy(sil.outside).double()[None, None], grid[None, None], mode="bilinear",
                         padding_mode="border", align_corners=False)[0, 0, 0]
    outside = (inside * (dist / (sil.factor * sil.scale_px)) ** 2).sum() / (inside.sum() + 1)
    from scipy.spatial import cKDTree

    pixels = torch.from_numpy(sil.pixels).double()
    nearest = torch.from_numpy(cKDTree(uv.detach().numpy()).query(pixels.numpy())[1])
    cover = ((pixels - uv[nearest]) ** 2).sum(dim=1).mean() / sil.scale_px ** 2
    smooth = (torch.from_numpy(lap.toarray()) @ off).pow(2).mean() / 0.002 ** 2
    total = (config.w_offset_silhouette * (outside + cover) * 100.0
             + config.w_offset_smooth * smooth + config.w_offset_size * (off / 0.01).pow(2).mean())
    total.backward()
    assert float(inside.sum()) < len(rim) or not border  # the border case clips some points
    np.testing.assert_allclose(loss, float(total.detach()), rtol=1e-12)
    np.testing.assert_allclose(grad, t_raw.grad.numpy(), rtol=0, atol=1e-12 * np.abs(grad).max())


def test_offset_fit_fills_the_silhouette_within_its_bounds():
    """The sphere grows to the disc: its rim's offsets approach 0.03 m, none beyond the
    bounds; the same inputs give the same offsets."""
    from avatar.fitting.body import fit_offsets

    v, f, normals, rim, camera, sil, _ = _offset_case()
    config = FitConfig(iterations_offsets=60)
    off = fit_offsets(v, f, camera, sil, config)
    assert off.dtype == np.float32 and off.shape == (len(v),)
    assert off.min() >= -config.max_inset - 1e-6 and off.max() <= config.max_offset + 1e-6
    assert 0.015 < float(np.median(off[rim])) < 0.045
    np.testing.assert_array_equal(off, fit_offsets(v, f, camera, sil, config))


def test_robust_cover_is_squared_near_and_bounded_far():
    """The coverage term's Geman-McClure form: the squared term for outline points near the
    body, at most ``rho^2`` each however far, and its gradient that of the value."""
    from avatar.fitting.body import Silhouette

    mask = np.zeros((200, 200), bool)
    mask[50:150, 50:150] = True
    uv = np.stack(np.meshgrid(np.linspace(52, 148, 25), np.linspace(52, 148, 25)), -1)
    uv = uv.reshape(-1, 2).astype(np.float64)
    squared = Silhouette(mask, 200, 300, np.random.default_rng(0))
    robust = Silhouette(mask, 200, 300, np.random.default_rng(0), cover_rho=0.5)
    near = (squared.terms(uv)[1], robust.terms(uv)[1])
    assert near[1] == pytest.approx(near[0], rel=0.01)  # 0.5 of the photo: ~squared
    tight = Silhouette(mask, 200, 300, np.random.default_rng(0), cover_rho=0.01)
    far = uv * 0.2  # the body in a corner, the outline up to 0.7 of the photo away
    assert tight.terms(far)[1] <= 0.01 ** 2
    assert squared.terms(far)[1] > 100 * tight.terms(far)[1]
    rng = np.random.default_rng(1)
    base = far + rng.normal(0, 0.3, far.shape)
    outside, cover, grad = tight.terms(base)
    for i in rng.choice(len(base), 8, replace=False):
        for axis in (0, 1):
            plus, minus = base.copy(), base.copy()
            plus[i, axis] += 1e-4
            minus[i, axis] -= 1e-4
            num = (sum(tight.terms(plus)[:2]) - sum(tight.terms(minus)[:2])) / 2e-4
            assert grad[i, axis] == pytest.approx(num, rel=1e-4, abs=1e-12)
    assert np.isfinite(cover) and np.isfinite(outside)


def test_a_portraits_unseen_arms_stay_down_beside_a_bleeding_mask(body_model):
    """A close-up (head and shoulders, no elbow in frame) whose mask bleeds into the background
    beside the neck: the close-up fit's robust coverage term and unseen-limb prior keep the
    clavicles and upper arms near rest instead of lifting them into wings towards the bleed."""
    from avatar.fitting.body import FITTED_BONES, RELAXED_POSE

    camera = Camera(1400.0, 256.0, 1068.0, 512, 512)  # the nose at 200 px, the shoulders at 440
    data = known_body(body_model, {}, {}, camera)
    assert data["visibility"][13:17].sum() == 0  # elbows and wrists below the frame
    assert data["visibility"][11:13].all()
    mask = data["mask"].copy()
    mask[380:, :] = True  # the segmentation takes the background beside the neck
    clavicles = [n for n in FITTED_BONES if n.startswith("clavicle")]
    config = dataclasses.replace(FAST, iterations_full=40, iterations_offsets=0)
    closeup = dataclasses.replace(config, silhouette_cover_rho=config.closeup_cover_rho,
                                  unseen_limb_prior=config.closeup_unseen_limb_prior)
    lifted, arms = {}, {}
    for name, cfg in (("old", config), ("new", closeup)):
        fit = fit_body(body_model, data["keypoints"], data["visibility"], mask, cfg)
        lifted[name] = max(float(np.abs(fit.pose[n]).max()) for n in clavicles)
        arms[name] = max(float(np.abs(np.subtract(fit.pose[n], RELAXED_POSE[n])).max())
                         for n in RELAXED_POSE)
        held = set(fit.held)
    # the arms below the frame are held; the clavicles, whose shoulders are seen, are not
    assert {"upperarm01.L", "upperarm01.R", "lowerarm01.L", "lowerarm01.R"} <= held
    assert not held & set(clavicles)
    # measured: the upper arms 0.33 -> 0.02 rad from the relaxed pose, the clavicles (their
    # shoulders are seen: not held) 0.12 -> 0.06 rad
    assert arms["old"] > 0.2 and arms["new"] < 0.05
    assert lifted["new"] < 0.75 * lifted["old"]

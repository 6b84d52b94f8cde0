"""The body model in numpy (avatar.body.arrays) against Anny's own torch forward pass, its
derivatives against central differences, its cache file, and the body fit's objective."""

from __future__ import annotations

import math

import numpy as np
import pytest

from avatar.body.arrays import (KEYS, PHENOTYPES, RestState, arrays_path, as_arrays,
                                export_arrays, load_body_arrays)
from avatar.errors import DependencyError
from avatar.geometry.rotations import rodrigues_with_derivative


@pytest.fixture(scope="module")
def arrays(body_model):
    return as_arrays(body_model)


def _one(rest: RestState) -> RestState:
    return RestState(*(x[0] for x in rest.fields()))


def test_rest_and_pose_match_anny(body_model, arrays):
    """Random shapes and poses of every bone: the numpy body equals BodyModel.forward (anny,
    float32) to float32 rounding (0.02 mm), at every vertex, keypoint and bone."""
    import torch

    from avatar.geometry.rotations import rotvec_to_matrix

    rng = np.random.default_rng(0)
    full = arrays.sampled(None)
    for _ in range(3):
        p = rng.uniform(0.02, 0.98, (1, len(PHENOTYPES)))
        rv = rng.normal(0.0, 0.4, (body_model.num_bones, 3))
        pose = body_model.identity_pose()
        pose[0, :, :3, :3] = rotvec_to_matrix(torch.from_numpy(rv)).float()
        with torch.no_grad():
            ref = body_model(torch.from_numpy(p).float(), pose)
        out, _ = full.posed(_one(full.rest(p)), pose[0, :, :3, :3].double().numpy())
        for got, want in ((out.vertices, ref.vertices), (out.keypoints, ref.keypoints),
                          (out.bone_transforms, ref.bone_transforms),
                          (out.rest_bone_transforms, ref.rest_bone_transforms)):
            np.testing.assert_allclose(got, want[0].double().numpy(), rtol=0, atol=2e-5)


def test_phenotype_coefficients_match_anny_at_the_anchors(body_model, arrays):
    """The piecewise-linear phenotype weights at and between anny's anchors, the range's ends
    included (clamped, not extrapolated)."""
    import torch

    a = body_model.anny
    values = np.array([0.0, 0.25, 1.0 / 3.0, 0.5, 2.0 / 3.0, 0.9, 1.0])
    p = np.stack([np.roll(values, k)[:len(PHENOTYPES)] for k in range(len(values))])
    kwargs = {n: torch.from_numpy(p[:, i]).float() for i, n in enumerate(PHENOTYPES)}
    phen = a._parse_parameter_kwargs(kwargs, a.phenotype_labels, 0.5, "phenotype_kwargs")
    none = a._parse_parameter_kwargs(None, a.local_change_labels, 0.0, "local")
    facial = a._parse_parameter_kwargs(None, a.facial_action_labels, 0.0, "facial")
    want = a._get_phenotype_blendshape_coefficients(phen, none, facial).double().numpy()
    np.testing.assert_allclose(arrays.coefficients(p), want, rtol=0, atol=1e-6)


def test_pose_gradients_match_central_differences(arrays):
    """posed_backward through the kinematic chain, the skinning and the keypoints (every
    output weighted at random) against central differences of the forward pass, for the
    rotation vectors of every bone and for the phenotypes (through the rest expansion)."""
    rng = np.random.default_rng(1)
    sampled = arrays.sampled(np.sort(rng.choice(arrays.num_vertices, 300, replace=False)))
    p = rng.uniform(0.1, 0.9, len(PHENOTYPES))
    linear = sampled.linearised(p)
    rv = rng.normal(0.0, 0.4, (arrays.num_bones, 3))
    weights = [rng.normal(size=s) for s in ((300, 3), (len(arrays.keypoint_labels), 3),
                                            (arrays.num_bones, 4, 4), (arrays.num_bones, 4, 4))]

    def value(rv, p):
        out, _ = sampled.posed(linear(p), rodrigues_with_derivative(rv)[0])
        return sum(float((w * x).sum()) for w, x in zip(weights, (
            out.vertices, out.keypoints, out.bone_transforms, out.rest_bone_transforms)))

    r, dr = rodrigues_with_derivative(rv)
    _, saved = sampled.posed(linear(p), r)
    g_deltas, g_rest = sampled.posed_backward(saved, *weights)
    g_rv = np.einsum("jab,jiab->ji", g_deltas, dr)
    g_p = linear.backward(g_rest)
    eps = 1e-6
    for j in (0, 1, 5, 20, 50, 80, arrays.num_bones - 1):
        for i in range(3):
            e = np.zeros_like(rv)
            e[j, i] = eps
            num = (value(rv + e, p) - value(rv - e, p)) / (2 * eps)
            assert abs(g_rv[j, i] - num) <= 1e-6 * max(1.0, abs(num)), (j, i)
    for i in range(len(PHENOTYPES)):
        e = np.zeros(len(PHENOTYPES))
        e[i] = eps
        num = (value(rv, p + e) - value(rv, p - e)) / (2 * eps)
        assert abs(g_p[i] - num) <= 1e-6 * max(1.0, abs(num)), i


def test_the_rest_expansion_is_exact_at_its_origin_and_first_order_away(arrays):
    """The fit's rest body between re-expansions: equal to the rest body at its origin, its
    error falling with the square of the step away from it. Anny interpolates its blend
    shapes piecewise linearly between anchor phenotypes (age 0, 1/3, 2/3, 1, ...): at a kink
    the expansion is first-order wrong, so the origin lies clear of them."""
    sampled = arrays.sampled(np.arange(0, arrays.num_vertices, 37))
    p0 = np.array([0.3, 0.45, 0.55, 0.6, 0.4, 0.45])
    linear = sampled.linearised(p0)
    for got, want in zip(linear(p0).fields(), _one(sampled.rest(p0[None])).fields()):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    r, _ = rodrigues_with_derivative(np.random.default_rng(2).normal(0, 0.3, (arrays.num_bones, 3)))
    direction = np.array([1.0, -1.0, 1.0, 1.0, -1.0, -1.0])
    errors = []
    for step in (0.04, 0.02):
        p = p0 + step * direction
        approx, _ = sampled.posed(linear(p), r)
        exact, _ = sampled.posed(_one(sampled.rest(p[None])), r)
        errors.append(float(np.abs(approx.vertices - exact.vertices).max()))
    assert errors[0] < 1e-3  # metres, at a change of 0.04 in every phenotype
    assert errors[1] < 0.4 * errors[0]


def test_cache_file_round_trip_and_errors(body_model, tmp_path, monkeypatch):
    """The cache is written once (atomically, named by anny's version), read back equal, and
    a broken file is an error that says what to do."""
    monkeypatch.setenv("AVATAR_CACHE_DIR", str(tmp_path))
    load_body_arrays.cache_clear()
    try:
        path = arrays_path()
        assert path.parent == tmp_path and "anny" in path.name
        loaded = load_body_arrays()
        assert path.is_file() and loaded.made_cache and path.stat().st_mode & 0o777 == 0o644
        # no temporary left (the lock file stays beside the cache)
        assert sorted(p.name for p in tmp_path.iterdir()) == [path.name, path.name + ".lock"]
        want = export_arrays(body_model)
        assert set(want) == KEYS  # what a read checks is what an export writes
        for key, value in want.items():
            np.testing.assert_array_equal(loaded.data[key], value)
        assert loaded.bone_labels == body_model.bone_labels
        np.testing.assert_array_equal(loaded.limb_groups, body_model.limb_groups)
        load_body_arrays.cache_clear()
        assert not load_body_arrays().made_cache
        whole = path.read_bytes()
        for broken in (b"not an npz file", b"", whole[:len(whole) // 2]):
            path.write_bytes(broken)
            load_body_arrays.cache_clear()
            with pytest.raises(DependencyError, match="delete it and run the build again"):
                load_body_arrays()
        stale = {k: v for k, v in want.items() if k != "kp_mass"}  # a layout without one
        np.savez(path, **stale)
        load_body_arrays.cache_clear()
        with pytest.raises(DependencyError, match="missing: kp_mass"):
            load_body_arrays()
    finally:
        load_body_arrays.cache_clear()


def test_fit_objective_gradients_match_central_differences(body_model, arrays):
    """Every term of the body fit (keypoints, hand points, silhouette, pose and shape priors,
    hinges, world limb directions, the face's orientation, upright) in both stages: the
    analytic gradient of each parameter against central differences."""
    from scipy.spatial.transform import Rotation

    import avatar.fitting.body as fb
    from avatar.config import FitConfig
    from avatar.geometry.camera import Camera
    from synthetic import known_body  # tests/synthetic.py

    rng = np.random.default_rng(0)
    camera = Camera(260.0, 256.0, 300.0, 512, 512)
    data = known_body(body_model, {"gender": 0.3}, {"upperarm01.L": [0.5, 0.3, 0.2]}, camera,
                      hands=True)
    labels = arrays.keypoint_labels
    target = np.full((len(labels), 2), np.nan, np.float32)
    weight = np.zeros(len(labels), np.float32)
    for k, name in enumerate(labels):
        idx = fb.MEDIAPIPE_FOR_KEYPOINT.get(name)
        if idx is not None:
            target[k], weight[k] = data["keypoints"][idx], 1.0
    hands = np.stack([data["keypoints"][i] for i in fb.HAND_KEYPOINTS])
    dirs = rng.normal(size=(len(fb.WORLD_LIMBS), 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dirs[-2:] = [0.0, 1.0, 0.0]  # the torso upright: the upright prior leaves no lean free
    for depth_only in (False, True):
        config = FitConfig(w_face_head=1.0, world_depth_only=depth_only, unseen_limb_prior=25.0)
        if depth_only:  # and the left arm's elbow and wrist unseen: their unseen-limb prior
            weight[[labels.index("left_elbow"), labels.index("left_wrist")]] = 0.0
        # The coverage term robust (a close-up's) in the first pass, squared in the second.
        silhouette = fb.Silhouette(data["mask"], config.silhouette_size,
                                   config.silhouette_samples, rng,
                                   None if depth_only else config.closeup_cover_rho)
        world = fb.world_limbs(labels, dirs, np.ones(33), config)
        objective = fb.FitObjective(
            arrays, arrays.sampled(np.sort(rng.choice(arrays.num_vertices, 800, replace=False))),
            config, silhouette, target, weight, hands, np.full(4, 0.3, np.float32), 400.0, 512,
            world, Rotation.from_rotvec([0.1, 0.2, -0.1]).as_matrix(), np.full(6, 0.4), 0.02)
        params = {"camera": np.array([math.log(250.0), 0.5, 0.58]),
                  "root": np.array([0.5, -0.3, 0.3]),  # tilted: the upright term is active
                  "joints": rng.normal(0.0, 0.3, (len(fb.FITTED_BONES), 3)),
                  "phenotypes": rng.normal(0.0, 0.5, 6)}
        for full in (False, True):
            terms, grads = objective(params, full, 0.7)
            assert terms["upright"] > 0 and terms["world_landmarks"] > 0
            assert full == ("face_orientation" in terms and "silhouette" in terms)
            names = ("camera", "root", "joints", "phenotypes") if full else ("camera", "root")
            for name in names:
                for idx in list(np.ndindex(params[name].shape))[::3 if name == "joints" else 1]:
                    eps = 1e-6
                    plus = {k: v.copy() for k, v in params.items()}
                    minus = {k: v.copy() for k, v in params.items()}
                    plus[name][idx] += eps
                    minus[name][idx] -= eps
                    num = (sum(objective(plus, full, 0.7)[0].values())
                           - sum(objective(minus, full, 0.7)[0].values())) / (2 * eps)
                    assert abs(grads[name][idx] - num) <= 1e-4 * max(1.0, abs(num)), (name, idx)

"""Tests of the synthetic heads (avatar.synth.heads) and the NoW-style evaluation's scoring.

Fast (well under a minute on 2 cores) except the ``slow`` stress test, which runs only when
selected: ``python -m pytest tests/test_synth_head.py -m slow``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from avatar.synth import heads as sh
from avatar.geometry.mesh import mesh_checks
from avatar.geometry.subdivide import subdivide
from script_loader import load_script


@pytest.fixture(scope="module")
def head_model(body_model):
    return sh.HeadModel(body_model)


def _spec():
    """Seed 7's head with its detail switched on (a quarter of the heads have none)."""
    return dataclasses.replace(sh.sample_head(7), pores=0.0001, wrinkles=0.0004)


@pytest.fixture(scope="module")
def head(head_model):
    return sh.head_mesh(_spec(), head_model)


def _edges(faces):
    return np.concatenate((faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]))


def _finite_head(h):
    for name in ("vertices", "base_vertices", "displacement", "normals", "landmarks_3d",
                 "body_vertices", "eye_vertices", "tongue_vertices"):
        assert np.isfinite(getattr(h, name)).all(), name


def _extreme(spec, head_model):
    """Every facial action at 1, extreme local changes, the head turned far."""
    actions = tuple((a, 1.0) for a in head_model.facial_action_labels)
    local = tuple((c, 1.0 if i % 2 else -1.0) for i, c in enumerate(sh.FACE_LOCAL_CHANGES))
    pose = tuple((b, tuple(np.clip(np.asarray(rv) * 3.0, -1.2, 1.2))) for b, rv in spec.pose)
    return dataclasses.replace(spec, facial_actions=actions, local_changes=local, pose=pose,
                               phenotypes=tuple(float(i % 2) for i in range(11)),
                               pores=0.0003, wrinkles=0.001)


def test_subdivide_preserves_the_surface():
    """Midpoint subdivision of a tetrahedron: closed, 16x the faces, the same area, original
    vertices first, every new vertex the mean of two."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    faces, op = subdivide(f, 4, 2)
    sv = op @ v
    assert faces.shape == (64, 3) and sv.shape == (4 + 6 + 24, 3)
    np.testing.assert_array_equal(sv[:4], v)
    np.testing.assert_allclose(np.asarray(op.sum(axis=1)).ravel(), 1.0)
    area = lambda vv, ff: 0.5 * np.linalg.norm(np.cross(vv[ff[:, 1]] - vv[ff[:, 0]],  # noqa: E731
                                                        vv[ff[:, 2]] - vv[ff[:, 0]]), axis=1).sum()
    assert area(sv, faces) == pytest.approx(area(v, f), rel=1e-12)
    checks = mesh_checks(sv, faces)
    assert checks["watertight"] and checks["components"] == 1
    assert checks["volume_m3"] == pytest.approx(1 / 6, rel=1e-12)


def test_head_model_shares_the_body_models_topology(head_model, body_model):
    """Neutral inputs reproduce BodyModel's body (same indexing) to 0.1 mm."""
    phen, local, actions = head_model.neutral_inputs()
    with torch.no_grad():
        h = head_model(phen, local, actions, body_model.identity_pose())
        b = body_model(torch.full((1, 6), 0.5), body_model.identity_pose())
    assert h.vertices.shape == b.vertices.shape
    assert float((h.vertices - b.vertices).abs().max()) < 1e-4
    assert h.eyes.shape[:2] == (1, 2) and head_model.eye_faces.shape[0] == 2


def test_sample_head_is_deterministic_and_varied():
    a, b = sh.sample_head(11), sh.sample_head(11)
    assert a == b and a.to_json() == b.to_json()
    specs = [sh.sample_head(s) for s in range(40)]
    assert len({s.phenotypes for s in specs}) == 40
    assert {s.strength for s in specs} == set(sh.STRENGTHS)
    assert len({s.expression for s in specs}) >= 6
    for s in specs:
        assert all(0.0 <= w <= 1.0 for _, w in s.facial_actions)
        assert all(-1.0 <= w <= 1.0 for _, w in s.local_changes)
        assert all(0.0 <= p <= 1.0 for p in s.phenotypes) and len(s.phenotypes) == 11


def test_head_mesh_is_deterministic(head_model, head):
    again = sh.head_mesh(_spec(), head_model)
    for name in ("vertices", "colors", "displacement", "labels", "eye_vertices"):
        np.testing.assert_array_equal(getattr(head, name), getattr(again, name))


def test_head_mesh_shapes_dtypes_and_topology(head, head_model, body_model):
    v, f = head.vertices, head.faces
    assert v.dtype == np.float32 and v.ndim == 2 and v.shape[1] == 3
    assert f.dtype == np.int64 and f.shape[1] == 3 and f.max() < len(v)
    assert head.colors.shape == v.shape and head.colors.dtype == np.uint8
    assert head.labels.shape == (len(v),) and head.displacement.shape == (len(v),)
    assert head.displacement.dtype == np.float32 and head.normals.shape == v.shape
    np.testing.assert_allclose(np.linalg.norm(head.normals, axis=1), 1.0, atol=1e-5)
    assert head.body_vertices.shape == (body_model.num_vertices, 3)
    _finite_head(head)
    # One component, edge-manifold with one boundary loop (the neck cut), winding consistent.
    checks = mesh_checks(v, f)
    assert checks["components"] == 1 and checks["degenerate_faces"] == 0
    und, counts = np.unique(np.sort(_edges(f), axis=1), axis=0, return_counts=True)
    assert counts.max() == 2
    _, dcounts = np.unique(_edges(f), axis=0, return_counts=True)
    assert dcounts.max() == 1
    boundary = und[counts == 1]
    assert len(np.unique(boundary)) == len(boundary)  # a simple loop: each vertex twice
    # Closed by the rest of the body, the cut head is the watertight body surface again.
    closed = mesh_checks(head.body_vertices, np.concatenate(
        (head.body_faces, body_model.faces[head_model.face_label > 0])))
    assert closed["watertight"] and closed["components"] == 1


def test_landmarks_lie_on_the_surface(head, head_model):
    np.testing.assert_array_equal(head.landmarks_3d, head.vertices[head.landmark_vertices])
    np.testing.assert_array_equal(head.body_landmark_vertices,
                                  sh.body_landmark_vertices(head_model))
    np.testing.assert_array_equal(head.body_vertex[head.landmark_vertices],
                                  head.body_landmark_vertices)
    # On the body mesh the same points, up to the detail and hair offsets (< 3 mm).
    on_body = head.body_vertices[head.body_landmark_vertices]
    gap = np.linalg.norm(on_body - head.landmarks_3d, axis=1)
    assert gap.max() < 0.003
    # Anatomy on the neutral, unposed mean head: eyes above the nose above the mouth; the
    # person's left (+x) and right; outer corners outside the inner ones.
    neutral = dataclasses.replace(sh.sample_head(7), facial_actions=(), local_changes=(),
                                  pose=(), phenotypes=(0.5,) * 11)
    lm = dict(zip(sh.LANDMARKS, sh.head_mesh(neutral, head_model, levels=0).landmarks_3d))
    assert lm["left_eye_outer"][0] > lm["left_eye_inner"][0] > 0 > lm["right_eye_inner"][0] \
        > lm["right_eye_outer"][0]
    assert lm["left_mouth_corner"][0] > 0 > lm["right_mouth_corner"][0]
    assert lm["left_eye_inner"][1] > lm["nose_tip"][1] > lm["left_mouth_corner"][1]
    assert lm["nose_tip"][2] == max(p[2] for p in lm.values())


def test_displacement_is_the_detail_and_optional(head, head_model):
    moved = np.linalg.norm(head.vertices - head.base_vertices, axis=1)
    np.testing.assert_allclose(moved, np.abs(head.displacement), atol=1e-6)
    assert 0 < np.abs(head.displacement).max() < 0.003
    skin = np.isin(head.labels, (sh.SKIN, sh.BROWS))
    assert not head.displacement[~skin].any()
    flat = sh.head_mesh(dataclasses.replace(head.spec, pores=0.0, wrinkles=0.0), head_model)
    assert not flat.displacement.any()
    np.testing.assert_array_equal(flat.vertices, flat.base_vertices)
    sv, sf = head.scan()
    assert sf.max() == len(sv) - 1 and len(sf) == len(head.scan_faces)
    assert np.isin(head.labels[head.faces[head.scan_faces]], (sh.SKIN, sh.LIPS, sh.BROWS)).all()


@pytest.mark.parametrize("camera", ["ortho", "persp"])
def test_render_matches_the_projected_mesh(head, camera):
    s = sh.render_head(head, 5, size=160, camera=camera)
    h, w = s.mask.shape
    assert s.rgb.shape == (h, w, 3) and s.rgb.dtype == np.uint8 and (h, w) == (160, 160)
    assert s.normal.shape == (h, w, 3) and s.depth.dtype == np.float32
    assert np.isfinite(s.depth).all() and (s.depth[s.mask] > 0).all() and not s.depth[~s.mask].any()
    assert (s.head_mask <= s.mask).all() and s.head_mask.mean() > 0.1
    # The head's vertices land on the mask (all but the silhouette's antialiased rim).
    uv = s.camera.project(head.vertices)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    px = uv[inside].astype(int)
    assert s.mask[px[:, 1], px[:, 0]].mean() > 0.99
    assert s.head_mask[px[:, 1], px[:, 0]].mean() > 0.97
    # And the head's pixels lie within the projected head's bounding box.
    rows, cols = np.nonzero(s.head_mask)
    lo, hi = uv[inside].min(axis=0), uv[inside].max(axis=0)
    assert cols.min() >= lo[0] - 2 and cols.max() <= hi[0] + 2 and rows.min() >= lo[1] - 2
    np.testing.assert_allclose(s.landmarks_2d, s.camera.project(head.landmarks_3d), atol=1e-3)
    assert s.landmarks_visible.dtype == bool and s.landmarks_visible.sum() >= 4
    # Deterministic for the seed, different for another.
    again = sh.render_head(head, 5, size=160, camera=camera)
    np.testing.assert_array_equal(s.rgb, again.rgb)
    assert not np.array_equal(s.rgb, sh.render_head(head, 6, size=160, camera=camera).rgb)


def test_extreme_expressions_stay_finite(head_model):
    for seed in (3, 4):
        h = sh.head_mesh(_extreme(sh.sample_head(seed), head_model), head_model, levels=1)
        _finite_head(h)
        assert mesh_checks(h.vertices, h.faces)["components"] == 1
        s = sh.render_head(h, seed, size=96)
        assert s.mask.any() and np.isfinite(s.depth).all()


def _evaluate_faces():
    return load_script("evaluate_faces")


def test_evaluation_scores_the_ground_truth_near_zero_and_pools_like_numpy(head):
    ev = _evaluate_faces()
    sv, _ = head.scan()
    points = ev._scan_points(sv, 4000, 0)
    gt = head.landmarks_3d.astype(np.float64)
    exact = ev.score(head.vertices.astype(np.float64), head.faces,
                     head.vertices[head.landmark_vertices].astype(np.float64), points, gt, 0.095)
    assert exact["median_mm"] < 1e-3 and exact["scale"] == pytest.approx(1.0, abs=1e-6)
    # A prediction moved, turned and scaled is aligned back (similarity + ICP).
    rot = np.array([[0.96, -0.28, 0.0], [0.28, 0.96, 0.0], [0.0, 0.0, 1.0]])
    moved = 1.3 * head.base_vertices.astype(np.float64) @ rot.T + np.array([0.2, -1.0, 0.5])
    coarse = ev.score(moved, head.faces, moved[head.landmark_vertices], points, gt, 0.095)
    assert coarse["median_mm"] < 0.2
    pooled = ev._pooled([exact, coarse])
    assert pooled["mean_mm"] == pytest.approx(
        (exact["sum_mm"] + coarse["sum_mm"]) / (exact["n_points"] + coarse["n_points"]))
    rng = np.random.default_rng(0)
    d = rng.gamma(2.0, 0.7, 5000)
    hist = np.bincount((d / ev.BIN_MM).astype(int), minlength=int(ev.MAX_MM / ev.BIN_MM) + 1)
    row = {"n_points": len(d), "sum_mm": d.sum(), "sum_sq_mm2": (d ** 2).sum(),
           "hist": {"bins": np.flatnonzero(hist).tolist(), "counts": hist[hist > 0].tolist()}}
    got = ev._pooled([row])
    assert got["median_mm"] == pytest.approx(np.median(d), abs=ev.BIN_MM)
    assert got["std_mm"] == pytest.approx(d.std(), rel=1e-9)


@pytest.mark.slow
def test_heads_stay_finite_over_many_seeds(head_model):
    """300 random heads (every expression strength, extremes included) and 30 heads with every
    facial action at 1: meshes, renders and landmarks never NaN/Inf."""
    for seed in range(300):
        h = sh.head_mesh(sh.sample_head(seed), head_model, levels=1)
        _finite_head(h)
        s = sh.render_head(h, seed, size=96)
        assert np.isfinite(s.landmarks_2d).all() and s.mask.any(), seed
        assert np.isfinite(s.depth).all() and s.rgb.dtype == np.uint8, seed
    for seed in range(30):
        h = sh.head_mesh(_extreme(sh.sample_head(seed), head_model), head_model, levels=1)
        _finite_head(h)

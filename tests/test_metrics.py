"""The evaluation metrics against naive references, analytic cases and their error messages."""

import numpy as np
import pytest
import trimesh

from avatar.eval import metrics as M
from avatar.eval.metrics import (chamfer, evaluate_shapes, icon_units, normal_consistency, normal_map,
                            now_face_error, p2s, point_to_surface, rigid_icp, sample_surface,
                            umeyama)
from avatar.geometry.mesh import vertex_normals
from avatar.geometry.raster import pixel_raster
from avatar.render import look_from


# ------------------------------------------------------------------------------------------
# references and shapes
# ------------------------------------------------------------------------------------------

def _closest_on_triangle(p, a, b, c):
    """Closest point of triangle abc to p by Voronoi regions (Ericson, Real-Time Collision
    Detection, 5.1.5), written independently of libigl."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = ab @ ap, ac @ ap
    if d1 <= 0 and d2 <= 0:
        return a
    bp = p - b
    d3, d4 = ab @ bp, ac @ bp
    if d3 >= 0 and d4 <= d3:
        return b
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        return a + d1 / (d1 - d3) * ab
    cp = p - c
    d5, d6 = ab @ cp, ac @ cp
    if d6 >= 0 and d5 <= d6:
        return c
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        return a + d2 / (d2 - d6) * ac
    va = d3 * d6 - d5 * d4
    if va <= 0 and (d4 - d3) >= 0 and (d5 - d6) >= 0:
        return b + (d4 - d3) / ((d4 - d3) + (d5 - d6)) * (c - b)
    denom = 1.0 / (va + vb + vc)
    return a + ab * (vb * denom) + ac * (vc * denom)


def _naive_distances(points, v, f):
    """Brute force: every point against every triangle."""
    return np.array([min(np.linalg.norm(p - _closest_on_triangle(p, *v[tri])) for tri in f)
                     for p in points])


def _random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def _rotvec(w):
    """Rotation matrix of a rotation vector (Rodrigues)."""
    w = np.asarray(w, float)
    a = np.linalg.norm(w)
    k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / a
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def _ellipsoid(subdivisions=3, axes=(1.0, 0.6, 0.35), bump=0.0):
    m = trimesh.creation.icosphere(subdivisions)
    v = m.vertices.copy()
    v *= (1 + bump * np.sin(3 * v[:, 0] + 1) * np.cos(2 * v[:, 1]))[:, None]
    return v * np.asarray(axes), m.faces.copy()


def _plane_distance_min(v, f):
    """Smallest distance from the origin to the plane of any face (a convex mesh around 0)."""
    t = v[f]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return float(np.abs((n * t[:, 0]).sum(axis=1)).min())


@pytest.fixture(scope="module")
def spheres():
    a = trimesh.creation.icosphere(5, radius=1.0)
    b = trimesh.creation.icosphere(5, radius=1.2)
    return (a.vertices, a.faces), (b.vertices, b.faces)


@pytest.fixture(scope="module")
def cube():
    c = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return c.vertices.copy(), c.faces.copy()


# ------------------------------------------------------------------------------------------
# sampling and exact distances
# ------------------------------------------------------------------------------------------

def test_sampling_is_area_weighted_on_the_surface_and_seeded():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 0, 0], [6, 0, 0], [3, 1, 0.0]])
    f = np.array([[0, 1, 2], [3, 4, 5]])  # areas 0.5 and 1.5
    pts, face = sample_surface(v, f, 20000, seed=3)
    share = (face == 1).mean()
    assert abs(share - 0.75) < 4 * np.sqrt(0.75 * 0.25 / 20000)  # 4 binomial sigmas
    assert np.abs(pts[:, 2]).max() == 0.0
    np.testing.assert_allclose(point_to_surface(pts, v, f[[0]])[face == 0], 0, atol=1e-12)
    np.testing.assert_allclose(point_to_surface(pts, v, f[[1]])[face == 1], 0, atol=1e-12)
    again, face2 = sample_surface(v, f, 20000, seed=3)
    assert np.array_equal(pts, again) and np.array_equal(face, face2)
    assert not np.array_equal(pts, sample_surface(v, f, 20000, seed=4)[0])


def test_point_to_surface_matches_brute_force():
    rng = np.random.default_rng(0)
    v = rng.uniform(-1, 1, size=(60, 3))
    f = rng.permutation(np.arange(60)).reshape(20, 3)
    pts = rng.uniform(-1.5, 1.5, size=(50, 3))
    pts[:10] = sample_surface(v, f, 10, seed=1)[0] + 1e-3 * rng.normal(size=(10, 3))
    np.testing.assert_allclose(point_to_surface(pts, v, f), _naive_distances(pts, v, f),
                               rtol=1e-6, atol=1e-12)
    # exact, not vertex-nearest: the centre of a big triangle is 1 above it, far from corners
    tri_v, tri_f = np.array([[-10, -10, 0], [10, -10, 0], [0, 10, 0.0]]), np.array([[0, 1, 2]])
    assert point_to_surface([[0, 0, 1.0]], tri_v, tri_f)[0] == pytest.approx(1.0, rel=1e-12)


def test_p2s_and_chamfer_match_naive_from_the_same_samples():
    pred = trimesh.creation.icosphere(1, radius=1.0)
    gt_v, gt_f = _ellipsoid(1, axes=(1.1, 0.9, 0.8), bump=0.1)
    pv = pred.vertices + [0.05, 0.0, -0.02]
    gt_pts = sample_surface(gt_v, gt_f, 100, seed=7)[0]
    pred_pts = sample_surface(pv, pred.faces, 100, seed=7)[0]
    fwd = _naive_distances(gt_pts, pv, pred.faces).mean()
    rev = _naive_distances(pred_pts, gt_v, gt_f).mean()
    assert p2s(pv, pred.faces, gt_v, gt_f, n=100, seed=7) == pytest.approx(fwd, rel=1e-6)
    assert chamfer(pv, pred.faces, gt_v, gt_f, n=100, seed=7) == pytest.approx(
        0.5 * (fwd + rev), rel=1e-6)


# ------------------------------------------------------------------------------------------
# analytic cases
# ------------------------------------------------------------------------------------------

def test_concentric_spheres_within_the_discretisation_bound(spheres):
    """GT: polyhedron inscribed in the unit sphere; pred: in the r = 1.2 sphere, both convex.
    h = smallest face-plane distance from the centre, so a GT sample has |p| in [h_gt, 1] and
    the pred surface lies between radii h_pred and 1.2. A point inside the convex pred is at
    least h_pred - |p| and at most 1.2 - |p| from its boundary; a pred sample outside the convex
    GT is at least |p| - 1 and at most |p| - h_gt from it. Both directions therefore lie in
    [h_pred - 1, 1.2 - h_gt], a band 1.2 * sag_gt + sag_pred wide (< 2e-3 at 5 subdivisions)."""
    (gv, gf), (pv, pf) = spheres
    lo, hi = _plane_distance_min(pv, pf) - 1.0, 1.2 - _plane_distance_min(gv, gf)
    assert lo < 0.2 < hi and hi - lo < 2e-3
    assert lo <= p2s(pv, pf, gv, gf) <= hi
    assert lo <= chamfer(pv, pf, gv, gf) <= hi
    out = evaluate_shapes(pv, pf, gv, gf, align=None)
    assert 100 * lo <= out["p2s_cm"] <= 100 * hi
    assert out["fscore"] == 0.0  # every sample is ~20 cm away


def test_icon_units_equal_scaling_both_meshes(spheres):
    (gv, gf), (pv, pf) = spheres
    out = evaluate_shapes(pv, pf, gv, gf, height_m=1.8, align=None)
    k = 1.8 / np.ptp(gv[:, 1])
    assert out["icon_scale"] == pytest.approx(k, rel=1e-15)
    assert out["p2s_icon"] == pytest.approx(out["p2s_cm"] * k, rel=1e-12)
    assert out["p2s_icon"] == pytest.approx(100 * p2s(k * pv, pf, k * gv, gf), rel=1e-9)
    assert out["chamfer_icon"] == pytest.approx(100 * chamfer(k * pv, pf, k * gv, gf), rel=1e-9)
    assert icon_units(0.02, 0.9) == pytest.approx(1.8)
    np.testing.assert_allclose(icon_units(np.array([0.01, 0.02]), 2.0), [2.0, 4.0])


def test_translated_cube_chamfer_is_analytic_and_icp_removes_it(cube):
    """Unit cube against its copy shifted by d = 0.1 along X. Samples on the GT:
    face x=-1/2 (outside pred): d; face x=+1/2 (inside pred): min(d, distance to the square's
    border) with mean int_0^d (1-2r)^2 dr = (1 - 0.8^3)/6; the four side faces: d - x over a
    strip of width d, mean d^2/2. P2S = (d + 0.488/6 + 4 * 0.005) / 6 = 0.0335556; by symmetry
    the reverse is equal, so is the chamfer. Monte-Carlo sigma ~1e-4 at n = 1e5."""
    v, f = cube
    expected = (0.1 + (1 - 0.8 ** 3) / 6 + 4 * 0.1 ** 2 / 2) / 6
    moved = v + [0.1, 0.0, 0.0]
    assert chamfer(moved, f, v, f, n=100_000, seed=1) == pytest.approx(expected, abs=5e-4)
    assert p2s(moved, f, v, f, n=100_000, seed=2) == pytest.approx(expected, abs=5e-4)
    out = evaluate_shapes(moved, f, v, f, n=5000, height_m=1.0)
    assert out["chamfer_cm"] == pytest.approx(100 * expected, abs=0.15)
    assert out["chamfer_cm_icp"] < 1e-3 and out["p2s_cm_icp"] < 1e-3
    assert out["fscore_icp"] == 1.0 and out["fscore"] < 0.9
    np.testing.assert_allclose(out["icp_translation"], [-0.1, 0, 0], atol=1e-5)
    np.testing.assert_allclose(out["icp_rotation"], np.eye(3), atol=1e-4)  # ~1e-5 rad left


def test_identical_meshes_score_zero_everywhere():
    v, f = _ellipsoid(3, axes=(0.3, 0.9, 0.2), bump=0.1)
    out = evaluate_shapes(v, f, v, f)
    for key in ("p2s_cm", "chamfer_cm", "p2s_icon", "chamfer_icon", "p2s_cm_icp",
                "chamfer_cm_icp"):
        assert 0.0 <= out[key] < 1e-10, key
    assert out["fscore"] == out["precision"] == out["recall"] == out["fscore_icp"] == 1.0
    np.testing.assert_allclose(out["icp_rotation"], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(out["icp_translation"], 0, atol=1e-12)
    total, per_view = normal_consistency(v, f, v, f, size=128)
    assert total == 0.0 and per_view.shape == (4,) and not per_view.any()


def test_metrics_are_deterministic_for_a_seed(spheres):
    (gv, gf), (pv, pf) = spheres
    pv = pv + [0.01, 0.02, 0.0]
    a = evaluate_shapes(pv, pf, gv, gf, n=500, seed=5)
    b = evaluate_shapes(pv, pf, gv, gf, n=500, seed=5)
    assert a.keys() == b.keys()
    for key in a:
        assert np.array_equal(a[key], b[key]), key
    assert evaluate_shapes(pv, pf, gv, gf, n=500, seed=6)["p2s_cm"] != a["p2s_cm"]


# ------------------------------------------------------------------------------------------
# alignment
# ------------------------------------------------------------------------------------------

def test_umeyama_recovers_a_similarity_exactly():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(12, 3))
    R, s, t = _random_rotation(rng), 1.7, np.array([0.3, -2.0, 5.0])
    s2, R2, t2 = umeyama(src, s * src @ R.T + t)
    assert s2 == pytest.approx(s, abs=1e-9)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t2, t, atol=1e-9)
    s3, R3, t3 = umeyama(src, src @ R.T + t, with_scale=False)
    assert s3 == 1.0
    np.testing.assert_allclose(R3, R, atol=1e-9)
    np.testing.assert_allclose(t3, t, atol=1e-9)
    # a mirrored target still gives a rotation (det +1), never a reflection
    _, Rm, _ = umeyama(src, src * [-1, 1, 1])
    assert np.linalg.det(Rm) == pytest.approx(1.0)


def test_umeyama_without_spread_is_finite():
    s, R, t = umeyama(np.ones((4, 3)), np.zeros((4, 3)))
    assert s == 1.0 and np.array_equal(R, np.eye(3))
    np.testing.assert_array_equal(t, -np.ones(3))


def test_rigid_icp_recovers_a_small_rigid_motion():
    v, f = _ellipsoid(3, axes=(1.0, 0.6, 0.35))
    Rg, tg = _rotvec([0.03, -0.05, 0.02]), np.array([0.03, -0.02, 0.04])
    src = v @ Rg.T + tg  # the mesh's vertices moved: ICP must move them back
    # point-to-point ICP converges linearly (about x0.93 per step here): 200 steps suffice
    R, t = rigid_icp(src, v, f, iterations=200)
    np.testing.assert_allclose(R, Rg.T, atol=1e-6)
    np.testing.assert_allclose(src @ R.T + t, v, atol=1e-6)
    R30, t30 = rigid_icp(src, v, f)  # default 30 iterations: most of the way
    before = np.abs(src - v).max()
    assert np.abs(src @ R30.T + t30 - v).max() < 0.1 * before


def test_rigid_icp_without_spread_returns_identity_rotation(cube):
    v, f = cube
    R, t = rigid_icp(np.tile([[0.1, 0.2, 2.0]], (5, 1)), v, f)
    assert np.array_equal(R, np.eye(3)) and np.isfinite(t).all()
    np.testing.assert_allclose(t, [0, 0, -1.5], atol=1e-12)  # onto the face z = 1/2


# ------------------------------------------------------------------------------------------
# NoW
# ------------------------------------------------------------------------------------------

def _head():
    """A head-sized asymmetric blob (metres), whole within 9.5 cm of the origin."""
    return _ellipsoid(3, axes=(0.06, 0.075, 0.07), bump=0.15)


LANDMARKS = np.array([0, 5, 17, 40, 100, 222, 300])


def test_now_error_of_a_similar_copy_is_zero():
    gv, gf = _head()
    s, R, t = 2.5, _rotvec([0.5, 1.0, -0.3]), np.array([1.0, 2.0, 3.0])
    pv = s * gv @ R.T + t  # the prediction lives in its own unit and frame
    out = now_face_error(pv, gf, gv, gf, pv[LANDMARKS], gv[LANDMARKS], crop_radius=0.07)
    assert 0 < out["n_points"] < len(gv)  # the crop removed part of the scan
    assert out["median_mm"] < 1e-3 and out["mean_mm"] < 1e-3
    assert out["scale"] == pytest.approx(1 / s, rel=1e-9)
    np.testing.assert_allclose(out["scale"] * pv @ out["rotation"].T + out["translation"], gv,
                               atol=1e-9)


def test_now_error_of_a_2mm_offset_scan_is_2mm():
    """The scan is the prediction pushed 2 mm out along its vertex normals; the crop holds the
    whole closed blob, so no rigid motion can shorten the offset (each offset vertex's nearest
    prediction point is the original convex vertex, 2 mm away)."""
    pv, pf = _head()
    gv = pv + 0.002 * vertex_normals(pv, pf).astype(np.float64)
    out = now_face_error(pv, pf, gv, pf, pv[LANDMARKS], pv[LANDMARKS], crop_centre=(0, 0, 0))
    assert out["n_points"] == len(gv)
    assert out["median_mm"] == pytest.approx(2.0, abs=0.05)
    assert out["mean_mm"] == pytest.approx(2.0, abs=0.05)


# ------------------------------------------------------------------------------------------
# normal maps
# ------------------------------------------------------------------------------------------

def test_normal_map_colours_world_normals():
    sphere = trimesh.creation.icosphere(4)
    v, f = sphere.vertices, sphere.faces
    front, mask = normal_map(v, f, size=65, view=look_from(np.zeros(3), 0), xmag=1.1)
    np.testing.assert_allclose(front[32, 32], [0.5, 0.5, 1.0], atol=2e-3)  # facing +Z
    assert front[32, 60, 0] > 0.9 and front[4, 32, 1] > 0.9  # image right = +X, up = +Y
    assert not mask[0, 0] and np.array_equal(front[0, 0], [0, 0, 0])
    side, _ = normal_map(v, f, size=65, view=look_from(np.zeros(3), 90), xmag=1.1)
    np.testing.assert_allclose(side[32, 32], [1.0, 0.5, 0.5], atol=2e-3)  # seen from +X
    cam, _ = normal_map(v, f, size=65, view=look_from(np.zeros(3), 90), xmag=1.1,
                        frame="camera")
    np.testing.assert_allclose(cam[32, 32], [0.5, 0.5, 1.0], atol=2e-3)
    area = mask.sum() * (2.2 / 65) ** 2  # covered pixels ~ the disc's area
    assert area == pytest.approx(np.pi, rel=0.03)


def test_zbuffer_keeps_the_nearest_triangle():
    rng = np.random.default_rng(2)
    xy = rng.uniform(-2, 30, size=(90, 2))
    depth = rng.uniform(0, 1, size=90)
    faces = np.arange(90).reshape(30, 3)
    face, bary = pixel_raster(xy, faces, 28, 24, depth=depth, max_candidates=50)  # many chunks
    for y in range(24):
        for x in range(28):
            p = np.array([x + 0.5, y + 0.5])
            cover, near_edge = [], False
            for k, tri in enumerate(faces):
                a, b, c = xy[tri]
                lam = np.linalg.solve(np.array([b - a, c - a]).T, p - a)
                lam = np.array([1 - lam.sum(), *lam])
                if lam.min() > 1e-6:
                    cover.append((depth[tri] @ lam, k))
                elif lam.min() > -1e-6:
                    near_edge = True
            got = face[y * 28 + x]
            if near_edge:
                continue  # a centre on an edge may go to either side
            if cover:
                assert got == min(cover)[1]  # the nearest covering triangle
                np.testing.assert_allclose(bary[y * 28 + x] @ xy[faces[got]], p, atol=1e-9)
            else:
                assert got == -1


def test_normal_consistency_counts_missing_parts_and_differs_between_shapes(cube):
    sphere = trimesh.creation.icosphere(3, radius=0.5)
    v, f = cube
    total, per_view = normal_consistency(sphere.vertices, sphere.faces, v, f, size=96)
    assert total > 0.05 and (per_view > 0).all()
    assert total == pytest.approx(per_view.sum(), rel=1e-15)
    # a prediction out of frame: every GT pixel counts with its whole colour (background 0)
    _, gone = normal_consistency(v + 100.0, f, v, f, size=64, views=(0, 90))
    centre, mag = M.camera_from_bounds(v)
    for i, yaw in enumerate((0, 90)):
        img, _ = normal_map(v, f, size=64, view=look_from(centre, yaw, 1 + 2 * mag), xmag=mag)
        assert gone[i] == pytest.approx((img ** 2).sum(axis=2).mean(), rel=1e-12)


def test_normal_consistency_is_symmetric_for_equal_bounding_boxes(cube):
    v, f = 2.0 * cube[0], cube[1]  # [-1, 1]^3
    ov = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1.0]])
    of = trimesh.convex.convex_hull(ov).faces  # the octahedron: the same bounding box
    ab = normal_consistency(ov, of, v, f, size=96)
    ba = normal_consistency(v, f, ov, of, size=96)
    assert ab[0] > 0 and ab[0] == ba[0]
    np.testing.assert_array_equal(ab[1], ba[1])


# ------------------------------------------------------------------------------------------
# input validation
# ------------------------------------------------------------------------------------------

def test_invalid_inputs_raise_value_errors(cube):
    v, f = cube
    with pytest.raises(ValueError, match="no vertices"):
        p2s(np.zeros((0, 3)), f, v, f)
    with pytest.raises(ValueError, match="no faces"):
        chamfer(v, np.zeros((0, 3), int), v, f)
    bad = v.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="1 non-finite vertices"):
        evaluate_shapes(bad, f, v, f)
    with pytest.raises(ValueError, match="out of range"):
        point_to_surface(v, v, f + 1)
    with pytest.raises(ValueError, match=r"shape \(V, 3\)"):
        sample_surface(v[:, :2], f, 10)
    with pytest.raises(ValueError, match="integer vertex indices"):
        sample_surface(v, f.astype(float), 10)
    with pytest.raises(ValueError, match="positive integer"):
        sample_surface(v, f, 0)
    with pytest.raises(ValueError, match="zero surface area"):
        sample_surface(np.zeros((3, 3)), [[0, 1, 2]], 10)
    with pytest.raises(ValueError, match="non-finite"):
        point_to_surface([[0, np.inf, 0]], v, f)
    with pytest.raises(ValueError, match="same shape"):
        umeyama(np.ones((4, 3)), np.ones((5, 3)))
    with pytest.raises(ValueError, match="zero height"):
        evaluate_shapes(v, f, v * [1, 0, 1], f)
    with pytest.raises(ValueError, match="align"):
        evaluate_shapes(v, f, v, f, align="nearest")
    with pytest.raises(ValueError, match="within crop_radius"):
        now_face_error(v, f, v, f, v[:3], v[:3], crop_centre=(9, 9, 9))
    with pytest.raises(ValueError, match="at least 3"):
        now_face_error(v, f, v, f, v[:2], v[:2])
    with pytest.raises(ValueError, match="size"):
        normal_consistency(v, f, v, f, size=0)
    with pytest.raises(ValueError, match="views"):
        normal_consistency(v, f, v, f, views=())

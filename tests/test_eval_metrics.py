"""The avatar-surface measures added to avatar.eval.metrics, against analytic answers: the
stray surface, the creases, the normal error per view and with ICON's fixed cameras, NoW's
crop sphere."""

from __future__ import annotations

import numpy as np
import pytest

from avatar.eval import metrics as M
from test_eval_scans import icosphere


def rotation(axis, degrees):
    a = np.radians(degrees)
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


# --------------------------------------------------------------------------------------------
# stray surface
# --------------------------------------------------------------------------------------------

def test_stray_surface_of_a_rigidly_moved_copy_is_zero():
    v, f = icosphere(4)
    v = v * [1.0, 1.6, 0.7]  # not a sphere: the alignment is determined
    R = rotation([0.3, 1, 0.1], 4.0)
    moved = v @ R.T + [0.02, -0.01, 0.03]
    out = M.stray_surface(moved, f, v, f, n=5000, seed=1)
    assert out["share"] == 0.0 and out["mean_distance"] < 2e-3


def test_stray_surface_counts_detached_pieces_by_area():
    v, f = icosphere(4)
    r = 0.3
    pieces = [v * r + [5.0, 0, 0], v * r + [-5.0, 0, 0]]  # symmetric: ICP is not pulled
    pv = np.vstack([v, *pieces])
    pf = np.vstack([f, f + len(v), f + 2 * len(v)])
    out = M.stray_surface(pv, pf, v, f, n=20_000, seed=0)
    expected = 2 * r ** 2 / (1 + 2 * r ** 2)
    assert out["share"] == pytest.approx(expected, abs=0.01)


def test_stray_surface_threshold_in_the_meshes_unit():
    v, f = icosphere(4)
    assert M.stray_surface(v * 1.1, f, v, f, threshold=0.05)["share"] > 0.99  # 10 cm off
    assert M.stray_surface(v * 1.03, f, v, f, threshold=0.05)["share"] == 0.0  # 3 cm off
    assert M.stray_surface(v * 103, f, v * 100, f, threshold=5.0)["share"] == 0.0  # in cm
    with pytest.raises(ValueError, match="threshold"):
        M.stray_surface(v, f, v, f, threshold=0)


# --------------------------------------------------------------------------------------------
# creases
# --------------------------------------------------------------------------------------------

CUBE_V = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
CUBE_F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                   [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])


def test_creases_of_a_cube():
    out = M.crease_share(CUBE_V, CUBE_F)
    # 12 edges of length 1 at 90 degrees; 6 face diagonals of length sqrt(2) at 0 degrees
    assert out["share"] == pytest.approx(12 / (12 + 6 * np.sqrt(2)))
    assert (out["edges"], out["crease_edges"], out["boundary_edges"]) == (18, 12, 0)
    assert M.crease_share(CUBE_V, CUBE_F, angle_degrees=95)["share"] == 0.0


def test_creases_merge_vertices_split_at_seams():
    split_v = CUBE_V[CUBE_F].reshape(-1, 3)  # every face its own three vertices (a glTF)
    split_f = np.arange(len(split_v)).reshape(-1, 3)
    out = M.crease_share(split_v, split_f)
    assert out["share"] == pytest.approx(12 / (12 + 6 * np.sqrt(2)))
    assert out["merged_vertices"] == 36 - 8 and out["boundary_edges"] == 0


def test_creases_of_smooth_and_folded_surfaces():
    v, f = icosphere(4)
    assert M.crease_share(v, f)["share"] == 0.0  # dihedral angles of a few degrees
    for fold, sharp in ((50.0, 0.0), (70.0, 1.0)):  # two triangles folded about their edge
        a = np.radians(fold)
        tri = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, 0],
                        [0.5, -np.cos(a), np.sin(a)]])
        out = M.crease_share(tri, np.array([[0, 1, 2], [1, 0, 3]]))
        assert out["share"] == sharp and out["edges"] == 1 and out["boundary_edges"] == 4


# --------------------------------------------------------------------------------------------
# normal error: fixed cameras and per view
# --------------------------------------------------------------------------------------------

def test_fixed_cameras_match_the_bounds_cameras_when_they_frame_alike():
    v, f = icosphere(3)
    gt = v * [0.3, 0.9, 0.2]
    pred = gt * 1.05 + [0.02, 0, 0]
    total, per_view = M.normal_consistency(pred, f, gt, f, size=128)
    centre, mag = M.camera_from_bounds(gt)
    t2, pv2 = M.normal_error_fixed(pred, f, gt, f, centre=centre, mag=mag, size=128)
    assert t2 == pytest.approx(total) and np.allclose(pv2, per_view)
    assert M.normal_error_fixed(gt, f, gt, f, size=64)[0] == 0.0


def test_fixed_cameras_cover_the_ndc_square():
    v, f = icosphere(3)
    # A unit sphere fills the [-1, 1]^2 view's inscribed disc (pi / 4 of the pixels) against
    # an empty background: its colour (n + 1) / 2 squared, summed over RGB, averaged over the
    # disc (the two image axes uniform in it, the depth one sqrt(1 - r^2)) is, in world axes,
    # (2.5 + 1/2 + 4/3 + 1) / 4 = 4/3 seen from +Z or +X (the normals' seen axis positive) and
    # (2.5 + 1/2 - 4/3 + 1) / 4 = 2/3 from -Z or -X: pi / 3 and pi / 6 per view.
    total, per_view = M.normal_error_fixed(v, f, v * 0.001, f, size=256)
    assert per_view == pytest.approx(np.pi * np.array([1 / 3, 1 / 3, 1 / 6, 1 / 6]), rel=0.02)
    assert total == pytest.approx(per_view.sum())


def test_view_breakdown_sums_the_sides():
    out = M.view_breakdown([0.1, 0.2, 0.3, 0.4])
    assert out["side"] == pytest.approx(0.6) and out["front_back"] == pytest.approx(0.4)
    assert out["by_view"] == {"0": 0.1, "90": 0.2, "180": 0.3, "270": 0.4}
    assert out["total"] == pytest.approx(1.0)
    assert M.view_breakdown([0.1, 0.2], views=(0, 90))["side"] is None
    with pytest.raises(ValueError):
        M.view_breakdown([0.1], views=(0, 90))


# --------------------------------------------------------------------------------------------
# NoW's crop
# --------------------------------------------------------------------------------------------

def test_now_mask_from_hand_made_landmarks():
    lm = np.array([[-4, 0, 0], [-1.5, 0, 0], [1.5, 0, 0], [4, 0, 0], [0, -4, 1],
                   [-2, -6, 0.5], [2, -6, 0.5]], float)
    centre, radius = M.now_mask(lm)
    assert np.allclose(centre, [0, -2.8, 0.7])
    assert radius == pytest.approx(0.7 * (8 + np.sqrt(17)))
    with pytest.raises(ValueError, match="7 landmarks"):
        M.now_mask(np.vstack((lm, lm[:1])))

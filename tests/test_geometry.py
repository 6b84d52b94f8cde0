"""Tests of the mesh primitives in avatar.geometry: fast paths against numpy's own."""

from __future__ import annotations

import numpy as np
import pytest

from avatar.geometry.mesh import run_positions, unique_rows


@pytest.mark.parametrize("columns", [2, 3])
def test_unique_rows_is_numpys_unique_along_rows(columns):
    rows = np.random.default_rng(columns).integers(0, 40, (2000, columns))
    expected = np.unique(rows, axis=0, return_inverse=True, return_counts=True)
    got = unique_rows(rows, return_inverse=True, return_counts=True)
    np.testing.assert_array_equal(got[0], expected[0])
    np.testing.assert_array_equal(got[1], expected[1].reshape(-1))
    np.testing.assert_array_equal(got[2], expected[2])
    np.testing.assert_array_equal(unique_rows(rows), expected[0])


def test_cube_dilation_and_cell_points_are_scipys_dilations():
    from scipy import ndimage

    from avatar.geometry.grid import cell_points, dilate_cube

    cube = np.ones((3, 3, 3), bool)
    mask = np.random.default_rng(0).random((9, 7, 5)) > 0.93
    mask[0, 0, 0] = mask[-1, -1, -1] = True  # on the border
    for iterations in (1, 2):
        np.testing.assert_array_equal(dilate_cube(mask, iterations),
                                      ndimage.binary_dilation(mask, cube, iterations))
    centres = np.zeros((19, 15, 11), bool)
    centres[1::2, 1::2, 1::2] = mask
    np.testing.assert_array_equal(cell_points(mask), ndimage.binary_dilation(centres, cube))


def _tetrahedron(points):
    """A closed, outward tetrahedron on four points (the first three counter-clockwise seen
    from outside when the fourth lies below them)."""
    f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [2, 0, 3]])
    from avatar.geometry.mesh import signed_volume

    p = np.asarray(points, np.float64)
    return p, (f if signed_volume(p, f) > 0 else f[:, ::-1].copy())


def test_split_nonmanifold_edges_separates_two_solids_sharing_an_edge():
    from avatar.geometry.grid import split_nonmanifold_edges
    from avatar.geometry.mesh import mesh_checks

    # Two tetrahedra whose only contact is the edge (0, 0, 0) - (1, 0, 0).
    a, fa = _tetrahedron([[0, 0, 0], [1, 0, 0], [0.5, 1, 0.2], [0.5, 0.5, 1]])
    b, fb = _tetrahedron([[0, 0, 0], [1, 0, 0], [0.5, -1, 0.2], [0.5, -0.5, -1]])
    v = np.concatenate((a, b[2:]))
    remap = np.array([0, 1, 4, 5])
    f = np.concatenate((fa, remap[fb]))
    before = mesh_checks(v, f)
    assert not before["edge_manifold"] and before["components"] == 1
    sv, sf = split_nonmanifold_edges(v, f, separation=1e-3)
    after = mesh_checks(sv, sf)
    assert after["watertight"] and after["edge_manifold"] and after["components"] == 2
    assert len(sv) == len(v) + 2  # each end of the shared edge gets one copy
    moved = np.linalg.norm(sv[len(v):] - v[[0, 1]], axis=1)
    np.testing.assert_allclose(np.sort(moved), 1e-3, rtol=1e-9)
    # A surface without such edges comes back as it was.
    same_v, same_f = split_nonmanifold_edges(a, fa)
    np.testing.assert_array_equal(same_v, a)
    np.testing.assert_array_equal(same_f, fa)


def test_taubin_smoothing_keeps_a_sphere_and_softens_a_cube():
    import trimesh

    from avatar.eval.metrics import crease_share
    from avatar.geometry.mesh import taubin_smooth

    s = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    v = taubin_smooth(s.vertices, s.faces, 30)
    r = np.linalg.norm(v, axis=1)
    assert abs(r.mean() - 0.5) < 0.005 and r.std() < 0.002  # no shrink, still round
    np.testing.assert_array_equal(taubin_smooth(s.vertices, s.faces, 0), s.vertices)
    box = trimesh.creation.box((1.0, 1.0, 1.0)).subdivide().subdivide().subdivide()
    before = crease_share(box.vertices, box.faces)["share"]
    after = crease_share(taubin_smooth(box.vertices, box.faces, 30), box.faces)["share"]
    assert before > 0.05 and after < 0.5 * before


def test_run_positions_match_concatenated_ranges():
    counts = np.array([3, 0, 1, 4, 0, 2])
    expected = np.concatenate([np.arange(c) for c in counts])
    np.testing.assert_array_equal(run_positions(counts), expected)
    assert run_positions(np.zeros(0, np.int64)).shape == (0,)

"""Grid winding numbers by rays (avatar.geometry.winding) against libigl's winding-number
sign and analytic cases: a box whose faces and edges lie on the grid's columns, overlapping
bodies (winding 2), a sphere with its inside out (negative)."""

from __future__ import annotations

import numpy as np
import trimesh

from avatar.geometry.winding import grid_winding


def _nodes(lo, spacing, shape):
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    return np.asarray(lo) + spacing * idx.reshape(-1, 3)


def test_a_box_on_the_grids_columns():
    """Faces, edges and vertices exactly on the nodes' columns: every node strictly inside
    winds once, every node strictly outside not at all."""
    box = trimesh.creation.box(extents=(0.6, 0.6, 0.6))
    lo, spacing, shape = np.full(3, -0.45), 0.15, (7, 7, 7)
    w = grid_winding(box.vertices, box.faces, lo, spacing, shape).reshape(-1)
    p = _nodes(lo, spacing, shape)
    inside = (np.abs(p) < 0.3 - 1e-9).all(axis=1)
    outside = (np.abs(p) > 0.3 + 1e-9).any(axis=1)
    assert (w[inside] == 1).all() and (w[outside] == 0).all()


def test_winding_matches_libigl_on_overlapping_spheres():
    import igl

    a = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    b = a.copy()
    b.apply_translation((0.21, 0.07, -0.05))
    c = a.copy()
    c.invert()  # inside out: winds -1
    c.apply_translation((-0.8, 0.0, 0.0))
    v = np.concatenate((a.vertices, b.vertices, c.vertices))
    f = np.concatenate((a.faces, b.faces + len(a.vertices), c.faces + 2 * len(a.vertices)))
    lo, spacing = v.min(axis=0) - 0.05, 0.0237
    shape = tuple(int(n) for n in np.ceil((v.max(axis=0) + 0.05 - lo) / spacing) + 1)
    w = grid_winding(v, f, lo, spacing, shape).reshape(-1)
    p = _nodes(lo, spacing, shape)
    ref = igl.winding_number(v, f, p)
    clear = igl.signed_distance(p, v, f, igl.SIGNED_DISTANCE_TYPE_UNSIGNED)[0] > 1e-6
    np.testing.assert_array_equal(w[clear], np.round(ref[clear]).astype(int))
    assert set(np.unique(w)) == {-1, 0, 1, 2}

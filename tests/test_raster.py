"""The rasteriser against analytic coverage and a naive inside test."""

import numpy as np
import pytest

from avatar.geometry.barycentric import barycentric, barycentric_in
from avatar.geometry.raster import depth_buffer, face_id_buffer, rasterize


def _inside(p, t, margin):
    """Whether p is inside triangle t by at least ``margin`` pixels from every edge."""
    for i in range(3):
        a, b = t[i], t[(i + 1) % 3]
        c = t[(i + 2) % 3]
        n = np.array([a[1] - b[1], b[0] - a[0]])
        n /= np.linalg.norm(n)
        if np.dot(c - a, n) < 0:
            n = -n
        if np.dot(p - a, n) < margin:
            return False
    return True


def test_interior_pixels_match_naive_reference():
    rng = np.random.default_rng(0)
    tri = rng.uniform(-3, 40, size=(30, 3, 2))
    buf = face_id_buffer(tri, 37, 33)
    for y in range(33):
        for x in range(37):
            p = np.array([x + 0.5, y + 0.5])
            owners = [f for f in range(30) if _inside(p, tri[f], 0.75)]
            if owners:  # strictly inside: covered, by the last-drawn owner or a later edge claim
                assert buf[y, x] >= max(owners) or buf[y, x] in owners


@pytest.mark.parametrize("side", [10, 37])
def test_square_area(side):
    sq = np.array([[[0, 0], [side, 0], [side, side]], [[0, 0], [side, side], [0, side]]], float)
    pix, _, bary = rasterize(sq, 64, 64)
    assert side * side <= len(pix) <= (side + 1) ** 2
    np.testing.assert_allclose(bary.sum(axis=1), 1.0)
    assert (bary >= 0).all()


def test_barycentric_reproduces_points():
    rng = np.random.default_rng(1)
    tri = rng.uniform(0, 10, size=(50, 3, 2))
    w = rng.dirichlet(np.ones(3), size=50)
    pts = (tri * w[:, :, None]).sum(axis=1)
    np.testing.assert_allclose(barycentric(pts, tri), w, atol=1e-9)


@pytest.mark.parametrize("clip", [(0.0, 1.0), (0.0, None), (-0.5, 1.5)])
def test_barycentric_in_is_barycentric_of_the_gathered_triangles_bit_for_bit(clip):
    """The rasteriser's fast path (each triangle's terms once) against the plain one, with
    points outside their triangles and a degenerate triangle among them."""
    rng = np.random.default_rng(3)
    tri = rng.uniform(-5, 5, (40, 3, 2))
    tri[7] = [[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]  # collinear: 1/3 each
    index = rng.integers(0, len(tri), 2000)
    index[:5] = 7
    p = rng.uniform(-6, 6, (2000, 2))
    fast = barycentric_in(p, tri, index, clip)
    np.testing.assert_array_equal(fast, barycentric(p, tri[index], clip))
    np.testing.assert_array_equal(fast[:5], np.full((5, 3), 1 / 3))


def test_depth_buffer_keeps_nearest():
    tri = np.array([[0, 0], [10, 0], [0, 10], [0, 0], [10, 0], [0, 10]], float)
    for depth in ([1, 1, 1, 5, 5, 5], [5, 5, 5, 1, 1, 1]):
        buf = depth_buffer(tri, np.array(depth, float), np.array([[0, 1, 2], [3, 4, 5]]), 12, 12)
        assert buf[2, 2] == 5 and np.isinf(buf[11, 11])


def test_depth_buffer_is_exact_where_triangles_cross():
    """A tilted triangle passes behind a flat one over part of it and in front over the rest:
    each pixel centre keeps the nearer of the two depths there, not the triangle that a
    painter's order by mean depth draws last (the flat one, mean depth 0.5 against the tilted
    one's 0.4, everywhere)."""
    flat = [[-1, -1], [40, -1], [-1, 40]]
    tilted = [[-1, -1], [40, -1], [-1, 40]]
    xy = np.array(flat + tilted, float)
    # depth 0.5 on the flat one; 0 -> 1.2 from left to right on the tilted one (x = -1 .. 40)
    tilt = lambda x: 1.2 * (x + 1.0) / 41.0  # noqa: E731
    depth = np.array([0.5, 0.5, 0.5, tilt(-1), tilt(40), tilt(-1)])
    buf = depth_buffer(xy, depth, np.array([[0, 1, 2], [3, 4, 5]]), 40, 16)
    x = np.arange(34) + 0.5  # row 3's centres inside both triangles (x + y < 39)
    np.testing.assert_allclose(buf[3, :34], np.maximum(0.5, tilt(x)), atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pixel_raster_matches_a_naive_reference(seed):
    """Every pixel centre against every triangle: the nearest covering face (ties: the lowest
    index) and its barycentric coordinates, with vertices on pixel centres and edges too (where
    a row's span of a triangle begins and ends exactly on a centre)."""
    from avatar.geometry.raster import pixel_raster

    rng = np.random.default_rng(seed)
    xy = rng.uniform(-4, 20, (40, 2))
    xy[:20] = np.round(xy[:20] * 2) / 2
    faces = rng.integers(0, 40, (60, 3))
    depth = rng.uniform(0, 1, 40) if seed else None
    w, h = 16, 12
    face, bary = pixel_raster(xy, faces, w, h, depth=depth, max_candidates=64)
    z_of = np.zeros(40) if depth is None else depth
    for y in range(h):
        for x in range(w):
            p = np.array([x + 0.5, y + 0.5])
            best, best_z = -1, np.inf
            for i, (a, b, c) in enumerate(xy[faces]):
                den = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1])
                if abs(den) <= 1e-12:
                    continue
                b1 = ((p[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (p[1] - a[1])) / den
                b2 = ((b[0] - a[0]) * (p[1] - a[1]) - (p[0] - a[0]) * (b[1] - a[1])) / den
                coords = np.array([1 - b1 - b2, b1, b2])
                if (coords >= -1e-9).all():
                    z = coords @ z_of[faces[i]]
                    if z < best_z:
                        best, best_z, best_c = i, z, coords
            assert face[y * w + x] == best, (x, y)
            if best >= 0:
                c = np.clip(best_c, 0, None)
                np.testing.assert_allclose(bary[y * w + x], c / c.sum(), atol=1e-9)

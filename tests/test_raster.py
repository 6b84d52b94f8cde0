"""The rasteriser against a naive per-pixel reference and analytic areas."""

import numpy as np
import pytest

from avatar.raster import rasterize, zbuffer


def _naive(tri, w, h):
    cover = set()
    for f, t in enumerate(tri):
        for y in range(h):
            for x in range(w):
                p = np.array([x + 0.5, y + 0.5])
                a, b, c = t
                d = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1])
                if abs(d) < 1e-12:
                    continue
                w0 = ((b[0] - p[0]) * (c[1] - p[1]) - (c[0] - p[0]) * (b[1] - p[1])) / d
                w1 = ((c[0] - p[0]) * (a[1] - p[1]) - (a[0] - p[0]) * (c[1] - p[1])) / d
                if w0 >= -1e-9 and w1 >= -1e-9 and 1 - w0 - w1 >= -1e-9:
                    cover.add((y * w + x, f))
    return cover


def test_matches_naive_reference():
    rng = np.random.default_rng(0)
    tri = rng.uniform(-3, 23, size=(40, 3, 2))
    pix, face, bary = rasterize(tri, 20, 17, chunk=500)
    assert set(zip(pix.tolist(), face.tolist())) == _naive(tri, 20, 17)
    # barycentrics reproduce the pixel centre
    centre = np.stack((pix % 20 + 0.5, pix // 20 + 0.5), axis=1)
    np.testing.assert_allclose((tri[face] * bary[:, :, None]).sum(axis=1), centre, atol=1e-9)


@pytest.mark.parametrize("side", [10, 37])
def test_square_covers_its_area(side):
    sq = np.array([[[0, 0], [side, 0], [side, side]], [[0, 0], [side, side], [0, side]]], float)
    pix, face, _ = rasterize(sq, 64, 64)
    assert len(np.unique(pix)) == side * side


def test_zbuffer_keeps_nearest():
    tri = np.array([[0, 0], [10, 0], [0, 10], [0, 0], [10, 0], [0, 10]], float)
    depth = np.array([1, 1, 1, 5, 5, 5], float)
    buf = zbuffer(tri, depth, np.array([[0, 1, 2], [3, 4, 5]]), 12, 12)
    assert buf[1, 1] == 5 and np.isinf(buf[11, 11])

"""Barycentric coordinates of points in triangles, in any dimension, clipped into them."""

from __future__ import annotations

import numpy as np


def barycentric(p: np.ndarray, tri: np.ndarray, clip: tuple = (0.0, 1.0)) -> np.ndarray:
    """Barycentric coordinates of points in the planes of their triangles.

    Args:
        p: (N, D) points (D = 2 for pixels, 3 for space).
        tri: (N, 3, D) the triangles' corners.
        clip: (lo, hi) each coordinate is clipped to (None: unbounded), then the row is
            renormalised to sum 1; (0, 1) keeps the point in its triangle, (-0.5, 1.5)
            extrapolates mildly.

    Returns:
        (N, 3) float64 rows summing to 1 (degenerate triangles: 1/3 each).
    """
    tri = np.asarray(tri, np.float64)
    return barycentric_in(p, tri, np.arange(len(tri)), clip)


def barycentric_in(p: np.ndarray, triangles: np.ndarray, index: np.ndarray,
                   clip: tuple = (0.0, 1.0)) -> np.ndarray:
    """:func:`barycentric` of each point ``p[i]`` in the triangle ``triangles[index[i]]``,
    bit for bit, with each triangle's own terms computed once however many points it holds
    (a rasterised triangle holds tens of pixels).

    Args:
        p: (N, D) points; triangles: (T, 3, D) corners; index: (N,) int into ``triangles``.
        clip: as for :func:`barycentric`.

    Returns:
        (N, 3) float64 rows summing to 1.
    """
    p = np.asarray(p, np.float64)
    tri = np.asarray(triangles, np.float64)
    index = np.asarray(index, np.int64)
    e0, e1 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    d00 = (e0 * e0).sum(1)
    d01 = (e0 * e1).sum(1)
    d11 = (e1 * e1).sum(1)
    den = d00 * d11 - d01 * d01
    ok = den > 1e-18
    den = np.where(ok, den, 1.0)
    e2 = p - tri[index, 0]
    e0, e1 = e0[index], e1[index]
    d20 = (e2 * e0).sum(1)
    d21 = (e2 * e1).sum(1)
    d00, d01, d11, den, ok = d00[index], d01[index], d11[index], den[index], ok[index]
    b1 = (d11 * d20 - d01 * d21) / den
    b2 = (d00 * d21 - d01 * d20) / den
    bary = np.clip(np.stack((1 - b1 - b2, b1, b2), axis=1), *clip)
    total = bary.sum(axis=1, keepdims=True)
    bary = np.where(np.abs(total) > 1e-12, bary / np.where(np.abs(total) > 1e-12, total, 1), 1 / 3)
    bary[~ok] = 1.0 / 3.0
    return bary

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
    p = np.asarray(p, np.float64)
    tri = np.asarray(tri, np.float64)
    e0, e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], p - tri[:, 0]
    d00 = (e0 * e0).sum(1)
    d01 = (e0 * e1).sum(1)
    d11 = (e1 * e1).sum(1)
    d20 = (e2 * e0).sum(1)
    d21 = (e2 * e1).sum(1)
    den = d00 * d11 - d01 * d01
    ok = den > 1e-18
    den = np.where(ok, den, 1.0)
    b1 = (d11 * d20 - d01 * d21) / den
    b2 = (d00 * d21 - d01 * d20) / den
    bary = np.clip(np.stack((1 - b1 - b2, b1, b2), axis=1), *clip)
    total = bary.sum(axis=1, keepdims=True)
    bary = np.where(np.abs(total) > 1e-12, bary / np.where(np.abs(total) > 1e-12, total, 1), 1 / 3)
    bary[~ok] = 1.0 / 3.0
    return bary

"""Winding numbers of a closed triangle mesh on every node of a regular grid, by rays.

A node's winding number is the signed count of the mesh's crossings of a ray from it towards
+z: +1 where the ray leaves through a face whose outward normal points up, -1 where it enters
through one pointing down. For a closed, consistently oriented surface this is the generalised
winding number exactly (1 inside, 0 outside, 2 where two parts of a posed body overlap), as
libigl's winding-number sign gives it point by point; on a grid all rays of one (x, y) column
share their crossings, so the whole grid costs one pass over the faces and one cumulative sum.

Grid convention (:mod:`avatar.geometry.grid`): node ``(i, j, k)`` at ``lo + spacing * (i, j,
k)``, metres.
"""

from __future__ import annotations

import numpy as np

#: The columns' rays run this far (metres) beside the nodes' (x, y), in an irrational ratio to
#: the spacing: no ray passes exactly through a vertex or along an edge of a mesh whose
#: coordinates are round or mirror-symmetric. A node's sign can only differ from its own ray's
#: where the surface passes within this distance of it, where the distance is ~0 anyway.
RAY_OFFSET_M = (3.1415926e-7, 2.7182818e-7)


def grid_winding(vertices: np.ndarray, faces: np.ndarray, lo: np.ndarray, spacing: float,
                 shape: tuple[int, int, int]) -> np.ndarray:
    """Winding numbers of a closed mesh at a grid's nodes.

    Args:
        vertices: (V, 3) float, metres. faces: (F, 3) int, outward (counter-clockwise seen
            from outside).
        lo: (3,) the node (0, 0, 0). spacing: metres between nodes. shape: nodes per axis.

    Returns:
        (X, Y, Z) int32 winding number of each node (> 0: inside).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    nx, ny, nz = (int(n) for n in shape)
    origin = np.asarray(lo, np.float64) + (*RAY_OFFSET_M, 0.0)
    xy = (v[:, :2] - origin[:2]) / spacing  # vertices in column units
    tri = xy[f]  # (F, 3, 2)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    # Counter-clockwise seen from +z: the outward normal points up, a ray leaving (+1).
    keep = np.flatnonzero(area != 0)
    lo_col = np.maximum(np.ceil(tri[keep].min(axis=1)).astype(np.int64), 0)
    hi_col = np.minimum(np.floor(tri[keep].max(axis=1)).astype(np.int64), (nx - 1, ny - 1))
    count = np.maximum(hi_col - lo_col + 1, 0)
    n_cols = count[:, 0] * count[:, 1]
    owner = np.repeat(np.arange(len(keep)), n_cols)
    if not len(owner):
        return np.zeros((nx, ny, nz), np.int32)
    start = np.cumsum(n_cols) - n_cols
    k = np.arange(len(owner)) - start[owner]
    cx = lo_col[owner, 0] + k % count[owner, 0]
    cy = lo_col[owner, 1] + k // count[owner, 0]
    t = keep[owner]
    p = np.stack((cx, cy), axis=1).astype(np.float64)
    # Edge functions: each edge is evaluated from its lower-indexed vertex, so that the two
    # faces of an edge compute the same value (negated by the side), and a ray exactly on it
    # goes to the face on its positive side only (none, or both of a fold, which cancel).
    inside = np.ones(len(t), bool)
    weights = np.zeros((len(t), 3))
    for e in range(3):
        i, j, opposite = f[t, e], f[t, (e + 1) % 3], f[t, (e + 2) % 3]
        first, second = np.minimum(i, j), np.maximum(i, j)
        pa, pb = xy[first], xy[second]
        value = (pb[:, 0] - pa[:, 0]) * (p[:, 1] - pa[:, 1]) - \
            (pb[:, 1] - pa[:, 1]) * (p[:, 0] - pa[:, 0])
        po = xy[opposite]
        side = np.sign((pb[:, 0] - pa[:, 0]) * (po[:, 1] - pa[:, 1]) -
                       (pb[:, 1] - pa[:, 1]) * (po[:, 0] - pa[:, 0]))
        inside &= (value * side > 0) | ((value == 0) & (side > 0))
        weights[:, (e + 2) % 3] = value * side  # the opposite vertex's barycentric weight
    t, p, weights = t[inside], p[inside], weights[inside]
    cx, cy = cx[inside], cy[inside]
    weights /= np.abs(area[t])[:, None]
    z = (weights * v[f[t], 2]).sum(axis=1)
    sign = np.where(area[t] > 0, 1, -1).astype(np.int32)
    # The crossing counts for the nodes below it: k < (z - lo_z) / spacing.
    below = np.ceil((z - origin[2]) / spacing).astype(np.int64) - 1
    hit = below >= 0
    steps = np.zeros((nx, ny, nz), np.int32)
    np.add.at(steps, (cx[hit], cy[hit], np.minimum(below[hit], nz - 1)), sign[hit])
    # Node k counts the crossings at or above its own slot: a cumulative sum from the top.
    return np.flip(np.cumsum(np.flip(steps, axis=2), axis=2), axis=2).astype(np.int32)

"""Subdivision of triangle meshes: uniform midpoint subdivision and red-green refinement.

* :func:`subdivide`: every triangle -> 4 at its edges' midpoints, ``levels`` times, as a
  sparse linear operator on the vertices; :func:`subdivision_barycentrics` and
  :func:`descend` say where its faces lie in the coarse ones.
* :func:`refine`: one level of red-green refinement of marked faces (no T-junction, so a
  closed, edge-manifold surface stays so).

Faces are (F, 3) int64, counter-clockwise; orientation is kept.
"""

from __future__ import annotations

import numpy as np

from avatar.geometry.mesh import unique_rows


def subdivide(faces: np.ndarray, n_vertices: int, levels: int):
    """Midpoint subdivision (each triangle -> 4), as a linear operator on the vertices.

    Args:
        faces: (F, 3) int; n_vertices: V.
        levels: how many times.

    Returns:
        faces (F * 4**levels, 3) int64 and a sparse (V', V) matrix S with ``S @ vertices``
        the subdivided vertices; the first V rows are the identity (vertex i stays i).
    """
    import scipy.sparse

    f = np.asarray(faces, np.int64)
    op = scipy.sparse.identity(n_vertices, format="csr")
    for _ in range(levels):
        n = op.shape[0]
        e = np.concatenate((f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]))
        key, inverse = unique_rows(np.sort(e, axis=1), return_inverse=True)
        mid = n + inverse.reshape(3, -1).T  # (F, 3) midpoints of edges 01, 12, 20
        rows = np.concatenate((np.arange(n), np.repeat(n + np.arange(len(key)), 2)))
        cols = np.concatenate((np.arange(n), key.ravel()))
        vals = np.concatenate((np.ones(n), np.full(2 * len(key), 0.5)))
        step = scipy.sparse.csr_matrix((vals, (rows, cols)), shape=(n + len(key), n))
        op = (step @ op).tocsr()
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        ab, bc, ca = mid[:, 0], mid[:, 1], mid[:, 2]
        f = np.concatenate((np.stack((a, ab, ca), 1), np.stack((ab, b, bc), 1),
                            np.stack((ca, bc, c), 1), np.stack((ab, bc, ca), 1)))
    return f, op


# Corner barycentrics of midpoint subdivision's four children in their parent (the order of
# subdivide: (a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca)).
_H = 0.5
_CHILD_BARY = np.array([
    [[1, 0, 0], [_H, _H, 0], [_H, 0, _H]],
    [[_H, _H, 0], [0, 1, 0], [0, _H, _H]],
    [[_H, 0, _H], [0, _H, _H], [0, 0, 1]],
    [[_H, _H, 0], [0, _H, _H], [_H, 0, _H]],
], np.float64)


def subdivision_barycentrics(num_faces: int, levels: int) -> tuple[np.ndarray, np.ndarray]:
    """Where the corners of :func:`subdivide`'s faces lie in the coarse faces.

    Args:
        num_faces: F0 coarse faces; levels: subdivisions.

    Returns:
        root: (F0 * 4**levels,) int64 the coarse face each subdivided face lies in;
        bary: (F0 * 4**levels, 3, 3) float64, row k the barycentric coordinates of corner k in
        its coarse face.
    """
    bary = np.broadcast_to(np.eye(3), (num_faces, 3, 3)).copy()
    for _ in range(int(levels)):
        bary = np.concatenate([_CHILD_BARY[b] @ bary for b in range(4)])
    return np.arange(len(bary)) % num_faces, bary


def descend(face: np.ndarray, bary: np.ndarray, num_faces: int, levels: int):
    """Points given in coarse faces -> the same points in the faces of
    :func:`subdivide` ``levels`` times.

    Args:
        face: (T,) int64 coarse face indices (of F0 = ``num_faces``); bary: (T, 3) barycentric
            coordinates in them.

    Returns:
        face (T,) int64 indices of the subdivided faces, bary (T, 3) float64 in them.
    """
    f = np.asarray(face, np.int64).copy()
    b = np.asarray(bary, np.float64).copy()
    for k in range(int(levels)):
        # The child containing the point (the corner children when a coordinate >= 1/2) and the
        # point's coordinates in it (see _CHILD_BARY for the children's corners).
        block = np.full(len(f), 3)
        for c in (2, 1, 0):
            block[b[:, c] >= 0.5] = c
        nb = np.empty_like(b)
        c0, c1, c2 = block == 0, block == 1, block == 2
        mid = block == 3
        nb[c0] = np.stack((1 - 2 * b[c0, 1] - 2 * b[c0, 2], 2 * b[c0, 1], 2 * b[c0, 2]), 1)
        nb[c1] = np.stack((2 * b[c1, 0], 1 - 2 * b[c1, 0] - 2 * b[c1, 2], 2 * b[c1, 2]), 1)
        nb[c2] = np.stack((2 * b[c2, 0], 2 * b[c2, 1], 1 - 2 * b[c2, 0] - 2 * b[c2, 1]), 1)
        nb[mid] = np.stack((1 - 2 * b[mid, 2], 1 - 2 * b[mid, 0], 1 - 2 * b[mid, 1]), 1)
        nb = np.clip(nb, 0.0, None)
        b = nb / nb.sum(axis=1, keepdims=True)
        f = block * (num_faces * 4 ** k) + f
    return f, b


def _edges(faces: np.ndarray) -> np.ndarray:
    """(F, 3, 2) the directed edges (a, b), (b, c), (c, a) of each face."""
    return np.stack((faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]), axis=1)


def refine(faces: np.ndarray, n_vertices: int, marked: np.ndarray):
    """One level of red-green refinement.

    Marked faces are split 1-to-4 (their edges' midpoints); a face with two split edges is
    split 1-to-4 too (repeatedly, until none is left), a face with one is bisected: no
    T-junction, so a closed, edge-manifold surface stays so.

    Args:
        faces: (F, 3) int64; n_vertices: V; marked: (F,) bool.

    Returns:
        faces (F', 3) int64 (orientation kept), edges (E, 2) int64 the split edges (new
        vertex V + i is the midpoint of edges[i]), parent (F',) int64 the face each came from,
        corner (F', 3, 2) int64 the new faces' corners as pairs of the parent's corner slots
        (i, j) in 0..2: the corner is the midpoint of slots i and j (i == j: the corner itself).
    """
    faces = np.asarray(faces, np.int64)
    e = _edges(faces)
    key = np.sort(e, axis=2)
    flat = key[:, :, 0] * n_vertices + key[:, :, 1]
    uniq, inv = np.unique(flat.ravel(), return_inverse=True)
    inv = inv.reshape(-1, 3)
    split = np.zeros(len(uniq), bool)
    marked = np.asarray(marked, bool).copy()
    while True:
        split[inv[marked].ravel()] = True
        count = split[inv].sum(axis=1)
        grow = (count == 2) & ~marked
        if not grow.any():
            break
        marked |= grow
    count = split[inv].sum(axis=1)
    new_id = np.full(len(uniq), -1, np.int64)
    new_id[split] = n_vertices + np.arange(int(split.sum()))
    mid = new_id[inv]  # (F, 3): midpoint vertex of edge slot k (a-b, b-c, c-a) or -1
    out, parent, corner = [], [], []
    keep = count == 0
    out.append(faces[keep])
    parent.append(np.flatnonzero(keep))
    corner.append(np.broadcast_to(np.array([[0, 0], [1, 1], [2, 2]]), (int(keep.sum()), 3, 2)))
    full = count == 3
    a, b, c = faces[full, 0], faces[full, 1], faces[full, 2]
    ab, bc, ca = mid[full, 0], mid[full, 1], mid[full, 2]
    pf = np.flatnonzero(full)
    for tri, cor in (((a, ab, ca), [[0, 0], [0, 1], [2, 0]]),
                     ((b, bc, ab), [[1, 1], [1, 2], [0, 1]]),
                     ((c, ca, bc), [[2, 2], [2, 0], [1, 2]]),
                     ((ab, bc, ca), [[0, 1], [1, 2], [2, 0]])):
        out.append(np.stack(tri, axis=1))
        parent.append(pf)
        corner.append(np.broadcast_to(np.array(cor), (len(pf), 3, 2)))
    one = count == 1
    for slot in range(3):  # the split edge is slot s: (corner s, corner s+1)
        sel = one & (mid[:, slot] >= 0)
        if not sel.any():
            continue
        s0, s1, s2 = slot, (slot + 1) % 3, (slot + 2) % 3
        x, y, z, m = faces[sel, s0], faces[sel, s1], faces[sel, s2], mid[sel, slot]
        ps = np.flatnonzero(sel)
        out += [np.stack((x, m, z), axis=1), np.stack((m, y, z), axis=1)]
        parent += [ps, ps]
        corner += [np.broadcast_to(np.array([[s0, s0], [s0, s1], [s2, s2]]), (len(ps), 3, 2)),
                   np.broadcast_to(np.array([[s0, s1], [s1, s1], [s2, s2]]), (len(ps), 3, 2))]
    edges = np.stack((uniq[split] // n_vertices, uniq[split] % n_vertices), axis=1)
    return (np.concatenate(out).astype(np.int64), edges, np.concatenate(parent).astype(np.int64),
            np.concatenate(corner).astype(np.int64))

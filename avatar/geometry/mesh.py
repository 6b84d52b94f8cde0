"""Measures and checks of triangle meshes: validation, areas, normals, volume, components.

Shapes: vertices (V, 3) float, faces (F, 3) int (counter-clockwise seen from outside), in the
mesh's unit (metres in the toolkit's world frame, :mod:`avatar.geometry.frames`).
"""

from __future__ import annotations

import numpy as np


def as_mesh(vertices, faces, name: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """Validated (V, 3) float64 C-contiguous vertices and (F, 3) int64 faces."""
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"{name} vertices must have shape (V, 3), got {v.shape}")
    if len(v) == 0:
        raise ValueError(f"{name} is empty: it has no vertices")
    if not np.issubdtype(v.dtype, np.number) or np.iscomplexobj(v):
        raise ValueError(f"{name} vertices must be real numbers, got dtype {v.dtype}")
    v = np.ascontiguousarray(v, dtype=np.float64)
    if not np.isfinite(v).all():
        bad = int((~np.isfinite(v).all(axis=1)).sum())
        raise ValueError(f"{name} has {bad} non-finite vertices (NaN or Inf)")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"{name} faces must have shape (F, 3), got {f.shape}")
    if len(f) == 0:
        raise ValueError(f"{name} is empty: it has no faces")
    if f.dtype == bool or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{name} faces must be integer vertex indices, got dtype {f.dtype}")
    lo, hi = int(f.min()), int(f.max())
    if lo < 0 or hi >= len(v):
        raise ValueError(f"{name} faces index vertices out of range: indices span [{lo}, {hi}] "
                         f"but the mesh has {len(v)} vertices")
    return v, np.ascontiguousarray(f, dtype=np.int64)


def as_points(points, name: str = "points", min_count: int = 1) -> np.ndarray:
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {p.shape}")
    if len(p) < min_count:
        raise ValueError(f"{name} must hold at least {min_count} point(s), got {len(p)}")
    if not np.issubdtype(p.dtype, np.number) or np.iscomplexobj(p):
        raise ValueError(f"{name} must be real numbers, got dtype {p.dtype}")
    p = np.ascontiguousarray(p, dtype=np.float64)
    if not np.isfinite(p).all():
        raise ValueError(f"{name} holds non-finite values (NaN or Inf)")
    return p


def face_areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F,) float64 triangle areas of (V, 3) vertices and (F, 3) faces."""
    t = v[f]
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


def face_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F, 3) float64 unit face normals (right-hand winding; zero-area faces: ~0)."""
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) float32 area-weighted unit vertex normals."""
    tri = vertices[faces].astype(np.float64)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros((len(vertices), 3))
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return (vn / np.where(norm > 0, norm, 1.0)).astype(np.float32)


def signed_volume(vertices, faces) -> float:
    """Enclosed volume of a closed mesh (positive when its faces wind outwards)."""
    tri = np.asarray(vertices, np.float64)[np.asarray(faces)]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


def run_positions(counts: np.ndarray) -> np.ndarray:
    """Each element's position within its run, for runs of ``counts`` (N,) non-negative ints
    laid end to end: ``concatenate([arange(c) for c in counts])`` (sum(counts),) int64."""
    c = np.asarray(counts, np.int64)
    return np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)


def unique_rows(rows: np.ndarray, return_inverse: bool = False, return_counts: bool = False):
    """``np.unique(rows, axis=0, ...)`` of (N, K) non-negative integers, 5-10x faster.

    Each row is packed into one int64 key (base ``max + 1``, so the keys sort as the rows do
    lexicographically) and the 1-D keys are made unique; the results are those of
    ``np.unique(..., axis=0)``: the sorted unique rows (M, K) int64, then, as asked, the
    (N,) inverse and the (M,) counts. Rows whose keys would overflow int64 take numpy's path.
    """
    r = np.asarray(rows, np.int64)
    if r.ndim != 2 or len(r) == 0 or r.min() < 0 or (int(r.max()) + 1) ** r.shape[1] >= 2 ** 63:
        return np.unique(r, axis=0, return_inverse=return_inverse, return_counts=return_counts)
    base = np.int64(int(r.max()) + 1)
    key = r[:, 0].copy()
    for k in range(1, r.shape[1]):
        key = key * base + r[:, k]
    out = np.unique(key, return_index=True, return_inverse=return_inverse,
                    return_counts=return_counts)
    result = (r[out[1]],)
    if return_inverse:
        result += (out[2].reshape(-1),)
    if return_counts:
        result += (out[-1],)
    return result if len(result) > 1 else result[0]


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """(E, 2) int64 sorted vertex pairs of the edges of (F, 3) ``faces``, each once, in
    lexicographic order."""
    f = np.asarray(faces, np.int64)
    return unique_rows(np.sort(np.concatenate((f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]])), 1))


def degenerate_faces(v: np.ndarray, f: np.ndarray) -> int:
    """How many of (F, 3) faces have no area (twice the area under 1e-14, the mesh's unit)."""
    t = np.asarray(v, np.float64)[np.asarray(f, np.int64)]
    cross = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    return int((np.linalg.norm(cross, axis=1) < 1e-14).sum())


def half_edges(faces: np.ndarray) -> np.ndarray:
    """(3F, 2) int64 directed half-edges of (F, 3) faces, face by face: half-edge ``h`` runs
    from corner ``h % 3`` of face ``h // 3`` to its next corner."""
    f = np.asarray(faces, np.int64)
    return np.stack((f, np.roll(f, -1, axis=1)), axis=2).reshape(-1, 2)


def boundary_half_edges(faces: np.ndarray) -> np.ndarray:
    """(H,) int64 indices into :func:`half_edges` of the half-edges whose twin (b -> a) is
    not in ``faces``: the boundary of an open, consistently wound surface, in order."""
    corner = half_edges(faces)
    n = int(corner.max()) + 1 if len(corner) else 0
    return np.flatnonzero(~np.isin(corner[:, 1] * n + corner[:, 0],
                                   corner[:, 0] * n + corner[:, 1]))


def boundary_loops(faces: np.ndarray) -> tuple[list, bool]:
    """The boundary of (F, 3) faces walked into loops: each boundary half-edge is followed
    by one that starts where it ends (the first such, in order), from the first half-edge not
    yet walked.

    Returns:
        loops: list of (L,) int64 indices into :func:`half_edges`, in walk order (vertex
        ``half_edges(faces)[loop, 0]`` is the loop's ring); closed: every walk ended where it
        began (False: a boundary that is not a loop, the surface was not closed before).
    """
    corner = half_edges(faces)
    boundary = boundary_half_edges(faces)
    outgoing: dict[int, list[int]] = {}
    for e in boundary:
        outgoing.setdefault(int(corner[e, 0]), []).append(int(e))
    loops, closed = [], True
    for start in boundary:
        start = int(start)
        if start not in outgoing.get(int(corner[start, 0]), []):
            continue  # already in a loop
        loop, e = [], start
        while True:
            outgoing[int(corner[e, 0])].remove(e)
            loop.append(e)
            nxt = outgoing.get(int(corner[e, 1]), [])
            if not nxt:
                break
            e = nxt[0]
        closed &= bool(corner[loop[-1], 1] == corner[loop[0], 0])
        loops.append(np.asarray(loop, np.int64))
    return loops, closed


def fan_faces(ring: np.ndarray, centre: int) -> np.ndarray:
    """(L, 3) int64 faces closing a hole whose kept faces run ``ring[i] -> ring[i + 1]`` (a
    boundary loop's vertices, :func:`boundary_loops`) with a fan round vertex ``centre``,
    wound as the faces round it."""
    ring = np.asarray(ring, np.int64)
    return np.stack((np.roll(ring, -1), ring, np.full(len(ring), centre, np.int64)), axis=1)


def face_components(faces: np.ndarray) -> np.ndarray:
    """Connected-component label of every face (faces sharing a vertex are connected).

    Args:
        faces: (F, 3) int.

    Returns:
        (F,) int64 labels, 0..C-1.
    """
    import scipy.sparse
    from scipy.sparse.csgraph import connected_components

    faces = np.asarray(faces, dtype=np.int64)
    n = int(faces.max()) + 1 if len(faces) else 0
    edges = np.concatenate((faces[:, [0, 1]], faces[:, [1, 2]]))
    graph = scipy.sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    face_labels = labels[faces[:, 0]]
    return np.unique(face_labels, return_inverse=True)[1].astype(np.int64)


def largest_component(faces: np.ndarray) -> np.ndarray:
    """(K,) int64 indices of the faces of the largest connected component of (F, 3) faces."""
    labels = face_components(faces)
    return np.flatnonzero(labels == np.bincount(labels).argmax())


def mesh_checks(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Topology and sanity checks of a triangle mesh.

    Args:
        vertices: (V, 3) float. faces: (F, 3) int.

    Returns:
        dict with ``vertices``, ``faces``, ``finite``, ``watertight`` (every edge shared by
        exactly two faces, consistently oriented), ``edge_manifold``, ``winding_consistent``,
        ``components``, ``volume`` (m^3, positive when normals point outwards), ``degenerate_faces``.
    """
    faces = np.asarray(faces, dtype=np.int64)
    v = np.asarray(vertices, dtype=np.float64)
    edges = np.concatenate((faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]))
    undirected = np.sort(edges, axis=1)
    _, counts = unique_rows(undirected, return_counts=True)
    edge_manifold = bool((counts == 2).all())
    # Consistent winding: each directed edge appears once (its twin runs the other way).
    _, dcounts = unique_rows(edges, return_counts=True)
    winding = bool((dcounts == 1).all()) and edge_manifold
    components = int(face_components(faces).max()) + 1 if len(faces) else 0
    volume = signed_volume(v, faces) if len(faces) else 0.0
    return {
        "vertices": int(len(v)), "faces": int(len(faces)),
        "finite": bool(np.isfinite(v).all()),
        "watertight": edge_manifold and winding and len(faces) > 0,
        "edge_manifold": edge_manifold, "winding_consistent": winding,
        "components": int(components), "volume_m3": volume,
        "degenerate_faces": degenerate_faces(v, faces),
    }


def neighbour_average(faces: np.ndarray, n: int, dtype=np.float64):
    """(n, n) sparse CSR matrix that averages each vertex's edge neighbours (uniform weights;
    rows of isolated vertices are zero). ``faces``: (F, 3) int."""
    import scipy.sparse

    f = np.asarray(faces, np.int64)
    e = np.concatenate((f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]))
    e = np.concatenate((e, e[:, ::-1]))
    adj = scipy.sparse.csr_matrix((np.ones(len(e), dtype), (e[:, 0], e[:, 1])), shape=(n, n))
    adj.data[:] = 1.0
    deg = np.asarray(adj.sum(axis=1)).ravel()
    return (scipy.sparse.diags(1.0 / np.maximum(deg, 1)).astype(dtype) @ adj).tocsr()


def harmonic_fill(faces: np.ndarray, values: np.ndarray, free: np.ndarray) -> np.ndarray:
    """Values on a mesh's vertices, fixed where ``free`` is False and harmonic where it is True
    (each free vertex the mean of its edge neighbours: the smoothest fill of the free region
    that meets the fixed values at its border, solved exactly).

    Args:
        faces: (F, 3) int. values: (N, ...) float the fixed values (the free rows are ignored).
        free: (N,) bool.

    Returns:
        (N, ...) float64. A free vertex with no path to a fixed one takes 0.
    """
    import scipy.sparse
    import scipy.sparse.linalg

    values = np.asarray(values, np.float64)
    free = np.asarray(free, bool)
    out = values.copy()
    if not free.any():
        return out
    flat = out.reshape(len(out), -1)
    m = neighbour_average(faces, len(values))
    fi, ci = np.flatnonzero(free), np.flatnonzero(~free)
    # (1 + 1e-9) I - M: regular also for a free component with no fixed border, which
    # takes ~0; elsewhere the change is far below float32 resolution
    a = ((1.0 + 1e-9) * scipy.sparse.identity(len(fi), format="csr") - m[fi][:, fi]).tocsc()
    rhs = m[fi][:, ci] @ flat[ci]
    solved = scipy.sparse.linalg.spsolve(a, rhs)
    flat[fi] = np.asarray(solved).reshape(len(fi), -1)
    return flat.reshape(out.shape)


def taubin_smooth(vertices: np.ndarray, faces: np.ndarray, iterations: int,
                  lam: float = 0.5, mu: float = -0.53, movable: np.ndarray | None = None
                  ) -> np.ndarray:
    """Taubin's lambda|mu smoothing: (V, 3) vertices after ``iterations`` pairs of uniform
    Laplacian steps, one shrinking by ``lam`` and one growing by ``mu`` (|mu| > lam), so
    sharp creases soften while the volume stays (a sphere keeps its radius within 1% at 30
    iterations). Topology is unchanged; faces (F, 3) only give the neighbours. ``movable``:
    (V,) bool, or None for all: only these vertices move, the rest hold them.
    """
    v = np.asarray(vertices, np.float64).copy()
    if iterations <= 0:
        return v
    avg = neighbour_average(faces, len(v))
    step = 1.0 if movable is None else np.asarray(movable, np.float64)[:, None]
    for _ in range(int(iterations)):
        v = v + step * lam * (avg @ v - v)
        v = v + step * mu * (avg @ v - v)
    return v

"""Implicit surfaces to clean meshes: coarse-to-fine (octree) grid evaluation, marching cubes,
and the cleanup that keeps the result one watertight, edge-manifold component.

Grid convention: a grid of ``shape`` = (nx + 1, ny + 1, nz + 1) points, point ``(i, j, k)`` at
``lo + h * (i, j, k)``; values > 0 are inside.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from avatar.errors import MeshError
from avatar.geometry.mesh import signed_volume, unique_edges, unique_rows

#: ``evaluate(indices (N, 3) int64 grid points) -> (N,) float values (> 0 inside)``.
GridFunction = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class GridEvaluation:
    """Values on a grid and what they cost.

    Attributes:
        values: (nx + 1, ny + 1, nz + 1) float32, > 0 inside.
        queries: grid points the function was asked for.
        points: grid points in total (a dense evaluation asks for all of them).
        levels: evaluations per level, coarse first.
        seconds: wall time.
    """

    values: np.ndarray
    queries: int
    points: int
    levels: tuple
    seconds: float


def dense_grid(evaluate: GridFunction, cells: tuple[int, int, int],
               chunk: int = 1 << 20) -> GridEvaluation:
    """Every point of a grid of ``cells`` = (nx, ny, nz) cells (the reference procedure)."""
    t0 = time.perf_counter()
    shape = tuple(int(c) + 1 for c in cells)
    total = int(np.prod(shape))
    values = np.empty(total, np.float32)
    for s in range(0, total, chunk):
        flat = np.arange(s, min(total, s + chunk))
        values[s:s + len(flat)] = evaluate(np.stack(np.unravel_index(flat, shape), axis=1))
    return GridEvaluation(values.reshape(shape), total, total, (total,), time.perf_counter() - t0)


def _upsample(values: np.ndarray) -> np.ndarray:
    """(a+1, b+1, c+1) -> (2a+1, 2b+1, 2c+1): the old points at even indices, the new ones
    linearly interpolated along each axis."""
    out = values
    for axis in range(3):
        n = out.shape[axis]
        shape = list(out.shape)
        shape[axis] = 2 * n - 1
        up = np.empty(shape, np.float32)
        even = [slice(None)] * 3
        odd = [slice(None)] * 3
        even[axis] = slice(0, None, 2)
        odd[axis] = slice(1, None, 2)
        a = [slice(None)] * 3
        b = [slice(None)] * 3
        a[axis] = slice(0, -1)
        b[axis] = slice(1, None)
        up[tuple(even)] = out
        up[tuple(odd)] = 0.5 * (out[tuple(a)] + out[tuple(b)])
        out = up
    return out


def dilate_cube(mask: np.ndarray, iterations: int = 1) -> np.ndarray:
    """(X, Y, Z) bool -> the same dilated by a 3x3x3 cube ``iterations`` times (as
    ``scipy.ndimage.binary_dilation(mask, np.ones((3, 3, 3)), iterations)``, border outside):
    three 1-D dilations per iteration, as the cube is separable."""
    out = np.asarray(mask, bool).copy()
    for _ in range(int(iterations)):
        for axis in range(3):
            grown = out.copy()
            lo = [slice(None)] * 3
            hi = [slice(None)] * 3
            lo[axis], hi[axis] = slice(0, -1), slice(1, None)
            grown[tuple(lo)] |= out[tuple(hi)]
            grown[tuple(hi)] |= out[tuple(lo)]
            out = grown
    return out


def cell_points(cells: np.ndarray) -> np.ndarray:
    """(a, b, c) bool cells of a grid -> (2a+1, 2b+1, 2c+1) bool: every point of the grid
    twice as fine that lies on a marked cell (its corners, edge, face and centre points)."""
    cells = np.asarray(cells, bool)
    a, b, c = cells.shape
    out = np.zeros((2 * a + 1, 2 * b + 1, 2 * c + 1), bool)
    for i in range(3):
        for j in range(3):
            for k in range(3):
                out[i:i + 2 * a:2, j:j + 2 * b:2, k:k + 2 * c:2] |= cells
    return out


def octree_grid(evaluate: GridFunction, coarse_cells: tuple[int, int, int], levels: int,
                band: int = 1) -> GridEvaluation:
    """Coarse-to-fine evaluation of a grid of ``coarse_cells * 2**levels`` cells.

    The coarse grid is evaluated everywhere. At each finer level only the cells whose corners
    disagree about inside/outside (dilated by ``band`` cells, to catch features thinner than
    a coarse cell next to the surface) are split and their new points evaluated; everywhere
    else the new points take the interpolated value of their corners, whose sign they share.
    The zero crossings, hence the marching-cubes surface, are those of the dense grid wherever
    a coarse cell's corners see the surface (a feature fully inside one coarse cell, away
    from any crossing, is missed: choose the coarse cell smaller than the thinnest part).

    Args:
        evaluate: the function (see :data:`GridFunction`), called with FINAL-grid indices.
        coarse_cells: (nx, ny, nz) cells of the coarse grid.
        levels: number of halvings.
        band: dilation of the refined region, coarse-level cells.

    Returns:
        :class:`GridEvaluation` of the final grid.
    """
    t0 = time.perf_counter()
    stride = 2 ** int(levels)
    shape = tuple(int(c) + 1 for c in coarse_cells)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    values = np.asarray(evaluate(idx * stride), np.float32).reshape(shape)
    counts = [int(values.size)]
    while stride > 1:
        inside = values > 0
        corners = [inside[i:i + inside.shape[0] - 1, j:j + inside.shape[1] - 1,
                          k:k + inside.shape[2] - 1]
                   for i in (0, 1) for j in (0, 1) for k in (0, 1)]
        any_in = np.logical_or.reduce(corners)
        all_in = np.logical_and.reduce(corners)
        mixed = any_in & ~all_in
        if band > 0 and mixed.any():
            mixed = dilate_cube(mixed, band)
        fine = _upsample(values)
        half = stride // 2
        if mixed.any():
            refine = cell_points(mixed)
            refine[::2, ::2, ::2] = False  # known points
            new = np.argwhere(refine)
            fine[refine] = np.asarray(evaluate(new * half), np.float32)
            counts.append(int(len(new)))
        else:
            counts.append(0)
        values = fine
        stride = half
    return GridEvaluation(values, int(sum(counts)), int(values.size), tuple(counts),
                          time.perf_counter() - t0)


# ----------------------------------------------------------------------------------------------
# Mesh cleanup


def compact(vertices: np.ndarray, faces: np.ndarray):
    """Drop unreferenced vertices: -> (vertices, re-indexed faces)."""
    used = np.unique(faces)
    remap = np.full(len(vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[faces]


def largest(faces: np.ndarray) -> np.ndarray:
    """The faces of the largest connected component."""
    from avatar.geometry.mesh import largest_component

    return faces[largest_component(faces)]


def drop_duplicate_faces(faces: np.ndarray) -> np.ndarray:
    """Remove every face whose three vertices another face also uses (quadric decimation
    occasionally folds a pocket flat into two coincident faces; removing both closes it)."""
    key = np.sort(faces, axis=1)
    _, inverse, counts = unique_rows(key, return_inverse=True, return_counts=True)
    return faces[counts[inverse.ravel()] == 1]


def collapse_short_edges(vertices, faces, min_length=1e-5, passes=5):
    """Collapse edges shorter than ``min_length`` metres (quadric decimation leaves a few
    micrometre edges, which loaders that weld vertices by rounded position would fuse)."""
    v, f = np.array(vertices, np.float64), np.asarray(faces, np.int64)
    for _ in range(passes):
        e = unique_edges(f)
        short = e[np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1) < min_length]
        if not len(short):
            break
        target = np.arange(len(v))
        used = np.zeros(len(v), bool)
        for a, b in short:  # an independent set of edges per pass
            if not (used[a] or used[b]):
                used[a] = used[b] = True
                target[b] = a
                v[a] = 0.5 * (v[a] + v[b])
        f = target[f]
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
        f = drop_duplicate_faces(f)
        v, f = compact(v, f)
    return v, f


def split_nonmanifold_edges(vertices, faces, separation: float = 1e-4):
    """Separate the sheets that meet at edges of more than two faces.

    Quadric decimation now and then pinches two close sheets of a surface (an arm against
    the torso) into one edge of four faces. Around each vertex of such an edge, its faces are
    grouped into fans joined through edges of exactly two faces; every fan but the first gets
    its own copy of the vertex, moved ``separation`` metres along the fan's mean normal. The
    sheets then touch without sharing an edge: every edge has two faces again, and the surface
    stays closed. Where no edge has more than two faces, the input is returned unchanged.

    Args:
        vertices: (V, 3) float; faces: (F, 3) int64, consistently oriented.
        separation: how far the copies move apart, metres.

    Returns:
        (vertices (V', 3) float64, faces (F, 3) int64), V' >= V.
    """
    from avatar.geometry.mesh import face_normals

    v, f = np.array(vertices, np.float64), np.array(faces, np.int64)
    corner_edges = np.stack((f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]), axis=1)  # (F, 3, 2)
    keys = np.sort(corner_edges, axis=2).reshape(-1, 2)
    edges, inverse, counts = unique_rows(keys, return_inverse=True, return_counts=True)
    bad = counts > 2
    if not bad.any():
        return v, f
    normals = face_normals(v, f)
    edge_of = inverse.reshape(-1, 3)  # (F, 3) edge index of each face's edges
    manifold = counts == 2
    new_vertices = [v]
    count = len(v)
    for vertex in np.unique(edges[bad]):
        around = np.flatnonzero((f == vertex).any(axis=1))
        # Union the faces around the vertex that share one of its two-face edges.
        parent = {int(x): int(x) for x in around}

        def root(x):
            while parent[x] != x:
                parent[x] = parent[parent[x]]
                x = parent[x]
            return x

        by_edge: dict[int, int] = {}
        for face in around:
            for k in range(3):
                e = int(edge_of[face, k])
                if not manifold[e] or vertex not in edges[e]:
                    continue
                if e in by_edge:
                    parent[root(int(face))] = root(by_edge[e])
                else:
                    by_edge[e] = int(face)
        groups: dict[int, list[int]] = {}
        for face in around:
            groups.setdefault(root(int(face)), []).append(int(face))
        for fan in list(groups.values())[1:]:
            n = normals[fan].sum(axis=0)
            n /= max(np.linalg.norm(n), 1e-12)
            new_vertices.append((v[vertex] + separation * n)[None])
            rows = np.asarray(fan)
            f[rows] = np.where(f[rows] == vertex, count, f[rows])
            count += 1
    return np.concatenate(new_vertices), f


def is_clean(vertices, faces) -> bool:
    """One watertight, edge-manifold component with finite vertices."""
    from avatar.geometry.mesh import mesh_checks

    c = mesh_checks(vertices, faces)
    return bool(c["finite"] and c["watertight"] and c["edge_manifold"] and c["components"] == 1)


def simplify(verts, faces, target_faces: int):
    """Quadric decimation to about ``target_faces``, or None if every try broke the surface.

    Quadric decimation occasionally pinches two nearby sheets into a non-manifold edge: the
    sheets are separated there (:func:`split_nonmanifold_edges`; tiny pieces held on only by
    such an edge are dropped), or another aggressiveness or target is tried."""
    import fast_simplification

    for agg, factor in ((7.0, 1.0), (3.0, 1.0), (7.0, 0.85)):
        sv, sf = fast_simplification.simplify(verts, faces,
                                              target_count=int(factor * target_faces), agg=agg)
        sf = drop_duplicate_faces(np.asarray(sf, np.int64))
        if not len(sf):
            continue
        sv, sf = compact(np.asarray(sv, np.float64), largest(sf))
        sv, sf = collapse_short_edges(sv, sf)
        if is_clean(sv, sf):
            return sv, sf
        # Separated, the pinched sheets leave the surface whole; what they held on (4-face
        # bubbles of decimation) falls away as components of its own.
        sv, sf = split_nonmanifold_edges(sv, sf)
        sv, sf = compact(sv, largest(sf))
        if is_clean(sv, sf):
            return sv, sf
    return None


def grid_surface(values: np.ndarray, lo: np.ndarray, h, eps: float = 1e-4
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of ``values`` (> 0 inside) at level 0 -> the largest component,
    outward-oriented: (vertices (V, 3) float64 in the grid's frame, faces (F, 3) int64).

    ``h``: grid spacing (a number, or (3,) per axis). ``eps``: every value is kept at least
    this far from the level, so marching-cubes vertices stay apart (a value at 0 would put the
    vertices of all its edges on its node). Raises MeshError when there is no surface.
    """
    from skimage import measure

    values = np.asarray(values, np.float32)
    if not (values.max() > 0 > values.min()):
        raise MeshError("the implicit surface is empty or fills its whole grid: nothing to mesh")
    spacing = np.broadcast_to(np.asarray(h, np.float64), (3,))
    values = np.where(np.abs(values) < eps, np.where(values < 0, -eps, eps), values)
    verts, faces, _, _ = measure.marching_cubes(values, 0.0, spacing=tuple(spacing),
                                                allow_degenerate=False)
    verts = verts.astype(np.float64) + np.asarray(lo, np.float64)
    verts, faces = compact(verts, largest(faces.astype(np.int64)))
    if signed_volume(verts, faces) < 0:
        faces = faces[:, ::-1].copy()
    return verts, faces

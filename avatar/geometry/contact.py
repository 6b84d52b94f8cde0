"""Parting a reconstructed surface where two body parts touch (a forearm on the waist, a hand
on the hip, the thighs).

The body network's surface is one closed sheet: where the photo shows a forearm resting on the
waist, the sheet runs from one to the other. Skinned as it is, re-posing the arm stretches that
bridge into a web (tens of times its length), and no skin weights can mend it: any weighting
stretches a bridge between parts that move apart. So the bridge is cut: its edges are found
through the fitted body, the faces that hold them are removed, and each side's hole is closed
with its own cap, which moves with its side.

A surface edge is a *contact* when its two ends lie nearest body vertices that are far apart
**along** the body (its mesh graph), though the edge itself is a few millimetres long: the
forearm's and the waist's skin meet only through the shoulder, some 40 cm round. Concave
joints (armpit, crotch, neck) join body vertices a few centimetres apart along the body and are
kept: they are one surface that bends.

Frames and units: whatever the vertices are in (the pipeline passes world metres); the
geodesic bound is in the same unit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avatar.geometry.mesh import (boundary_half_edges, boundary_loops, degenerate_faces,
                                  face_components, fan_faces, half_edges, mesh_checks,
                                  neighbour_average, taubin_smooth, unique_edges)


def body_graph(vertices: np.ndarray, faces: np.ndarray):
    """(B, B) sparse CSR graph of a body mesh's edges, weighted by their lengths."""
    import scipy.sparse

    e = unique_edges(faces)
    v = np.asarray(vertices, np.float64)
    length = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    n = len(v)
    return scipy.sparse.coo_matrix((np.r_[length, length], (np.r_[e[:, 0], e[:, 1]],
                                                            np.r_[e[:, 1], e[:, 0]])),
                                   shape=(n, n)).tocsr()


def along_body(graph, source: np.ndarray, target: np.ndarray, bound: float,
               chunk: int = 128) -> np.ndarray:
    """(N,) distance along the body graph (:func:`body_graph`) from body vertex ``source[i]``
    to ``target[i]``, inf where it exceeds ``bound`` (and between vertices of two separate
    components of the graph). Bounded Dijkstra from each distinct source."""
    from scipy.sparse.csgraph import dijkstra

    source = np.asarray(source, np.int64)
    target = np.asarray(target, np.int64)
    out = np.full(len(source), np.inf)
    if len(source) == 0:
        return out
    starts, which = np.unique(source, return_inverse=True)
    for s in range(0, len(starts), chunk):
        rows = starts[s:s + chunk]
        dist = dijkstra(graph, indices=rows, limit=bound)
        sel = np.flatnonzero((which >= s) & (which < s + len(rows)))
        out[sel] = dist[which[sel] - s, target[sel]]
    return out


def contact_edges(vertices: np.ndarray, faces: np.ndarray, nearest: np.ndarray,
                  body_vertices: np.ndarray, body_faces: np.ndarray, bound: float = 0.08,
                  graph=None, groups: np.ndarray | None = None,
                  across: float | None = None) -> np.ndarray:
    """The surface's edges that join parts of the body touching each other.

    Args:
        vertices: (V, 3), faces: (F, 3): the surface.
        nearest: (V,) int the body vertex nearest each surface vertex (its closest point's
            largest barycentric corner), or -1 for a vertex that takes part in no contact (too
            far from the body to say which part it belongs to).
        body_vertices: (B, 3), body_faces: (G, 3): the fitted body, same frame and pose.
        bound: an edge is a contact when its ends' body vertices lie farther apart than this
            along the body (its edge graph, :func:`body_graph`), while the edge itself and the
            gap between those body vertices in space are shorter (same unit as the vertices).
        graph: the body's :func:`body_graph`, when already made.
        groups, across: (V,) int the body part of each surface vertex and a bound (<=
            ``bound``) for edges whose ends lie on two parts, or None.

    Returns:
        (E, 2) int64 the contact edges (sorted pairs; E may be 0).
    """
    e = unique_edges(faces)
    nearest = np.asarray(nearest, np.int64)
    a, b = nearest[e[:, 0]], nearest[e[:, 1]]
    cand = np.flatnonzero((a != b) & (a >= 0) & (b >= 0))
    v = np.asarray(vertices, np.float64)
    bv = np.asarray(body_vertices, np.float64)
    short = np.linalg.norm(v[e[cand, 0]] - v[e[cand, 1]], axis=1) < bound
    close = np.linalg.norm(bv[a[cand]] - bv[b[cand]], axis=1) < bound
    cand = cand[short & close]
    if graph is None:
        graph = body_graph(bv, body_faces)
    limit = np.full(len(cand), bound)
    if groups is not None and across is not None:
        g = np.asarray(groups)
        limit[g[e[cand, 0]] != g[e[cand, 1]]] = min(across, bound)
    # Body vertices joined by k body edges each shorter than limit / k are nearer than the
    # limit along the body: those pairs (most of them) need no search.
    near = np.zeros(len(cand), bool)
    for lim in np.unique(limit):
        for k in (1, 2, 3):
            todo = np.flatnonzero((limit == lim) & ~near)
            if len(todo) == 0:
                break
            step = graph.tocsr(copy=True).astype(np.float32)
            step.data = (step.data < lim / k).astype(np.float32)
            step.eliminate_zeros()
            reach = step
            for _ in range(k - 1):
                reach = reach + reach @ step
            near[todo] = np.asarray(reach[a[cand[todo]], b[cand[todo]]]).ravel() > 0
    cand, limit = cand[~near], limit[~near]
    return e[cand[along_body(graph, a[cand], b[cand], bound) > limit]]


@dataclass(frozen=True)
class Parting:
    """A surface parted at its contacts (:func:`part_contacts`).

    Attributes:
        vertices: (V', 3) the kept vertices of the surface (those near a cap smoothed, see
            :func:`part_contacts`), then one centre per cap.
        faces: (F', 3) int64 (closed, edge-manifold, outward as the input's).
        kept: (Vk,) int64 the input vertex of each of the first Vk vertices.
        caps: list of (L,) int64 arrays: the loop (indices into ``vertices``) each cap closes
            with a fan round its centre, vertex ``Vk + i`` for cap ``i``.
        cap_faces: (F',) bool: faces of the caps.
        kept_faces: (F,) bool: the input faces kept (the first of ``faces``, in order).
        dropped_faces: input faces of the small pieces the cut left loose, dropped (a
            fingertip on the thigh, say); counted among the removed ones too.
    """

    vertices: np.ndarray
    faces: np.ndarray
    kept: np.ndarray
    caps: list
    cap_faces: np.ndarray
    kept_faces: np.ndarray
    dropped_faces: int = 0

    def report(self) -> dict:
        return {"caps": len(self.caps), "removed_faces": int((~self.kept_faces).sum()),
                "dropped_faces": int(self.dropped_faces), "cap_faces": int(self.cap_faces.sum())}


def _pinches(faces: np.ndarray) -> np.ndarray:
    """Vertices where the boundary of (F, 3) ``faces`` is not a simple loop: more than one
    boundary half-edge leaves them (two holes meet there)."""
    start = half_edges(faces)[boundary_half_edges(faces), 0]
    return np.flatnonzero(np.bincount(start) > 1) if len(start) else np.zeros(0, np.int64)


def _runs(groups: np.ndarray, shortest: int = 3) -> np.ndarray:
    """The loop's labels with runs shorter than ``shortest`` taken into the run before them
    (a vertex or two of a third part where a loop passes close by it), in loop order."""
    g = np.asarray(groups).copy()
    for _ in range(len(g)):
        start = np.flatnonzero(g != np.roll(g, 1))
        if len(start) <= 1:
            break
        length = np.diff(np.r_[start, start[0] + len(g)])
        short = np.flatnonzero(length < shortest)
        if len(short) == 0:
            break
        i = short[np.argmin(length[short])]
        g[(start[i] + np.arange(length[i])) % len(g)] = g[start[i] - 1]
    return g


def cap_polygons(loop: np.ndarray, groups: np.ndarray | None) -> list:
    """The polygons that close one hole: the loop itself, or, when it runs along two body
    parts (two runs of ``groups`` labels once runs of one or two vertices are absorbed, the cut
    not all the way round), one polygon per part, both closed by the same seam between the
    runs' first vertices."""
    if groups is None:
        return [loop]
    groups = _runs(groups)
    change = np.flatnonzero(groups != np.roll(groups, 1))  # first vertex of each run
    if len(change) != 2:
        return [loop]
    a, b = change
    rolled = np.roll(loop, -a)  # run 1 is rolled[:b - a], run 2 the rest
    k = b - a
    first = np.concatenate((rolled[:k], rolled[k:k + 1]))
    second = np.concatenate((rolled[k:], rolled[:1]))
    return [first, second]


def _unpinched(faces: np.ndarray, keep: np.ndarray, rounds: int) -> np.ndarray | None:
    """``keep`` (F,) bool less the faces at pinched corners of its holes, until each hole is
    a simple loop (None after ``rounds`` rounds)."""
    keep = keep.copy()
    for _ in range(rounds):
        pinch = _pinches(faces[keep])
        if len(pinch) == 0:
            return keep
        keep &= ~np.isin(faces, pinch).any(axis=1)
    return None


def part_contacts(vertices: np.ndarray, faces: np.ndarray, contacts: np.ndarray,
                  groups: np.ndarray | None = None, min_share: float = 0.005,
                  max_rounds: int = 8, rim_rings: int = 2,
                  rim_iterations: int = 10) -> Parting | None:
    """Cut a closed surface at its contact edges and close each side with its own cap.

    Every face holding a contact edge is removed; the holes' pinched corners (a vertex where
    two holes meet) take their faces with them until each hole is a simple loop; a sizeable
    piece the cut would leave loose gets its bands back, smaller ones (under ``min_share`` of
    the faces) are dropped; each loop is closed by a fan
    around its centroid, wound as its side, and the rims are rounded by a few Taubin steps
    of the caps and the surface next to them (a cut tube's rim is a right angle).

    Args:
        vertices: (V, 3), faces: (F, 3) a closed, edge-manifold surface.
        contacts: (E, 2) its contact edges (:func:`contact_edges`).
        groups: (V,) int the body part of each vertex (a limb), or None: a hole whose loop
            runs along two parts is closed by one cap per part (:func:`cap_polygons`).
        min_share: pieces smaller than this share of the faces are dropped.
        max_rounds: rounds of pinch removal before giving up.
        rim_rings, rim_iterations: the caps and this many rings of the surface round their
            loops are Taubin-smoothed this many times (the rest held), rounding the rims.

    Returns:
        :class:`Parting`, or None when there is nothing to part or the cut would leave the
        surface in more than one sizeable piece or with its holes not simple loops (the caller
        keeps the surface as it was and says so).
    """
    f = np.asarray(faces, np.int64)
    v = np.asarray(vertices, np.float64)
    contacts = np.asarray(contacts, np.int64).reshape(-1, 2)
    if len(contacts) == 0:
        return None
    n = len(v)
    cut = _holds(f, np.sort(contacts, axis=1))
    for _ in range(max_rounds):
        keep = _unpinched(f, ~cut, max_rounds)
        if keep is None or not keep.any():
            return None
        labels = np.full(len(f), -1)
        labels[keep] = face_components(f[keep])
        sizes = np.bincount(labels[keep])
        main = int(sizes.argmax())
        others = np.flatnonzero(sizes >= min_share * len(f))
        others = others[others != main]
        if len(others) == 0:
            break
        # A sizeable piece cut loose (held only by contacts): its bands go back.
        loose = np.unique(f[np.isin(labels, others)])
        removed = np.flatnonzero(~keep)
        band = face_components(f[removed])
        touch = np.isin(f[removed], loose).any(axis=1)
        cut[removed[np.isin(band, band[touch])]] = False
    else:
        return None
    dropped = int((keep & (labels != main)).sum())
    keep &= labels == main
    if keep.all():
        return None
    kf = f[keep]
    if len(_pinches(kf)):
        return None
    used = np.unique(kf)
    remap = np.full(n, -1, np.int64)
    remap[used] = np.arange(len(used))
    kf = remap[kf]
    walks, closed = boundary_loops(kf)
    if not closed:
        return None
    corner = half_edges(kf)
    loops = [corner[walk, 0] for walk in walks]
    edges = unique_edges(kf)
    codes = edges[:, 0] * len(used) + edges[:, 1]  # sorted, as unique_edges sorts its rows
    polygons = []
    for loop in loops:
        sides = cap_polygons(loop, None if groups is None else np.asarray(groups)[used[loop]])
        if len(sides) == 2:  # each polygon has >= 4 vertices (cap_polygons' runs are >= 3)
            a, b = sorted((int(sides[0][0]), int(sides[0][-1])))
            at = np.searchsorted(codes, a * len(used) + b)
            if at < len(codes) and codes[at] == a * len(used) + b:
                sides = [loop]  # the seam would be an edge the surface already has
        polygons += sides
    kv = v[used]
    centres = len(used) + np.arange(len(polygons))
    cap_faces = [fan_faces(poly, c) for poly, c in zip(polygons, centres)]
    out_v = np.concatenate((kv, np.array([kv[p].mean(axis=0) for p in polygons]).reshape(-1, 3)))
    out_f = np.concatenate([kf] + cap_faces) if cap_faces else kf
    is_cap = np.zeros(len(out_f), bool)
    is_cap[len(kf):] = True
    if rim_iterations > 0:
        movable = np.zeros(len(out_v), bool)
        movable[np.unique(out_f[is_cap])] = True
        avg = neighbour_average(out_f, len(out_v))
        for _ in range(rim_rings):
            movable |= (avg @ movable.astype(np.float64)) > 0
        movable[centres] = False  # each centre is put back at its loop's centroid: a centre
        # smoothed towards one corner of a small loop leaves a sliver
        out_v = taubin_smooth(out_v, out_f, rim_iterations, movable=movable)
        out_v[centres] = [out_v[poly].mean(axis=0) for poly in polygons]
    checks = mesh_checks(out_v, out_f)
    if not (checks["watertight"] and checks["components"] == 1
            and checks["degenerate_faces"] <= degenerate_faces(v, f)):
        return None  # the caps must add no triangle without area
    return Parting(vertices=out_v.astype(np.asarray(vertices).dtype), faces=out_f, kept=used,
                   caps=polygons, cap_faces=is_cap, kept_faces=keep, dropped_faces=dropped)


def part_at_contacts(vertices: np.ndarray, faces: np.ndarray, nearest: np.ndarray,
                     body_vertices: np.ndarray, body_faces: np.ndarray,
                     groups: np.ndarray | None = None, bound: float = 0.08,
                     graph=None, across: float | None = None) -> tuple[Parting | None, dict]:
    """Part a closed surface wherever two body parts touch (see the module docstring):
    :func:`contact_edges`, then :func:`part_contacts`.

    Args:
        vertices: (V, 3), faces: (F, 3): a closed, edge-manifold surface.
        nearest, body_vertices, body_faces, bound, graph, across: as :func:`contact_edges`.
        groups: (V,) int the body part (limb) of each surface vertex, or None: the bound
            ``across`` limbs, and a hole along two limbs closed by one cap per limb.

    Returns:
        (:class:`Parting`, or None when nothing was parted; a report dict: ``contacts``
        (edges found), ``caps``, ``removed_faces``, ``dropped_faces``, ``cap_faces``, and
        ``reason`` when nothing was parted).
    """
    contacts = contact_edges(vertices, faces, nearest, body_vertices, body_faces, bound, graph,
                             groups=groups, across=across)
    report = {"contacts": int(len(contacts)), "caps": 0, "removed_faces": 0,
              "dropped_faces": 0}
    if len(contacts) == 0:
        return None, dict(report, reason="no contact")
    parting = part_contacts(vertices, faces, contacts, groups=groups)
    if parting is None:
        return None, dict(report, reason="no cut leaves one closed surface with simple holes "
                                         "and caps with area")
    return parting, dict(report, **parting.report())


def _holds(faces: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(F,) bool: does each face hold one of the (E, 2) sorted ``edges``?"""
    n = int(max(faces.max(), edges.max())) + 1
    key = np.sort(np.concatenate((faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]])), axis=1)
    hit = np.isin(key[:, 0] * n + key[:, 1], edges[:, 0] * n + edges[:, 1])
    return hit.reshape(3, -1).any(axis=0)

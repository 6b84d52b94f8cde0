"""Handles of a closed surface: the genus, the shortest loop round a handle, and the handles
cut away.

A person's surface is a sphere with bumps: genus 0. The body network's occupancy can close a
ring the person does not have: a coat's hem that flares from the thigh and meets it again, a
sleeve fused to the waist beside a gap. Marching cubes then gives a surface with a handle, and
every turn of the model shows a tunnel through it. Where two body parts touch, the contact
parting (:mod:`avatar.geometry.contact`) cuts the bridge through the fitted body; a handle it
does not find is cut here, through the surface alone: along its shortest non-separating loop,
whose faces are removed and whose two sides are capped (:func:`avatar.geometry.contact.
part_contacts`). A thin bridge is cut through (the loop round the bridge is the shorter), a
small tunnel through a thick part is closed (the loop round the tunnel is).

The shortest non-separating loop through a root vertex is the first loop of the greedy
system of loops (Erickson and Whittlesey, *Greedy optimal homotopy and homology generators*,
SODA 2005): a shortest-path tree from the root, a maximum spanning tree of the dual graph
over the other edges weighted by their loops' lengths; each edge in neither tree closes a
non-separating loop, and the shortest of them is the shortest non-separating loop through
the root. The roots tried are vertices of the handles' generator loops, which every
non-separating loop meets.

Frames and units: whatever the vertices are in; lengths in the same unit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avatar.geometry.mesh import face_components, half_edges, unique_edges, unique_rows


def euler_characteristic(faces: np.ndarray) -> int:
    """V - E + F of (F, 3) ``faces`` (V: the vertices the faces use)."""
    f = np.asarray(faces, np.int64)
    if len(f) == 0:
        return 0
    return int(len(np.unique(f)) - len(unique_edges(f)) + len(f))


def genus(faces: np.ndarray) -> int:
    """Total genus of a closed, orientable, edge-manifold surface: the number of handles
    summed over its components (a sphere 0, a torus 1); a pinched vertex counts as one
    vertex per fan (:func:`split_pinched_vertices`). ``faces``: (F, 3) int."""
    f = np.asarray(faces, np.int64)
    if len(f) == 0:
        return 0
    _, f, _ = split_pinched_vertices(np.zeros((int(f.max()) + 1, 1)), f)
    components = int(face_components(f).max()) + 1
    return (2 * components - euler_characteristic(f)) // 2


def split_pinched_vertices(vertices: np.ndarray, faces: np.ndarray):
    """A closed, edge-manifold surface made vertex-manifold: a vertex where two or more fans
    of faces meet only at it (a pinch, which marching cubes and decimation can leave where two
    sheets touch at a corner) becomes one vertex per fan, at the same place. The geometry is
    unchanged; the Euler characteristic is then that of a surface (2 - 2 genus per component).

    Args:
        vertices: (V, 3), faces: (F, 3) int, every edge held by exactly two faces, wound
            consistently.

    Returns:
        (vertices (V + S, 3): the input's then the S copies, faces (F, 3) int64, S).
    """
    import scipy.sparse
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces, np.int64)
    n = len(vertices)
    he = half_edges(f)  # half-edge h starts at corner h
    code = he[:, 0] * n + he[:, 1]
    order = np.argsort(code)
    twin = order[np.searchsorted(code[order], he[:, 1] * n + he[:, 0])]
    h = np.arange(len(he))
    end_corner = 3 * (h // 3) + (h % 3 + 1) % 3
    # The corners of one vertex are one fan when faces across their edges link them: the start
    # of h and the end of its twin are the same vertex on the two faces of one edge.
    link = scipy.sparse.coo_matrix((np.ones(len(h)), (h, end_corner[twin])),
                                   shape=(len(h), len(h)))
    _, fan = connected_components(link, directed=False)
    corner_vertex = f.ravel()
    fans, first = np.unique(fan, return_index=True)
    fan_vertex = corner_vertex[first]  # each fan's vertex
    order = np.lexsort((fans, fan_vertex))
    repeat = np.r_[False, fan_vertex[order][1:] == fan_vertex[order][:-1]]
    new_id = np.empty(len(fans), np.int64)
    new_id[order] = fan_vertex[order]
    extra = order[repeat]
    new_id[extra] = n + np.arange(len(extra))
    out_f = new_id[np.searchsorted(fans, fan)].reshape(-1, 3)
    v = np.asarray(vertices)
    return np.concatenate((v, v[fan_vertex[extra]])), out_f, int(len(extra))


def vertex_manifold(vertices: np.ndarray, faces: np.ndarray):
    """A closed, edge-manifold surface's largest piece once its pinched vertices are split
    (:func:`split_pinched_vertices`): a few faces held to the rest at a corner or two only
    (a sliver marching cubes left) come loose there and are dropped.

    Args:
        vertices: (V, 3), faces: (F, 3) int: closed, edge-manifold, consistently wound.

    Returns:
        (vertices (V', 3), faces (F', 3) int64, report: ``split`` vertices, ``dropped_faces``).
        A surface without pinches comes back as it was.
    """
    from avatar.geometry.grid import compact, largest

    v, f, split = split_pinched_vertices(vertices, faces)
    report = {"split": split, "dropped_faces": 0}
    if split == 0:
        return np.asarray(vertices), np.asarray(faces, np.int64), report
    main = largest(f)
    report["dropped_faces"] = int(len(f) - len(main))
    v, f = compact(v, main)
    return v, f, report


@dataclass(frozen=True)
class _EdgeGraph:
    edges: np.ndarray  # (E, 2) sorted vertex pairs, lexicographic
    length: np.ndarray  # (E,) edge lengths
    edge_faces: np.ndarray  # (E, 2) the two faces holding each edge
    graph: object  # (V, V) sparse CSR graph weighted by length (contact.body_graph)


def _edge_graph(vertices: np.ndarray, faces: np.ndarray) -> _EdgeGraph:
    from avatar.geometry.contact import body_graph

    f = np.asarray(faces, np.int64)
    v = np.asarray(vertices, np.float64)
    keys = np.sort(np.concatenate((f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]])), 1)
    edges, inverse = unique_rows(keys, return_inverse=True)
    owner = np.tile(np.arange(len(f)), 3)
    order = np.argsort(inverse, kind="stable")
    counts = np.bincount(inverse, minlength=len(edges))
    if not (counts == 2).all():
        raise ValueError("the surface is not closed and edge-manifold: every edge must be "
                         "held by exactly two faces")
    edge_faces = owner[order].reshape(-1, 2)
    length = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    return _EdgeGraph(edges=edges, length=length, edge_faces=edge_faces,
                      graph=body_graph(v, f))


def _edge_index(edges: np.ndarray, a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    codes = edges[:, 0] * n + edges[:, 1]
    return np.searchsorted(codes, lo * n + hi)


def _loops_through(g: _EdgeGraph, root: int, n_vertices: int, n_faces: int):
    """The greedy tree-cotree of ``root``: (distances (V,), predecessors (V,), the edges in
    neither tree (K,) int64 sorted by their loops' lengths, those lengths (K,))."""
    import scipy.sparse
    from scipy.sparse.csgraph import dijkstra, minimum_spanning_tree

    dist, pred = dijkstra(g.graph, indices=int(root), return_predecessors=True)
    reached = pred >= 0
    tree = np.zeros(len(g.edges), bool)
    child = np.flatnonzero(reached)
    tree[_edge_index(g.edges, child, pred[child], n_vertices)] = True
    rest = np.flatnonzero(~tree)
    loop = dist[g.edges[rest, 0]] + dist[g.edges[rest, 1]] + g.length[rest]
    # The dual's maximum spanning tree: the minimum one of (longest + 1 - length) > 0. Two
    # faces share at most one edge on a closed manifold surface but for a degree-2 vertex;
    # there the coo's duplicates would add up, so only the longer loop's edge is offered.
    pair = np.sort(g.edge_faces[rest], axis=1)
    by_length = np.argsort(-loop, kind="stable")
    _, first = np.unique(pair[by_length, 0] * n_faces + pair[by_length, 1], return_index=True)
    offered = by_length[first]
    weight = float(loop.max()) + 1.0 - loop[offered]
    dual = scipy.sparse.coo_matrix((weight, (pair[offered, 0], pair[offered, 1])),
                                   shape=(n_faces, n_faces)).tocsr()
    mst = minimum_spanning_tree(dual).tocoo()
    in_cotree = np.zeros(len(rest), bool)
    chosen = np.sort(np.stack((mst.row, mst.col), axis=1), axis=1)
    codes = pair[offered, 0] * n_faces + pair[offered, 1]
    order = np.argsort(codes)
    hit = order[np.searchsorted(codes[order], chosen[:, 0] * n_faces + chosen[:, 1])]
    in_cotree[offered[hit]] = True
    left = np.flatnonzero(~in_cotree)
    left = left[np.argsort(loop[left], kind="stable")]
    return dist, pred, rest[left], loop[left]


def _path_to_root(pred: np.ndarray, v: int) -> list[int]:
    path = [int(v)]
    while pred[path[-1]] >= 0:
        path.append(int(pred[path[-1]]))
    return path


def _loop_edges(g: _EdgeGraph, pred: np.ndarray, edge: int) -> np.ndarray:
    """(L, 2) the simple cycle of a non-tree ``edge``: its ends' tree paths up to their
    lowest common ancestor, and the edge."""
    u, v = (int(x) for x in g.edges[edge])
    up = _path_to_root(pred, u)
    on_up = {x: i for i, x in enumerate(up)}
    down = [v]
    while down[-1] not in on_up:
        down.append(int(pred[down[-1]]))
    ring = up[:on_up[down[-1]] + 1] + down[-2::-1]  # u .. ancestor .. v
    ring = np.asarray(ring, np.int64)
    return np.stack((ring, np.roll(ring, -1)), axis=1)


@dataclass(frozen=True)
class HandleLoop:
    """The shortest non-separating loop found: ``edges`` (L, 2) int64 vertex pairs in loop
    order, ``length`` in the vertices' unit."""

    edges: np.ndarray
    length: float


def shortest_handle_loop(vertices: np.ndarray, faces: np.ndarray, max_roots: int = 8,
                         rounds: int = 1) -> HandleLoop | None:
    """A short non-separating loop of a closed surface, or None for a surface of genus 0.

    The shortest non-separating loop through each of up to ``max_roots`` roots spread over
    the handles' generator loops (see the module docstring); then, ``rounds`` times at most
    while the loop shortens, through each vertex of the shortest loop so far not yet tried
    (a loop near a short one is tried from its own vertices).

    Args:
        vertices: (V, 3), faces: (F, 3) int: one closed, edge-manifold, orientable component.
        max_roots: roots tried in the first round, and in each later one at most (each a
            shortest-path tree and a spanning tree of the dual).

    Raises:
        ValueError: the surface is not closed and edge-manifold.
    """
    f = np.asarray(faces, np.int64)
    g = _edge_graph(vertices, f)
    n_v = len(vertices)

    def spread(ring: np.ndarray) -> np.ndarray:
        at = np.linspace(0, len(ring) - 1, min(max_roots, len(ring))).round().astype(int)
        return ring[np.unique(at)]

    first = int(f[0, 0])
    _, pred, left, loop = _loops_through(g, first, n_v, len(f))
    if len(left) == 0:
        return None
    best = (float(loop[0]), pred, int(left[0]))
    tried = {first}
    generators = [_loop_edges(g, pred, e)[:, 0] for e in left]
    roots = spread(np.unique(np.concatenate(generators)))
    for round_ in range(rounds + 1):
        roots = [int(r) for r in roots if int(r) not in tried]
        if not roots:
            break
        before = best[0]
        for root in roots:
            tried.add(root)
            _, pred, left, loop = _loops_through(g, root, n_v, len(f))
            if loop[0] < best[0]:
                best = (float(loop[0]), pred, int(left[0]))
        if round_ > 0 and best[0] >= before:
            break  # the loop's own vertices found no shorter one
        roots = spread(_loop_edges(g, best[1], best[2])[:, 0])
    length, pred, edge = best
    return HandleLoop(edges=_loop_edges(g, pred, edge), length=length)


def remove_handles(vertices: np.ndarray, faces: np.ndarray, max_length: float,
                   max_handles: int = 8, max_roots: int = 8):
    """Cut a closed surface's handles, shortest loop first, until it is a sphere.

    Each round finds the shortest non-separating loop (:func:`shortest_handle_loop`), removes
    the faces holding its edges and caps the two holes
    (:func:`avatar.geometry.contact.part_contacts`), and checks that the genus fell by one.

    Args:
        vertices: (V, 3), faces: (F, 3): one closed, edge-manifold, orientable component.
        max_length: a handle whose shortest loop is longer is kept (a loop the person may
            truly have, too large to be a reconstruction's artefact).
        max_handles: rounds at most.
        max_roots: as :func:`shortest_handle_loop`.

    Returns:
        (:class:`~avatar.geometry.contact.Parting` of the input, or None when nothing was cut;
        a report: ``genus_before``, ``genus_after``, ``cut`` (loops cut), ``loop_lengths``
        (each cut loop's length), ``caps`` (the caps closing the cuts), and ``reason`` when a
        handle was left).
    """
    from avatar.geometry.contact import Parting, part_contacts

    v = np.asarray(vertices)
    f = np.asarray(faces, np.int64)
    before = genus(f)
    report = {"genus_before": int(before), "genus_after": int(before), "cut": 0,
              "loop_lengths": []}
    kept = np.arange(len(v))
    caps: list[np.ndarray] = []
    current_v, current_f, current_g = v, f, before
    origin = np.arange(len(f))  # the input face of each current face, -1 for a cap's
    for _ in range(max_handles):
        if current_g == 0:
            break
        loop = shortest_handle_loop(current_v, current_f, max_roots=max_roots)
        if loop is None:
            break
        if loop.length > max_length:
            report["reason"] = (f"a handle's shortest loop is {loop.length:.3f} long, over "
                                f"{max_length}")
            break
        parting = part_contacts(current_v, current_f, loop.edges)
        if parting is None or genus(parting.faces) != current_g - 1:
            report["reason"] = "cutting the shortest loop left no single closed surface one " \
                               "handle fewer"
            break
        # The caps made so far, moved to the new surface's indices (a cap whose vertices
        # this cut removed is no cap of the new surface: its faces are gone).
        where = np.full(len(current_v), -1, np.int64)
        where[parting.kept] = np.arange(len(parting.kept))
        n_old = len(kept)
        moved = []
        for i, ring in enumerate(caps):
            ring2 = where[ring]
            if (ring2 >= 0).all() and where[n_old + i] >= 0:
                moved.append((ring2, int(where[n_old + i])))
        old_centres = [c for _, c in moved]
        keep_old = parting.kept[parting.kept < n_old]
        if len(keep_old) != len(parting.kept) - len(old_centres):
            report["reason"] = "a cut ran through an earlier cap"
            break
        n_new = len(parting.kept)
        order = np.concatenate((np.flatnonzero(parting.kept < n_old),
                                np.asarray(old_centres, np.int64),
                                n_new + np.arange(len(parting.caps), dtype=np.int64)))
        position = np.empty(len(parting.vertices), np.int64)
        position[order] = np.arange(len(order))
        caps = [position[ring] for ring, _ in moved] + [position[r] for r in parting.caps]
        current_v = parting.vertices[order]
        current_f = position[parting.faces]
        kept = kept[keep_old]
        origin = np.concatenate((origin[parting.kept_faces],
                                 np.full(len(parting.faces) - int(parting.kept_faces.sum()), -1,
                                         np.int64)))
        current_g -= 1
        report["cut"] += 1
        report["loop_lengths"].append(round(loop.length, 4))
    report["genus_after"] = int(current_g)
    report["caps"] = len(caps)
    if report["cut"] == 0:
        return None, report
    kept_faces = np.zeros(len(f), bool)
    kept_faces[origin[origin >= 0]] = True
    return Parting(vertices=current_v.astype(v.dtype), faces=current_f, kept=kept, caps=caps,
                   cap_faces=origin < 0, kept_faces=kept_faces), report

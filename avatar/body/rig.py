"""Skeleton and skin weights in the form the exporters need."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Skeleton:
    """A posed skeleton; its pose is the bind pose of the exported mesh.

    Attributes:
        names: J joint names.
        parents: (J,) int64 parent index, -1 for the root.
        transforms: (J, 4, 4) float64 joint-local -> world (metres, +Y up), rigid.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    transforms: np.ndarray

    def local_transforms(self) -> np.ndarray:
        """(J, 4, 4) each joint's transform relative to its parent (the root's to the world)."""
        local = self.transforms.copy()
        child = self.parents >= 0
        local[child] = np.linalg.inv(self.transforms[self.parents[child]]) @ self.transforms[child]
        return local


def top_k_weights(indices: np.ndarray, weights: np.ndarray, k: int = 4):
    """Keep the ``k`` largest influences per vertex and renormalise them to sum to 1.

    Args:
        indices: (V, M) int joint indices.
        weights: (V, M) float weights >= 0.
        k: influences to keep (glTF: 4 per JOINTS_n/WEIGHTS_n set).

    Returns:
        (V, k) uint16 joints and (V, k) float32 weights, sorted by decreasing weight; unused
        slots hold joint 0 with weight 0. Every row sums to 1 (to float32 precision).

    Raises:
        ValueError: a vertex has no positive weight.
    """
    weights = np.asarray(weights, dtype=np.float64)
    if (weights < 0).any():
        raise ValueError("skin weights must be >= 0")
    order = np.argsort(-weights, axis=1, kind="stable")[:, :k]
    w = np.take_along_axis(weights, order, axis=1)
    j = np.take_along_axis(np.asarray(indices), order, axis=1)
    if w.shape[1] < k:
        pad = k - w.shape[1]
        w = np.pad(w, ((0, 0), (0, pad)))
        j = np.pad(j, ((0, 0), (0, pad)))
    total = w.sum(axis=1, keepdims=True)
    if (total <= 0).any():
        raise ValueError(f"{int((total <= 0).sum())} vertices have no skin weight")
    w = w / total
    j = np.where(w > 0, j, 0)
    w32 = w.astype(np.float32)
    # Put float32 rounding into the largest weight so each row sums to 1 in float32.
    w32[:, 0] += np.float32(1.0) - w32.sum(axis=1, dtype=np.float32)
    return j.astype(np.uint16), w32


def skin(vertices_bind: np.ndarray, joints: np.ndarray, weights: np.ndarray,
         bind: np.ndarray, posed: np.ndarray) -> np.ndarray:
    """Linear blend skinning, as a glTF viewer does it.

    Args:
        vertices_bind: (V, 3) vertices in the bind pose.
        joints, weights: (V, k) influences.
        bind: (J, 4, 4) joint -> world in the bind pose.
        posed: (J, 4, 4) joint -> world in the new pose.

    Returns:
        (V, 3) skinned vertices.
    """
    mats = posed @ np.linalg.inv(bind)  # (J, 4, 4)
    blended = (weights[..., None, None] * mats[joints]).sum(axis=1)  # (V, 4, 4)
    homo = np.concatenate((vertices_bind, np.ones((len(vertices_bind), 1))), axis=1)
    return np.einsum("vij,vj->vi", blended, homo)[:, :3]


def subtree_sums(weights: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """(V, J) float32 ``D[:, b]``: each row's total weight on joint ``b`` and every joint
    below it, summed child into parent in the joints' order (no BLAS product: the same bits
    whatever BLAS and its threads do).

    ``weights``: (V, J) dense; ``parents``: (J,), parents before children."""
    d = np.array(np.asarray(weights, np.float32).T)  # (J, V): a joint's row is contiguous
    parents = np.asarray(parents, np.int64)
    for k in range(len(parents) - 1, -1, -1):
        if parents[k] >= 0:
            d[parents[k]] += d[k]
    return d.T


def soft_top_k(weights: np.ndarray, k: int = 4) -> np.ndarray:
    """Dense weights cut to ``k`` influences per row, continuously.

    Keeping the ``k`` largest and renormalising jumps where the k-th and (k+1)-th influences
    swap between neighbouring vertices (one keeps 0.18 of a bone, the next 0). Subtracting the
    (k+1)-th largest weight from every weight first makes the cut continuous: at a swap both
    are zero. Rows with at most ``k`` influences are unchanged.

    Args:
        weights: (V, J) float, rows >= 0 summing to 1.

    Returns:
        (V, J) float32, at most ``k`` positive entries per row, rows summing to 1. A row whose
        ``k + 1`` largest weights are all equal (nothing left after the subtraction) keeps its
        ``k`` first largest, renormalised.
    """
    w = np.asarray(weights, np.float32)
    if w.shape[1] <= k:
        return w.copy()
    cut = -np.partition(-w, k, axis=1)[:, k:k + 1]
    soft = np.maximum(w - cut, 0.0)
    total = soft.sum(axis=1, keepdims=True)
    flat = total[:, 0] <= 1e-6
    if flat.any():  # ties: the plain cut
        order = np.argsort(-w[flat], axis=1, kind="stable")[:, :k]
        hard = np.zeros_like(w[flat])
        np.put_along_axis(hard, order, np.take_along_axis(w[flat], order, axis=1), axis=1)
        soft[flat], total[flat] = hard, hard.sum(axis=1, keepdims=True)
    return soft / total


def dense_weights(joints: np.ndarray, weights: np.ndarray, n_joints: int) -> np.ndarray:
    """(V, n_joints) float32 dense skin weights from (V, k) joint indices and weights."""
    dense = np.zeros((len(joints), n_joints), np.float32)
    rows = np.repeat(np.arange(len(joints)), np.shape(joints)[1])
    np.add.at(dense, (rows, np.asarray(joints, np.int64).ravel()),
              np.asarray(weights, np.float32).ravel())
    return dense


#: A turn of up to this many degrees is what :func:`tear_potential` bounds.
TEAR_TURN_DEGREES = 90.0
#: :func:`limit_tears` relaxes a steep edge to this fraction of the limit (0.6 against 0.9:
#: 10 avatars' edges over 2x at the standard poses fall by a fifth in the same 100 rounds,
#: benchmarks/body/skin)
TEAR_MARGIN = 0.6


def tear_potential(vertices: np.ndarray, edges: np.ndarray, weights: np.ndarray,
                   joint_positions: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """How far each edge can tear when one joint turns, as a multiple of its length.

    Turning joint ``b`` by ``R`` about its position ``p`` moves a vertex ``x`` by
    ``D_b(x) (R - I)(x - p)``, ``D_b`` the vertex's total weight on ``b`` and the joints
    below it. An edge ``(x, y)`` becomes ``((1 - D_b(y)) I + D_b(y) R)(x - y)
    + (D_b(x) - D_b(y)) (R - I)(x - p)``: the first part is no longer than the edge, and
    ``|R - I| <= 2 sin(theta / 2)``. So the edge's posed length over its rest length is at
    most ``1 + potential + |R - I| |D_b(x) - D_b(y)| / 2``, with

        potential = max_b |D_b(x) - D_b(y)| |m - p_b| |R - I| / |x - y|

    (``m`` the edge's midpoint, ``theta`` = :data:`TEAR_TURN_DEGREES`), whatever joint turns
    that far about whatever axis.

    Args:
        vertices: (V, 3) metres, the bind pose; edges: (E, 2) int.
        weights: (V, J) dense skin weights.
        joint_positions: (J, 3) metres, the joints in the bind pose (same frame).
        parents: (J,) parent per joint (-1 for a root), parents before children.

    Returns:
        (E,) float potential (0 for an edge whose ends share every ``D_b``).
    """
    lever = _tear_levers(vertices, edges, joint_positions)
    return _tear_potential(subtree_sums(weights, parents), edges, lever)


def _tear_levers(vertices, edges, joint_positions) -> np.ndarray:
    """(E, J) float32 ``|m - p_b| |R - I| / |x - y|`` of :func:`tear_potential`."""
    v = np.asarray(vertices, np.float64)
    a, b = edges[:, 0], edges[:, 1]
    length = np.maximum(np.linalg.norm(v[a] - v[b], axis=1), 1e-9)
    mid = (0.5 * (v[a] + v[b])).astype(np.float32)
    p = np.asarray(joint_positions, np.float32)
    # Coordinate by coordinate (no BLAS product, whose bits depend on its threads).
    lever = np.square(mid[:, None, 0] - p[None, :, 0])
    for c in (1, 2):
        lever += np.square(mid[:, None, c] - p[None, :, c])
    np.sqrt(lever, out=lever)
    turn = 2.0 * np.sin(np.radians(TEAR_TURN_DEGREES) / 2)
    lever *= (turn / length).astype(np.float32)[:, None]
    return lever


def _tear_potential(subtree_weights, edges, lever) -> np.ndarray:
    """(E,) :func:`tear_potential` from the vertices' (V, J) ``D_b`` and the edges' levers."""
    diff = np.abs(subtree_weights[edges[:, 0]] - subtree_weights[edges[:, 1]])
    return (diff * lever).max(axis=1)


def limit_tears(vertices: np.ndarray, faces: np.ndarray, joints: np.ndarray,
                weights: np.ndarray, joint_positions: np.ndarray, parents: np.ndarray,
                limit: float = 2.0, max_rounds: int = 100, k: int = 4):
    """Skin weights smoothed where turning a joint would tear the surface.

    Where the weights change abruptly between neighbouring vertices (a surface edge whose
    ends map to two sides of a crease of the body, the top of a shoulder, a cut to ``k``
    influences), turning a joint stretches that edge many times its length: a viewer shows a
    spike or a web. Edges whose :func:`tear_potential` exceeds ``limit`` are relaxed (each
    end moves towards the other by the share that brings the edge to :data:`TEAR_MARGIN` of
    the limit, the mean of those moves where it ends several; weights stay convex), and
    changed rows are cut to ``k`` influences by :func:`soft_top_k`, until no edge exceeds
    the limit or ``max_rounds`` pass. Edges below the limit are never touched, so a surface
    with smooth weights is returned as it was.

    With ``limit`` 2, a joint turned by up to :data:`TEAR_TURN_DEGREES` stretches no edge
    past 3.71 times its length (:func:`tear_potential`).

    Args:
        vertices: (V, 3) metres, faces: (F, 3): the surface in its bind pose.
        joints: (V, k) int, weights: (V, k) float: its skinning.
        joint_positions: (J, 3) metres (same frame); parents: (J,) parent per joint.
        limit: the largest potential kept. max_rounds: relaxation rounds at most.

    Returns:
        joints (V, k) uint16, weights (V, k) float32 (rows summing to 1), and a report:
        ``steep_edges_before``, ``steep_edges_after``, ``vertices_changed``, ``rounds``,
        ``max_potential_before``, ``max_potential_after``.
    """
    import scipy.sparse

    from avatar.geometry.mesh import unique_edges

    n_joints = len(parents)
    edges = unique_edges(faces)
    incident = scipy.sparse.csr_matrix(  # (V, E): the edges at each vertex
        (np.ones(2 * len(edges), bool), (edges.T.ravel(), np.tile(np.arange(len(edges)), 2))),
        shape=(len(vertices), len(edges)))
    lever = _tear_levers(vertices, edges, joint_positions)
    w = dense_weights(joints, weights, n_joints)
    changed = np.zeros(len(w), bool)
    d = subtree_sums(w, parents)
    full = _tear_potential(d, edges, lever)  # every edge's potential, while it is current
    report = {"limit": float(limit), "steep_edges_before": int((full > limit).sum()),
              "max_potential_before": float(full.max(initial=0.0))}
    rounds = 0
    watch = np.flatnonzero(full > limit)
    converged = not len(watch)
    while rounds < max_rounds and not converged:
        pot = _tear_potential(d, edges[watch], lever[watch])
        steep, pot = watch[pot > limit], pot[pot > limit]
        if not len(steep):
            # Relaxing moves only the ends of steep edges; every edge is checked before
            # stopping.
            full = _tear_potential(d, edges, lever)
            steep, pot = np.flatnonzero(full > limit), full[full > limit]
            if not len(steep):
                converged = True
                break
        # Each end moves towards the other by the share that brings the edge to TEAR_MARGIN
        # of the limit, no further: the gradient is spread over as few edges as it needs.
        # Ends of several steep edges take the mean of their moves.
        share = (0.5 * (1.0 - TEAR_MARGIN * limit / pot)).astype(np.float32)[:, None]
        ends = edges[steep].T.ravel()  # (2S,) the a ends, then the b ends
        moved, row = np.unique(ends, return_inverse=True)
        step = share * (w[edges[steep, 1]] - w[edges[steep, 0]])
        gather = scipy.sparse.csr_matrix(
            (np.ones(len(ends), np.float32), (row, np.arange(len(ends)))),
            shape=(len(moved), len(ends)))
        count = np.asarray(gather.sum(axis=1), np.float32)
        w[moved] = soft_top_k(w[moved] + gather @ np.concatenate((step, -step)) / count, k)
        d[moved] = subtree_sums(w[moved], parents)
        changed[moved] = True
        # The next round looks at the edges touching what moved.
        watch = np.unique(incident[moved].indices)
        rounds += 1
    if not converged:
        full = _tear_potential(d, edges, lever)
    report.update(steep_edges_after=int((full > limit).sum()),
                  max_potential_after=float(full.max(initial=0.0)),
                  vertices_changed=int(changed.sum()), rounds=rounds)
    order = np.argsort(-w, axis=1, kind="stable")[:, :k]
    j, out = top_k_weights(order, np.take_along_axis(w, order, axis=1), k)
    keep = ~changed  # rows not relaxed come back bit for bit
    j[keep], out[keep] = np.asarray(joints)[keep], np.asarray(weights, np.float32)[keep]
    return j, out, report

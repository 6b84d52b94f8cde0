"""Tests of the skin weights' tear limit (avatar.body.rig: subtree_sums, soft_top_k,
tear_potential, limit_tears)."""

from __future__ import annotations

import numpy as np
import pytest

from avatar.body.rig import (TEAR_TURN_DEGREES, dense_weights, limit_tears, soft_top_k,
                             subtree_sums, tear_potential, top_k_weights)
from avatar.eval.repose import axis_angle, descendants, edge_stretch, posed_vertices
from avatar.geometry.mesh import unique_edges


def _tube(rings: int = 121, sections: int = 24, length: float = 1.0, radius: float = 0.1):
    """A closed tube along +Y from 0 to ``length`` (rings x sections, two fan caps):
    (V, 3) vertices, (F, 3) faces, outward."""
    t = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    y = np.linspace(0, length, rings)
    ring = np.stack((radius * np.cos(t), np.zeros_like(t), -radius * np.sin(t)), axis=1)
    v = (ring[None] + np.stack((np.zeros_like(y), y, np.zeros_like(y)), 1)[:, None]).reshape(-1, 3)
    faces = []
    for r in range(rings - 1):
        for s in range(sections):
            a, b = r * sections + s, r * sections + (s + 1) % sections
            faces += [(a, b, b + sections), (a, b + sections, a + sections)]
    bottom, top = len(v), len(v) + 1
    v = np.concatenate((v, [[0, 0, 0], [0, length, 0]]))
    for s in range(sections):
        a, b = s, (s + 1) % sections
        faces.append((bottom, b, a))
        faces.append((top, (rings - 1) * sections + a, (rings - 1) * sections + b))
    return v, np.array(faces, np.int64)


#: The tube's skeleton: a root at its foot, an elbow half way, a hand near its top.
PARENTS = np.array([-1, 0, 1])
JOINTS_AT = np.array([[0.0, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.9, 0.0]])


def _bind():
    bind = np.tile(np.eye(4), (3, 1, 1))
    bind[:, :3, 3] = JOINTS_AT
    return bind


def _stepped_weights(v: np.ndarray, width: float = 0.0):
    """(V, 4) joints and weights: the root below the elbow, the elbow above it, with a
    linear blend ``width`` metres wide (0: a step)."""
    if width > 0:
        share = np.clip((v[:, 1] - 0.5) / width + 0.5, 0.0, 1.0)
    else:
        share = (v[:, 1] > 0.5).astype(np.float64)
    dense = np.stack((1 - share, share, np.zeros(len(v))), axis=1)
    order = np.argsort(-dense, axis=1)[:, :3]
    return top_k_weights(order, np.take_along_axis(dense, order, axis=1), 4)


def _below(parents) -> np.ndarray:
    """(J, J) float32 ``[k, b]``: 1 where joint ``k`` is ``b`` or below it (the re-pose
    evaluation's :func:`descendants`, a walk up the hierarchy per joint)."""
    return np.stack([descendants(parents, b) for b in range(len(parents))],
                    axis=1).astype(np.float32)


def test_subtree_sums_match_the_product():
    rng = np.random.default_rng(3)
    parents = np.array([-1] + [int(rng.integers(0, k)) for k in range(1, 40)])
    w = rng.dirichlet(np.ones(40), size=50).astype(np.float32)
    np.testing.assert_allclose(subtree_sums(w, parents), w @ _below(parents), atol=1e-6)


def test_soft_top_k_is_a_continuous_cut():
    rng = np.random.default_rng(1)
    w = rng.dirichlet(np.ones(9), size=200)
    out = soft_top_k(w, 4)
    assert ((out > 0).sum(axis=1) <= 4).all()
    np.testing.assert_allclose(out.sum(axis=1), 1.0, atol=1e-6)
    # Where the 4th and 5th influences swap, the plain cut jumps; this one does not.
    a = np.array([[0.3, 0.25, 0.2, 0.13 + 1e-4, 0.13 - 1e-4, -0.01 + 0.01]])
    b = a[:, [0, 1, 2, 4, 3, 5]]
    assert np.abs(soft_top_k(a, 4) - soft_top_k(b, 4)).max() < 1e-3
    hard = lambda x: top_k_weights(np.argsort(-x, 1)[:, :4], -np.sort(-x, 1)[:, :4], 4)  # noqa: E731
    ja, wa = hard(a)
    jb, wb = hard(b)
    assert np.abs(dense_weights(ja, wa, 6) - dense_weights(jb, wb, 6)).max() > 0.1
    # Rows with at most four influences come back as they were.
    few = np.array([[0.5, 0.3, 0.2, 0.0, 0.0], [0.25, 0.25, 0.25, 0.25, 0.0]])
    np.testing.assert_allclose(soft_top_k(few, 4), few, atol=1e-7)
    # Five equal influences leave nothing after the subtraction: the plain cut of four.
    tie = soft_top_k(np.full((1, 5), 0.2), 4)
    np.testing.assert_allclose(np.sort(tie[0])[::-1], [0.25, 0.25, 0.25, 0.25, 0.0], atol=1e-7)


@pytest.mark.parametrize("width", [0.0, 0.05, 0.3])
def test_tear_potential_bounds_every_turn(width):
    """Posed / rest length of every edge <= 1 + potential + |R - I| |dD| / 2, for random
    turns of up to 90 degrees of any joint, about any axis."""
    v, f = _tube()
    joints, weights = _stepped_weights(v, width)
    edges = unique_edges(f)
    dense = dense_weights(joints, weights, 3)
    pot = tear_potential(v, edges, dense, JOINTS_AT, PARENTS)
    d = dense @ _below(PARENTS)
    jump = np.abs(d[edges[:, 0]] - d[edges[:, 1]]).max(axis=1)
    rng = np.random.default_rng(2)
    for _ in range(12):
        bone = int(rng.integers(0, 3))
        degrees = float(rng.uniform(-TEAR_TURN_DEGREES, TEAR_TURN_DEGREES))
        posed = posed_vertices(v, joints, weights, _bind(), PARENTS, bone,
                               axis_angle(rng.normal(size=3), degrees))
        stretch = edge_stretch(v, posed, f)  # unique_edges order, as ``edges``
        bound = 1 + pot + 2 * np.sin(np.radians(abs(degrees)) / 2) * jump / 2
        assert (stretch <= bound * (1 + 1e-5) + 1e-6).all()


def test_limit_tears_relaxes_a_step_and_nothing_else():
    v, f = _tube()
    joints, weights = _stepped_weights(v)
    edges = unique_edges(f)
    before = tear_potential(v, edges, dense_weights(joints, weights, 3), JOINTS_AT, PARENTS)
    assert before.max() > 10  # a step: the elbow's turn tears the ring at 0.5 m
    j, w, report = limit_tears(v, f, joints, weights, JOINTS_AT, PARENTS, limit=2.0,
                               max_rounds=500)
    after = tear_potential(v, edges, dense_weights(j, w, 3), JOINTS_AT, PARENTS)
    assert report["steep_edges_before"] == int((before > 2.0).sum()) > 0
    assert report["steep_edges_after"] == 0 and after.max() <= 2.0 + 1e-5
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-6)
    assert j.dtype == np.uint16 and w.dtype == np.float32 and (w >= 0).all()
    # Far from the step the weights come back bit for bit.
    far = np.abs(v[:, 1] - 0.5) > 0.25
    np.testing.assert_array_equal(w[far], weights[far])
    np.testing.assert_array_equal(j[far], joints[far])
    assert report["vertices_changed"] == int((np.abs(w - weights).sum(axis=1) > 0).sum())
    # Turned 90 degrees at the elbow, no edge stretches past the bound.
    posed = posed_vertices(v, j, w, _bind(), PARENTS, 1, axis_angle((1, 0, 0), 90))
    assert edge_stretch(v, posed, f).max() <= 1 + 2.0 + 0.71
    posed = posed_vertices(v, joints, weights, _bind(), PARENTS, 1, axis_angle((1, 0, 0), 90))
    assert edge_stretch(v, posed, f).max() > 5  # as carried over: torn


def test_limit_tears_leaves_smooth_weights_alone():
    v, f = _tube()
    joints, weights = _stepped_weights(v, width=0.4)
    j, w, report = limit_tears(v, f, joints, weights, JOINTS_AT, PARENTS, limit=2.0)
    assert report["steep_edges_before"] == 0 and report["rounds"] == 0
    assert report["vertices_changed"] == 0
    np.testing.assert_array_equal(w, weights)
    np.testing.assert_array_equal(j, joints)


def test_limit_tears_is_deterministic():
    v, f = _tube()
    joints, weights = _stepped_weights(v)
    a = limit_tears(v, f, joints, weights, JOINTS_AT, PARENTS)
    b = limit_tears(v, f, joints, weights, JOINTS_AT, PARENTS)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])

"""Re-pose stretch (avatar.eval.repose): analytic cases of linear blend skinning."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from avatar.eval.repose import axis_angle, descendants, edge_stretch, posed_vertices, repose_stretch


def _bar(split: float):
    """A 1 m bar along +X made of two boxes: bone 0 (x < split) and bone 1 (x >= split), with
    the joint at x = 0.5. Returns (vertices, faces, joints, weights, bind, parents)."""
    bar = trimesh.creation.box((1.0, 0.1, 0.1))
    bar = bar.subdivide().subdivide()
    v = np.asarray(bar.vertices) + [0.5, 0, 0]
    f = np.asarray(bar.faces)
    joints = np.zeros((len(v), 4), np.int64)
    weights = np.zeros((len(v), 4))
    joints[:, 0] = (v[:, 0] >= split).astype(np.int64)
    weights[:, 0] = 1.0
    bind = np.tile(np.eye(4), (2, 1, 1))
    bind[1, :3, 3] = (0.5, 0, 0)
    return v, f, joints, weights, bind, np.array([-1, 0])


def test_descendants_follow_the_hierarchy():
    parents = np.array([-1, 0, 1, 0, 3, 2])
    np.testing.assert_array_equal(descendants(parents, 1), [0, 1, 1, 0, 0, 1])
    assert descendants(parents, 0).all()


def test_a_rigid_part_keeps_its_edges_and_turns_about_the_joint():
    v, f, joints, weights, bind, parents = _bar(0.5)
    posed = posed_vertices(v, joints, weights, bind, parents, 1, axis_angle((0, 0, 1), 90))
    tip = np.argmax(v[:, 0])  # (1, y, z) -> (0.5 - y, 0.5, z): a quarter turn about the joint
    np.testing.assert_allclose(posed[tip, :2], [0.5 - v[tip, 1], 0.5], atol=1e-9)
    s = edge_stretch(v, posed, f)
    e = np.unique(np.sort(np.concatenate((f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]])), 1), axis=0)
    rigid = joints[e[:, 0], 0] == joints[e[:, 1], 0]  # both ends on one bone
    assert rigid.mean() > 0.8
    np.testing.assert_allclose(s[rigid], 1.0, atol=1e-9)
    assert s[~rigid].max() > 1.0  # the edges across the joint stretch


def test_a_turn_of_zero_changes_nothing():
    v, f, joints, weights, bind, parents = _bar(0.5)
    posed = posed_vertices(v, joints, weights, bind, parents, 1, axis_angle((1, 0, 0), 0))
    np.testing.assert_allclose(posed, v, atol=1e-12)


def test_a_web_is_measured():
    """The second bone takes a vertex row far from its joint (a web): turning it stretches
    the edges between that row and its neighbours many times."""
    v, f, joints, weights, bind, parents = _bar(0.25)  # bone 1 owns x >= 0.25, joint at 0.5
    out = repose_stretch(v, f, joints, weights, bind, parents, ["a", "b"],
                         poses=(("turn", "b", (0, 0, 1), 90), ("missing", "c", (1, 0, 0), 10)))
    assert set(out) == {"turn", "worst"}  # a pose of a bone the skeleton lacks is skipped
    assert out["turn"]["max"] > 2.0 and out["turn"]["over_2x"] > 0
    assert out["worst"] == out["turn"]

"""Tests of avatar.body.rig: top-k skin weights, linear blend skinning, skeleton local transforms."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from avatar.body.rig import Skeleton, skin, top_k_weights


def _rot(axis: str, degrees: float) -> np.ndarray:
    """4x4 rotation about a principal axis (right-handed, counter-clockwise)."""
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    m = np.eye(4)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


def _trans(x: float, y: float, z: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def _random_rigid(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 4, 4) random proper rigid transforms."""
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q *= np.sign(np.linalg.det(q))[:, None, None]  # det +1
    m = np.tile(np.eye(4), (n, 1, 1))
    m[:, :3, :3] = q
    m[:, :3, 3] = rng.normal(size=(n, 3))
    return m


# ---------------------------------------------------------------------------------------------
# top_k_weights


def test_top_k_rows_sum_to_one_in_float32_and_are_sorted():
    rng = np.random.default_rng(0)
    w = rng.random((500, 9)) ** 3  # skewed, many awkward float32 roundings
    idx = np.tile(np.arange(9), (500, 1))
    joints, weights = top_k_weights(idx, w, 4)
    assert joints.dtype == np.uint16 and weights.dtype == np.float32
    assert joints.shape == weights.shape == (500, 4)
    np.testing.assert_allclose(weights.sum(axis=1, dtype=np.float32), 1.0, rtol=0, atol=1e-6)
    np.testing.assert_allclose(weights.astype(np.float64).sum(axis=1), 1.0, rtol=0, atol=1e-6)
    assert (weights >= 0).all()
    assert (np.diff(weights, axis=1) <= 0).all(), "weights must be sorted in decreasing order"


def test_top_k_picks_the_k_largest_and_renormalises():
    rng = np.random.default_rng(1)
    v, m, k = 200, 9, 4
    w = rng.random((v, m))
    # joint ids are a random permutation of 10..18 per row, so slot != joint id
    idx = np.argsort(rng.random((v, m)), axis=1) + 10
    joints, weights = top_k_weights(idx, w, k)
    order = np.argsort(-w, axis=1)[:, :k]
    expected_j = np.take_along_axis(idx, order, axis=1)
    expected_w = np.take_along_axis(w, order, axis=1)
    expected_w = expected_w / expected_w.sum(axis=1, keepdims=True)
    np.testing.assert_array_equal(joints, expected_j)
    np.testing.assert_allclose(weights, expected_w, rtol=0, atol=2e-7)


def test_top_k_pads_when_fewer_influences_than_k():
    idx = np.array([[3, 7], [5, 2]])
    w = np.array([[0.25, 0.75], [2.0, 0.0]])
    joints, weights = top_k_weights(idx, w, 4)
    assert joints.shape == weights.shape == (2, 4)
    np.testing.assert_array_equal(joints, [[7, 3, 0, 0], [5, 0, 0, 0]])
    np.testing.assert_allclose(weights, [[0.75, 0.25, 0, 0], [1, 0, 0, 0]], atol=0)


def test_top_k_unused_slots_hold_joint_zero_with_weight_zero():
    idx = np.array([[5, 6, 7, 8, 9, 4]])
    w = np.array([[0.0, 0.6, 0.0, 0.4, 0.0, 0.0]])
    joints, weights = top_k_weights(idx, w, 4)
    np.testing.assert_array_equal(joints, [[6, 8, 0, 0]])
    np.testing.assert_array_equal(weights, np.array([[0.6, 0.4, 0, 0]], np.float32))
    assert (joints[weights == 0] == 0).all()


def test_top_k_single_influence_is_exactly_one():
    joints, weights = top_k_weights(np.array([[4, 1, 2]]), np.array([[0.0, 1e-30, 0.0]]), 4)
    assert joints[0, 0] == 1 and weights[0, 0] == np.float32(1.0)
    assert (weights[0, 1:] == 0).all() and (joints[0, 1:] == 0).all()


def test_top_k_negative_weight_raises():
    with pytest.raises(ValueError, match=r"must be >= 0"):
        top_k_weights(np.array([[0, 1]]), np.array([[1.0, -0.1]]), 4)


def test_top_k_all_zero_row_raises_and_counts_rows():
    w = np.array([[0.5, 0.5], [0.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    with pytest.raises(ValueError, match=r"^2 vertices have no skin weight"):
        top_k_weights(np.zeros((4, 2), int), w, 4)


# ---------------------------------------------------------------------------------------------
# skin


def _chain():
    """Root at the origin, child at (0, 1, 0), both unrotated."""
    return np.stack((np.eye(4), _trans(0, 1, 0)))


def test_skin_identity_pose_returns_bind_vertices():
    rng = np.random.default_rng(2)
    bind = _random_rigid(rng, 5)
    verts = rng.normal(size=(50, 3))
    joints, weights = top_k_weights(rng.integers(0, 5, (50, 6)), rng.random((50, 6)), 4)
    out = skin(verts, joints, weights, bind, bind.copy())
    # float32 weights sum to 1 only to float32 precision, so the blend scales by 1 +- 6e-8
    np.testing.assert_allclose(out, verts, rtol=0, atol=1e-6)
    # with weights that are exact in float32, the bind vertices come back exactly (to rounding)
    out = skin(verts, joints, np.array([[0.5, 0.25, 0.25, 0]] * 50, np.float32), bind, bind)
    np.testing.assert_allclose(out, verts, rtol=0, atol=1e-12)


def test_skin_child_rotation_moves_fully_weighted_vertex():
    bind = _chain()
    posed = bind.copy()
    posed[1] = _trans(0, 1, 0) @ _rot("z", 90)
    verts = np.array([[0.0, 2.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.5]])
    joints = np.array([[1, 0, 0, 0]] * 3, np.uint16)
    weights = np.array([[1, 0, 0, 0]] * 3, np.float32)
    out = skin(verts, joints, weights, bind, posed)
    # (0,2,0): 1 above the child joint, turned +90 deg about Z -> 1 to the -X side of it
    np.testing.assert_allclose(out, [[-1, 1, 0], [0, 1, 0], [0, 2, 0.5]], atol=1e-12)


def test_skin_half_weights_blend_linearly():
    bind = _chain()
    posed = bind.copy()
    posed[1] = _trans(0, 1, 0) @ _rot("z", 90)
    verts = np.array([[0.0, 2.0, 0.0]])
    out = skin(verts, np.array([[0, 1, 0, 0]], np.uint16),
               np.array([[0.5, 0.5, 0, 0]], np.float32), bind, posed)
    np.testing.assert_allclose(out, [[-0.5, 1.5, 0.0]], atol=1e-12)  # mean of (0,2,0), (-1,1,0)


def test_skin_root_rotation_carries_the_whole_chain():
    bind = _chain()
    posed = np.stack((_rot("z", 90), _rot("z", 90) @ _trans(0, 1, 0)))
    verts = np.array([[0.0, 2.0, 0.0], [1.0, 0.0, 0.0]])
    joints = np.array([[1, 0, 0, 0], [0, 0, 0, 0]], np.uint16)
    weights = np.array([[1, 0, 0, 0], [1, 0, 0, 0]], np.float32)
    out = skin(verts, joints, weights, bind, posed)
    np.testing.assert_allclose(out, [[-2, 0, 0], [0, 1, 0]], atol=1e-12)


def test_skin_with_rotated_bind_frames():
    """Only the change of pose matters, not how the bind frames are oriented."""
    bind = np.stack((_rot("y", 40), _trans(0, 1, 0) @ _rot("x", 25)))
    posed = bind.copy()
    posed[1] = _trans(0, 1, 0) @ _rot("z", 90) @ _rot("x", 25)  # same world change as above
    out = skin(np.array([[0.0, 2.0, 0.0]]), np.array([[1, 0, 0, 0]], np.uint16),
               np.array([[1, 0, 0, 0]], np.float32), bind, posed)
    np.testing.assert_allclose(out, [[-1, 1, 0]], atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Skeleton


def _compose(parents: np.ndarray, local: np.ndarray) -> np.ndarray:
    world = np.full_like(local, np.nan)

    def get(j):
        if np.isnan(world[j]).any():
            world[j] = local[j] if parents[j] < 0 else get(parents[j]) @ local[j]
        return world[j]

    for j in range(len(parents)):
        get(j)
    return world


@pytest.mark.parametrize("parents", [
    [-1, 0, 1, 1, 0, 4, 5],
    [3, -1, 1, 1, 2, 0, 1],  # parents after their children in the list
])
def test_local_transforms_compose_back_to_world(parents):
    rng = np.random.default_rng(3)
    parents = np.array(parents, np.int64)
    world = _random_rigid(rng, len(parents))
    sk = Skeleton(names=tuple(f"j{i}" for i in range(len(parents))), parents=parents,
                  transforms=world)
    local = sk.local_transforms()
    assert local.shape == world.shape
    root = int(np.flatnonzero(parents < 0)[0])
    np.testing.assert_allclose(local[root], world[root], atol=0)
    np.testing.assert_allclose(_compose(parents, local), world, atol=1e-12)
    # local frames of a rigid skeleton are rigid
    r = local[:, :3, :3]
    np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.tile(np.eye(3), (len(parents), 1, 1)),
                               atol=1e-12)
    np.testing.assert_allclose(local[:, 3], np.tile([0, 0, 0, 1.0], (len(parents), 1)), atol=1e-12)
    np.testing.assert_array_equal(sk.transforms, world)  # not modified in place


def test_local_transforms_of_chain_are_the_offsets():
    sk = Skeleton(names=("root", "child"), parents=np.array([-1, 0]),
                  transforms=np.stack((_trans(0, 0.5, 0), _trans(0, 1.5, 0) @ _rot("z", 90))))
    local = sk.local_transforms()
    np.testing.assert_allclose(local[1], _trans(0, 1, 0) @ _rot("z", 90), atol=1e-12)


def test_skeleton_is_frozen():
    sk = Skeleton(names=("a",), parents=np.array([-1]), transforms=np.eye(4)[None])
    with pytest.raises(dataclasses.FrozenInstanceError):
        sk.names = ("b",)

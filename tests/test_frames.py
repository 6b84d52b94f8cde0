"""Tests of avatar.geometry.frames: anny (Z up, facing -Y) -> world (Y up, facing +Z), projection."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from avatar.geometry.frames import (ANNY_TO_WORLD, anny_to_world_points, anny_to_world_transforms,
                           project_orthographic)


def test_anny_up_is_world_up():
    np.testing.assert_array_equal(anny_to_world_points(np.array([0.0, 0.0, 1.0])), [0, 1, 0])


def test_anny_front_is_world_plus_z():
    # the body faces -Y in anny and +Z in the world
    np.testing.assert_array_equal(anny_to_world_points(np.array([0.0, -1.0, 0.0])), [0, 0, 1])


def test_anny_left_stays_plus_x():
    np.testing.assert_array_equal(anny_to_world_points(np.array([1.0, 0.0, 0.0])), [1, 0, 0])


def test_left_is_up_cross_front_in_both_frames():
    up_a, front_a, left_a = np.array([0, 0, 1.0]), np.array([0, -1.0, 0]), np.array([1.0, 0, 0])
    np.testing.assert_array_equal(np.cross(up_a, front_a), left_a)
    up_w, front_w, left_w = (anny_to_world_points(x) for x in (up_a, front_a, left_a))
    np.testing.assert_array_equal(np.cross(up_w, front_w), left_w)


def test_matrix_is_a_proper_rotation_and_matches_points():
    assert np.linalg.det(ANNY_TO_WORLD) == pytest.approx(1.0, abs=1e-15)
    np.testing.assert_allclose(ANNY_TO_WORLD @ ANNY_TO_WORLD.T, np.eye(3), atol=0)
    rng = np.random.default_rng(0)
    p = rng.normal(size=(20, 3))
    np.testing.assert_allclose(anny_to_world_points(p), p @ ANNY_TO_WORLD.T, atol=1e-15)
    # lengths preserved
    np.testing.assert_allclose(np.linalg.norm(anny_to_world_points(p), axis=1),
                               np.linalg.norm(p, axis=1), atol=1e-14)


def test_points_keep_leading_shape():
    p = np.arange(2 * 5 * 3, dtype=np.float32).reshape(2, 5, 3)
    out = anny_to_world_points(p)
    assert out.shape == (2, 5, 3) and out.dtype == np.float32
    np.testing.assert_array_equal(out[1, 2], [p[1, 2, 0], p[1, 2, 2], -p[1, 2, 1]])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_numpy_and_torch_agree(dtype):
    rng = np.random.default_rng(1)
    p = rng.normal(size=(4, 7, 3))
    t = torch.tensor(p, dtype=dtype, requires_grad=True)
    out = anny_to_world_points(t)
    assert isinstance(out, torch.Tensor) and out.dtype == dtype and out.shape == (4, 7, 3)
    np.testing.assert_allclose(out.detach().numpy(), anny_to_world_points(p),
                               atol=1e-6 if dtype == torch.float32 else 0)
    out.sum().backward()  # differentiable
    np.testing.assert_allclose(t.grad.numpy().sum(axis=(0, 1)), [28, -28, 28])


def test_transforms_consistent_with_points():
    rng = np.random.default_rng(2)
    q, _ = np.linalg.qr(rng.normal(size=(6, 3, 3)))
    q *= np.sign(np.linalg.det(q))[:, None, None]
    t = np.tile(np.eye(4), (6, 1, 1))
    t[:, :3, :3] = q
    t[:, :3, 3] = rng.normal(size=(6, 3))
    p_local = rng.normal(size=(6, 3))
    homo = np.concatenate((p_local, np.ones((6, 1))), axis=1)
    in_anny = np.einsum("nij,nj->ni", t, homo)[:, :3]
    world_t = anny_to_world_transforms(t)
    in_world = np.einsum("nij,nj->ni", world_t, homo)[:, :3]
    np.testing.assert_allclose(in_world, anny_to_world_points(in_anny), atol=1e-12)
    # still rigid, proper, homogeneous
    np.testing.assert_allclose(np.linalg.det(world_t[:, :3, :3]), 1.0, atol=1e-12)
    np.testing.assert_allclose(world_t[:, 3], np.tile([0, 0, 0, 1.0], (6, 1)), atol=0)
    assert world_t.dtype == np.float64


def test_transforms_single_matrix():
    t = np.eye(4)
    t[:3, 3] = (0.1, 0.2, 1.7)  # a joint 1.7 m up in anny
    w = anny_to_world_transforms(t)
    np.testing.assert_allclose(w[:3, 3], [0.1, 1.7, -0.2], atol=0)
    np.testing.assert_allclose(w[:3, :3], ANNY_TO_WORLD, atol=0)


def test_project_orthographic_analytic():
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 5.0], [0.0, 1.0, -3.0], [-0.5, -0.25, 0.0]])
    uv = project_orthographic(pts, 100.0, 320.0, 240.0)
    # u = s x + cx, v = -s y + cy; depth is ignored; world up is image up (v decreasing)
    np.testing.assert_allclose(uv, [[320, 240], [420, 240], [320, 140], [270, 265]], atol=0)
    assert uv.shape == (4, 2)


def test_project_orthographic_torch_matches_numpy_and_broadcasts():
    pts = np.array([[[0.2, 0.4, 1.0]], [[0.2, 0.4, 1.0]]])  # (2, 1, 3)
    scale = torch.tensor([[10.0], [20.0]], dtype=torch.float64)  # per batch
    out = project_orthographic(torch.tensor(pts), scale, 5.0, 7.0)
    assert isinstance(out, torch.Tensor) and out.shape == (2, 1, 2)
    np.testing.assert_allclose(out.numpy(), [[[7.0, 3.0]], [[9.0, -1.0]]], atol=1e-12)
    np.testing.assert_allclose(out[0].numpy(), project_orthographic(pts[0], 10.0, 5.0, 7.0),
                               atol=1e-12)


# -- the frame functions as the pipeline calls them ------------------------------------------

@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_transforms_torch_matches_numpy(dtype):
    """The body and head models convert their bone frames through the torch path."""
    rng = np.random.default_rng(3)
    t = np.tile(np.eye(4), (2, 5, 1, 1))
    t[..., :3, 3] = rng.normal(size=(2, 5, 3))
    out = anny_to_world_transforms(torch.tensor(t, dtype=dtype))
    assert isinstance(out, torch.Tensor) and out.dtype == dtype and out.shape == (2, 5, 4, 4)
    np.testing.assert_allclose(out.numpy(), anny_to_world_transforms(t),
                               atol=1e-6 if dtype == torch.float32 else 0)


def test_body_model_bones_are_in_the_vertices_frame(body_model):
    """Each bone's origin (its transform's translation, as exported to the GLB) lies among the
    vertices it moves most, and the head bone above the pelvis: bones and vertices share the
    world frame (a bone frame left in anny's Z-up frame would put the head joint ~1 m off)."""
    out = body_model(torch.full((1, 6), 0.5), body_model.identity_pose())
    v = out.vertices[0].numpy()
    bones = out.bone_transforms[0].numpy()
    for name in ("head", "upperarm01.L", "upperleg01.R", "foot.L"):
        b = body_model.bone(name)
        mine = v[body_model.vertex_bone == b]
        lo, hi = mine.min(axis=0) - 0.05, mine.max(axis=0) + 0.05
        assert ((bones[b, :3, 3] >= lo) & (bones[b, :3, 3] <= hi)).all(), name
    assert bones[body_model.bone("head"), 1, 3] > bones[0, 1, 3] + 0.3


def test_camera_projects_as_the_frames_define():
    from avatar.geometry.camera import Camera

    cam = Camera(scale=100.0, cx=320.0, cy=240.0, width=640, height=480)
    pts = np.random.default_rng(4).normal(size=(10, 3))
    np.testing.assert_array_equal(cam.project(pts), project_orthographic(pts, 100.0, 320.0, 240.0))
    moved = cam.translated(np.array([0.1, -0.2, 0.3]))
    np.testing.assert_allclose(moved.project(pts + [0.1, -0.2, 0.3]), cam.project(pts), atol=1e-9)

"""The body model wrapper: one closed surface, valid skin weights, the world frame."""

import numpy as np
import torch

from avatar.body.model import PHENOTYPES
from avatar.body.rig import skin, top_k_weights
from avatar.geometry.mesh import mesh_checks


def test_body_surface_is_one_watertight_component(body_model):
    out = body_model(torch.full((1, 6), 0.5), body_model.identity_pose())
    checks = mesh_checks(out.vertices[0].numpy(), body_model.faces)
    assert checks["watertight"] and checks["edge_manifold"] and checks["winding_consistent"]
    assert checks["components"] == 1
    assert checks["volume_m3"] > 0  # outward normals
    assert len(np.unique(body_model.faces)) == body_model.num_vertices  # no unused vertex


def test_world_frame_is_y_up_and_faces_plus_z(body_model):
    out = body_model(torch.full((1, 6), 0.5), body_model.identity_pose())
    kp = dict(zip(body_model.keypoint_labels, out.keypoints[0].numpy()))
    assert kp["nose"][1] > kp["left_hip"][1] > kp["left_ankle"][1]  # up is +Y
    assert kp["nose"][2] > kp["left_ear"][2]  # the face looks towards +Z
    assert kp["left_shoulder"][0] > kp["right_shoulder"][0]  # the body's left is +X


def test_skin_weights_are_valid(body_model):
    w = body_model.skin_weights
    assert (w >= 0).all()
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-6)
    joints, weights = top_k_weights(body_model.skin_indices, w, 4)
    assert (weights >= 0).all() and joints.max() < body_model.num_bones
    np.testing.assert_allclose(weights.sum(axis=1, dtype=np.float64), 1.0, atol=1e-6)


def test_exported_skinning_reproduces_the_model_pose(body_model):
    """Linear blend skinning with the exported (4-influence) weights follows Anny's own pose."""
    rest = body_model(torch.full((1, 6), 0.5), body_model.identity_pose())
    pose = body_model.identity_pose()
    c, s = np.cos(0.6), np.sin(0.6)
    pose[0, body_model.bone("upperarm01.L"), :3, :3] = torch.tensor(
        [[1, 0, 0], [0, c, -s], [0, s, c]], dtype=torch.float32)
    posed = body_model(torch.full((1, 6), 0.5), pose)
    joints, weights = top_k_weights(body_model.skin_indices, body_model.skin_weights, 4)
    ours = skin(rest.vertices[0].numpy().astype(np.float64), joints, weights,
                rest.bone_transforms[0].numpy().astype(np.float64),
                posed.bone_transforms[0].numpy().astype(np.float64))
    err = np.linalg.norm(ours - posed.vertices[0].numpy(), axis=1)
    assert err.mean() < 0.002 and err.max() < 0.03  # metres; 9 -> 4 influences


def test_phenotype_order():
    assert PHENOTYPES == ("gender", "age", "muscle", "weight", "height", "proportions")


def test_cache_ready_reads_this_anny_versions_folder(tmp_path):
    from anny.models.model_data import CURRENT_DATA_VERSION
    from anny.paths import get_anny_cache_path, set_anny_cache_path

    from avatar.body.model import cache_ready

    previous = get_anny_cache_path()
    try:
        set_anny_cache_path(tmp_path)
        assert not cache_ready()
        (tmp_path / f"v{CURRENT_DATA_VERSION - 1}").mkdir()
        (tmp_path / f"v{CURRENT_DATA_VERSION - 1}" / "build_model_data_0.safetensors").touch()
        assert not cache_ready()  # an older anny's cache does not count
        (tmp_path / f"v{CURRENT_DATA_VERSION}").mkdir()
        (tmp_path / f"v{CURRENT_DATA_VERSION}" / "build_model_data_0.safetensors").touch()
        assert cache_ready()
    finally:
        set_anny_cache_path(previous)

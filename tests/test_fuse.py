"""avatar.stages.fuse: red-green refinement and face fusion keep one closed, rigged surface."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from avatar.config import FaceConfig
from avatar.face.model import load_face_model
from avatar.face.params import FaceParams
from avatar.geometry.camera import Camera
from avatar.records import Surface
from avatar.stages.fuse import midpoint_skin, fuse_face, place_face, region_weights
from avatar.geometry.subdivide import refine
from avatar.body.rig import top_k_weights
from avatar.geometry.grid import is_clean
from avatar.geometry.mesh import signed_volume


@pytest.fixture(scope="module")
def fm():
    return load_face_model()


def test_refinement_keeps_the_surface_closed_and_unchanged():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces, np.int64)
    marked = v[f].mean(axis=1)[:, 2] > 0.3  # a cap
    nf, edges, parent, corner = refine(f, len(v), marked)
    nv = np.concatenate((v, 0.5 * (v[edges[:, 0]] + v[edges[:, 1]])))
    assert is_clean(nv, nf)
    # Midpoints on the chords: the same piecewise-linear surface, so the same volume and area.
    assert signed_volume(nv, nf) == pytest.approx(signed_volume(v, f), rel=1e-12)
    area = lambda vv, ff: np.linalg.norm(np.cross(vv[ff[:, 1]] - vv[ff[:, 0]],  # noqa: E731
                                                  vv[ff[:, 2]] - vv[ff[:, 0]]), axis=1).sum()
    assert area(nv, nf) == pytest.approx(area(v, f), rel=1e-12)
    assert len(nf) > len(f) + 3 * marked.sum()  # marked faces split 1-to-4
    assert parent.max() < len(f) and corner.min() >= 0 and corner.max() <= 2


def test_refining_nothing_changes_nothing():
    sphere = trimesh.creation.icosphere(subdivisions=1)
    f = np.asarray(sphere.faces, np.int64)
    nf, edges, parent, _ = refine(f, len(sphere.vertices), np.zeros(len(f), bool))
    assert len(edges) == 0 and np.array_equal(nf, f) and np.array_equal(parent, np.arange(len(f)))


def test_blended_skin_weights_sum_to_one():
    rng = np.random.default_rng(0)
    idx = rng.integers(0, 6, (50, 4))
    w = rng.random((50, 4))
    joints, weights = top_k_weights(idx, w, 4)
    edges = rng.integers(0, 50, (30, 2))
    j2, w2 = midpoint_skin(joints, weights, edges)
    np.testing.assert_allclose(w2.sum(axis=1), 1.0, atol=1e-6)
    for row in range(30):  # no joint twice in a row
        used = j2[row][w2[row] > 0]
        assert len(used) == len(set(used.tolist()))


def test_region_weights(fm):
    w = region_weights(fm)
    assert w.shape == (fm.num_head_vertices,) and w.min() >= 0 and w.max() <= 1
    assert 0.1 < (w > 0.5).mean() < 0.9  # the face (densely meshed), not the whole head
    from scipy.spatial import cKDTree

    lm = fm.landmarks(fm.mean[None, :fm.num_vertices])[0][fm.landmark_valid]
    d = cKDTree(lm).query(fm.mean[:fm.num_head_vertices])[0]
    assert w[d > 0.051].max() == 0  # beyond core + blend width (2.5 + 2.5 cm): the body's
    assert (d > 0.051).mean() > 0.05  # and there is such a part (the back of the head)


def _face_params(fm, scale):
    from scipy.spatial.transform import Rotation

    return FaceParams(identity=np.zeros(fm.num_identity, np.float32),
                      expression=np.zeros(fm.num_expression, np.float32),
                      jaw=np.zeros(3, np.float32), eyes=np.zeros((2, 3), np.float32),
                      rotation=Rotation.from_rotvec([0, 0.2, 0]).as_matrix().astype(np.float32),
                      scale=scale, translation=np.array([250.0, 60.0], np.float32),
                      light=np.zeros((9, 3), np.float32), albedo=np.full(3, 0.5, np.float32))


@pytest.fixture(scope="module")
def body(body_model):
    """The mean body (rest pose) with its skin weights and UVs, and a camera seeing it."""
    import torch

    with torch.no_grad():
        out = body_model.forward(torch.full((1, 6), 0.5), body_model.identity_pose())
    v = out.vertices[0].detach().numpy().astype(np.float64)
    joints, weights = top_k_weights(body_model.skin_indices, body_model.skin_weights, 4)
    head = out.bone_transforms[0, body_model.bone("head"), :3, 3].detach().numpy()
    return v, joints, weights, head


def test_fusion_into_the_body_mesh(fm, body_model, body):
    v, joints, weights, head = body
    cam = Camera(scale=200.0, cx=250.0 - 200.0 * head[0], cy=60.0 + 200.0 * head[1],
                 width=500, height=500)
    placed = place_face(fm, _face_params(fm, 200.0), cam, head, FaceConfig())
    part = body_model.vertex_bone[body_model.faces[:, 0]]
    fused = fuse_face(Surface(v, body_model.faces, body_model.uv, body_model.face_uv, part,
                              joints, weights), placed, head_vertex=fm.body_vertex,
                      levels=1).surface
    assert is_clean(fused.vertices, fused.faces)
    assert signed_volume(fused.vertices, fused.faces) > 0
    np.testing.assert_allclose(fused.weights.sum(axis=1), 1.0, atol=1e-6)
    assert fused.face_uv.max() < len(fused.uv) and len(fused.face_part) == len(fused.faces)
    assert len(fused.faces) > len(body_model.faces)
    # The face's centre vertices lie on the placed head (region weight 1, then the snap).
    core = fm.body_vertex[placed.region > 0.999]
    from avatar.eval.metrics import point_to_surface

    d = point_to_surface(fused.vertices[core], placed.vertices, placed.faces)
    assert np.percentile(d, 95) < 1e-4
    # Vertices far from the face keep the body's position exactly.
    far = np.linalg.norm(v - head, axis=1) > 0.4
    np.testing.assert_array_equal(fused.vertices[:len(v)][far], v[far].astype(np.float32))
    # Morph targets: jawOpen moves the chin down, nothing moves below the neck.
    jaw = fused.morph_deltas[list(fused.morph_names).index("jawOpen")]
    assert jaw[:, 1].min() < -0.005
    assert np.abs(fused.morph_deltas[:, :len(v)][:, far]).max() == 0


def test_fusion_by_closest_points_on_another_surface(fm):
    """A surface without the body's topology (a sphere round the head) gets the face by
    closest points and stays closed."""
    cam = Camera(scale=300.0, cx=150.0, cy=150.0, width=300, height=300)
    placed = place_face(fm, _face_params(fm, 300.0), cam, np.zeros(3), FaceConfig())
    centre = placed.vertices.mean(axis=0)
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.11)
    v = np.asarray(sphere.vertices) + centre
    f = np.asarray(sphere.faces, np.int64)
    uv = np.zeros((1, 2), np.float32)
    joints = np.zeros((len(v), 4), np.uint16)
    weights = np.zeros((len(v), 4), np.float32)
    weights[:, 0] = 1
    fusion = fuse_face(Surface(v, f, uv, np.zeros_like(f), np.zeros(len(f), np.int64), joints,
                               weights), placed, head_vertex=None, levels=1)
    fused = fusion.surface
    assert is_clean(fused.vertices, fused.faces)
    assert fusion.stats["region_vertices"] > 0
    np.testing.assert_allclose(fused.weights.sum(axis=1), 1.0, atol=1e-6)


def test_a_face_with_its_own_scale_is_placed_on_its_landmarks(fm):
    """Fitted with another scale than the body camera's, the head is placed scaled by their
    ratio: it projects through the camera where the fit put it in the photo."""
    cam = Camera(scale=300.0, cx=150.0, cy=150.0, width=300, height=300)
    for own in (300.0, 240.0, 360.0):
        params = _face_params(fm, own)
        placed = place_face(fm, params, cam, np.zeros(3), FaceConfig())
        ratio = np.cbrt(np.linalg.det(placed.transform[:3, :3]))
        assert ratio == pytest.approx(own / 300.0)
        head = fm.vertices(params.identity[None], params.expression[None], params.jaw[None],
                           params.eyes[None])[0, :fm.num_head_vertices]
        np.testing.assert_allclose(cam.project(placed.vertices), params.project(head),
                                   atol=1e-3)

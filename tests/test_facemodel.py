"""The linear head model (avatar.face.model) and its MediaPipe landmark correspondence."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from avatar.errors import DependencyError
from avatar.face.model import (
    EYE_LEFT,
    EYE_RIGHT,
    JOINTS,
    MEDIAPIPE_LANDMARKS,
    MODEL_PATH,
    NUM_LANDMARKS,
    PARTS,
    FaceModel,
    head_to_world,
)
from avatar.geometry.rotations import rotvec_to_matrix

ROOT = Path(__file__).resolve().parent.parent
#: MediaPipe landmarks that mirror each other: eye corners, mouth corners, iris centres,
#: upper and lower lids, brows, nostrils, inner lip corners.
MIRROR_PAIRS = [(33, 263), (133, 362), (61, 291), (468, 473), (159, 386), (145, 374),
                (105, 334), (98, 327), (78, 308)]
MIDLINE = ("nose_tip", "chin", "forehead")


@pytest.fixture(scope="module")
def fm() -> FaceModel:
    return FaceModel.load()


@pytest.fixture(scope="module")
def script():
    """scripts/make_face_model.py as a module (its geometry helpers)."""
    spec = importlib.util.spec_from_file_location("make_face_model",
                                                  ROOT / "scripts" / "make_face_model.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _random_inputs(fm, b=3, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(b, fm.num_identity)).astype(np.float32),
            rng.uniform(0, 1, (b, fm.num_expression)).astype(np.float32),
            rng.uniform(-0.3, 0.3, (b, 3)).astype(np.float32),
            rng.uniform(-0.3, 0.3, (b, 2, 3)).astype(np.float32))


def _mid_x(fm) -> float:
    """The mean head's mid-plane (x) from its head-surface vertices."""
    return float(np.median(fm.mean[:fm.num_head_vertices, 0]))


def _named(fm, name: str) -> np.ndarray:
    return fm.landmarks(fm.mean[:fm.num_vertices])[MEDIAPIPE_LANDMARKS[name]]


# -- the file -------------------------------------------------------------------------------------

def test_file_is_small_float32_and_documented(fm):
    assert MODEL_PATH.stat().st_size < 8e6
    for name in ("mean", "identity_basis", "identity_std", "expression_basis", "jaw_weights",
                 "eye_weights", "landmark_bary"):
        assert getattr(fm, name).dtype == np.float32, name
    p = fm.provenance
    assert p["anny_version"] == "0.6.2" and p["heads"] >= 1000 and "seed" in p
    assert p["landmarks"]["detected"] > 0 and "linearisation" in p


def test_shapes(fm):
    v, p = fm.num_vertices, fm.num_vertices + len(JOINTS)
    assert fm.mean.shape == (p, 3)
    assert fm.identity_basis.shape == (fm.num_identity, p, 3)
    assert fm.expression_basis.shape == (52, p, 3) and len(fm.expression_labels) == 52
    assert fm.faces.shape[1] == 3 and fm.faces.min() == 0 and fm.faces.max() == v - 1
    assert fm.face_part.shape == (len(fm.faces),) and fm.face_part.max() < len(PARTS)
    assert fm.anny_vertex.shape == (v,) and len(np.unique(fm.anny_vertex)) == v
    assert fm.body_vertex.shape == (fm.num_head_vertices,)
    assert fm.body_face.shape == ((fm.face_part < EYE_LEFT).sum(),)
    assert (fm.face_part[:len(fm.body_face)] < EYE_LEFT).all()
    assert fm.jaw_weights.shape == (v,) and fm.eye_weights.shape == (2, v)
    assert fm.landmark_face.shape == (NUM_LANDMARKS,)
    assert fm.landmark_bary.shape == (NUM_LANDMARKS, 3)
    ident, expr, jaw, eyes = _random_inputs(fm, b=2)
    out = fm.vertices(ident, expr, jaw, eyes)
    assert isinstance(out, np.ndarray) and out.shape == (2, v, 3) and out.dtype == np.float32
    out = fm.vertices(torch.from_numpy(ident))
    assert isinstance(out, torch.Tensor) and out.shape == (2, v, 3) and out.dtype == torch.float32
    assert fm.joints(ident).shape == (2, len(JOINTS), 3)
    assert fm.landmarks(out).shape == (2, NUM_LANDMARKS, 3)


def test_truncated_load(fm):
    small = FaceModel.load(identity_components=8)
    assert small.num_identity == 8
    np.testing.assert_array_equal(small.identity_basis, fm.identity_basis[:8])


# -- evaluation -----------------------------------------------------------------------------------

def test_zero_coefficients_give_the_mean(fm):
    out = fm.points(np.zeros((1, fm.num_identity)), np.zeros((1, 52)), np.zeros((1, 3)),
                    np.zeros((1, 2, 3)))
    np.testing.assert_allclose(out[0], fm.mean, atol=1e-7)
    out = fm.points(torch.zeros(1, fm.num_identity), jaw=torch.zeros(1, 3))
    np.testing.assert_allclose(out[0].numpy(), fm.mean, atol=1e-7)


def test_identity_and_expression_are_linear(fm):
    a_i, a_e, _, _ = _random_inputs(fm, b=1, seed=1)
    b_i, b_e, _, _ = _random_inputs(fm, b=1, seed=2)
    base = fm.vertices(np.zeros_like(a_i), np.zeros_like(a_e))
    f = lambda i, e: fm.vertices(i, e) - base
    np.testing.assert_allclose(f(a_i + 2 * b_i, a_e - b_e),
                               f(a_i, a_e) + 2 * f(b_i, 0 * b_e) - f(0 * a_i, b_e), atol=2e-6)


def test_torch_matches_numpy_and_is_differentiable(fm):
    ident, expr, jaw, eyes = _random_inputs(fm, b=3, seed=3)
    ref = fm.vertices(ident, expr, jaw, eyes)
    args = [torch.tensor(a, requires_grad=True) for a in (ident, expr, jaw, eyes)]
    out = fm.vertices(*args)
    np.testing.assert_allclose(out.detach().numpy(), ref, atol=2e-6)
    fm.landmarks(out).square().sum().backward()
    for a in args:
        assert a.grad is not None and torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0
    # Also at rest (rotation vector 0): finite gradients.
    jaw0 = torch.zeros(1, 3, requires_grad=True)
    fm.landmarks(fm.vertices(jaw=jaw0)).sum().backward()
    assert torch.isfinite(jaw0.grad).all() and jaw0.grad.abs().sum() > 0
    np.testing.assert_allclose(fm.landmarks(ref), fm.landmarks(torch.from_numpy(ref)).numpy(),
                               atol=1e-6)


def test_rotation_matrices_match_scipy():
    from scipy.spatial.transform import Rotation

    rv = np.array([[0, 0, 0], [1e-6, -2e-6, 0], [0.3, -0.2, 0.1], [0, 0, np.pi - 1e-3],
                   [-1.2, 0.4, 2.0]])
    r = rotvec_to_matrix(torch.tensor(rv, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(r, Rotation.from_rotvec(rv).as_matrix(), atol=1e-9)


def test_jaw_opens_the_mouth_by_blend_skinning(fm):
    from scipy.spatial.transform import Rotation

    rv = np.array([[0.3, 0.05, -0.02]])
    closed = fm.vertices(jaw=np.zeros((1, 3)))[0]
    opened = fm.vertices(jaw=rv)[0]
    chin, forehead = (MEDIAPIPE_LANDMARKS[n] for n in ("chin", "forehead"))
    lc, lo = fm.landmarks(closed), fm.landmarks(opened)
    assert lo[chin, 1] < lc[chin, 1] - 0.005  # the chin goes down by more than 5 mm
    assert lo[chin, 2] < lc[chin, 2]  # and back
    assert np.linalg.norm(lo[forehead] - lc[forehead]) < 1e-6
    # Each vertex moves by its jaw weight times the rigid rotation about the jaw joint.
    pivot = fm.mean[fm.num_vertices + JOINTS.index("jaw")]
    rigid = (closed - pivot) @ Rotation.from_rotvec(rv[0]).as_matrix().T + pivot
    np.testing.assert_allclose(opened - closed, fm.jaw_weights[:, None] * (rigid - closed),
                               atol=2e-6)
    assert fm.jaw_weights.max() > 0.9 and (fm.jaw_weights > 0.5).sum() > 100
    assert (fm.jaw_weights[fm.num_head_vertices:] == 0).all()  # not the eyeballs


def test_eyes_turn_only_the_eyeballs(fm):
    gaze = np.zeros((1, 2, 3), np.float32)
    gaze[0, :, 1] = 0.3  # both eyes look to the person's left (+X)
    rest, turned = fm.vertices(eyes=np.zeros_like(gaze))[0], fm.vertices(eyes=gaze)[0]
    moved = np.linalg.norm(turned - rest, axis=1) > 1e-7
    eyeballs = np.arange(fm.num_vertices) >= fm.num_head_vertices
    assert moved[eyeballs].mean() > 0.5
    # Of the head surface, only the eyelids follow the eyes, a little (Anny's skin weights).
    weighted = fm.eye_weights.sum(axis=0) > 0
    assert not (moved & ~eyeballs & ~weighted).any()
    assert fm.eye_weights[:, :fm.num_head_vertices].max() < 0.2
    iris = MEDIAPIPE_LANDMARKS["left_iris"]
    assert fm.landmarks(turned)[iris, 0] > fm.landmarks(rest)[iris, 0] + 0.002


def test_fit_identity_recovers_the_coefficients(fm):
    ident, expr, _, _ = _random_inputs(fm, b=2, seed=4)
    v = fm.vertices(ident, expr)
    np.testing.assert_allclose(fm.fit_identity(v, expr), ident, atol=2e-3)
    head = np.arange(fm.num_vertices) < fm.num_head_vertices
    np.testing.assert_allclose(fm.fit_identity(v, expr, mask=head), ident, atol=5e-3)
    out = fm.fit_identity(torch.from_numpy(fm.vertices(ident)))
    assert isinstance(out, torch.Tensor) and out.shape == (2, fm.num_identity)


def test_bad_inputs_raise_clear_errors(fm, tmp_path):
    with pytest.raises(ValueError, match=r"identity must have shape \(B, \d+\)"):
        fm.vertices(np.zeros((1, fm.num_identity + 1)))
    with pytest.raises(ValueError, match="share the batch size"):
        fm.vertices(np.zeros((2, fm.num_identity)), np.zeros((3, 52)))
    with pytest.raises(ValueError, match="at least one"):
        fm.vertices()
    with pytest.raises(ValueError, match="identity_components must be in"):
        FaceModel.load(identity_components=10_000)
    with pytest.raises(DependencyError, match="make_face_model.py"):
        FaceModel.load(tmp_path / "missing.npz")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(DependencyError, match="cannot be read"):
        FaceModel.load(tmp_path / "bad.npz")
    with pytest.raises(KeyError, match="jawOpen"):
        fm.expression_vector({"jawOpne": 1.0})
    assert fm.expression_vector({"jawOpen": 0.5})[fm.expression_labels.index("jawOpen")] == 0.5


# -- landmarks ------------------------------------------------------------------------------------

def test_landmark_barycentrics_are_valid(fm):
    b = fm.landmark_bary
    assert (b >= 0).all() and np.allclose(b.sum(axis=1), 1, atol=1e-5)
    assert fm.landmark_face.min() >= 0 and fm.landmark_face.max() < len(fm.faces)
    assert fm.landmark_valid.sum() >= 400  # most of the 478 are seen in most renders
    spread = fm.landmark_spread_mm[fm.landmark_valid]
    assert (spread >= 0).all() and np.median(spread) < 5.0


def test_landmarks_lie_on_the_mean_surface(fm):
    import igl

    v = fm.mean[:fm.num_vertices].astype(np.float64)
    lm = fm.landmarks(v)
    d2, _, _ = igl.point_mesh_squared_distance(lm, v, fm.faces)
    assert np.sqrt(d2).max() < 1e-6
    # The face looks along +Z: the landmarks lie in front of the head joint (the origin).
    assert (lm[fm.landmark_valid, 2] > 0).mean() > 0.95


def test_landmarks_left_right_structure(fm):
    x0 = _mid_x(fm)
    lm = fm.landmarks(fm.mean[:fm.num_vertices])
    for right, left in MIRROR_PAIRS:
        r, l = lm[right], lm[left]
        assert r[0] < x0 < l[0], (right, left)  # the person's right is -X
        mirrored = np.array([2 * x0 - r[0], r[1], r[2]])
        assert np.linalg.norm(mirrored - l) < 0.003, (right, left, mirrored - l)
    for name in MIDLINE:
        assert abs(_named(fm, name)[0] - x0) < 0.003, name
    assert _named(fm, "forehead")[1] > _named(fm, "nose_tip")[1] > _named(fm, "chin")[1]
    # The iris centres and contours lie on the eyeballs of their side.
    part = fm.face_part[fm.landmark_face]
    assert (part[468:473] == EYE_RIGHT).all() and (part[473:478] == EYE_LEFT).all()


def test_head_matches_the_body_model(fm, body_model):
    """The frame (head_to_world) and the indexing (body_vertex) agree with the live body model:
    its neutral head in its identity pose, mapped into the head frame, is in the identity span
    (the vertices only the head bone moves; the neck blends in the neck bones)."""
    with torch.no_grad():
        out = body_model(torch.full((1, 6), 0.5), body_model.identity_pose())
    head = body_model.bone("head")
    m = head_to_world(out.bone_transforms.numpy(), out.rest_bone_transforms.numpy(), head)[0]
    v = (out.vertices[0].numpy()[fm.body_vertex] - m[:3, 3]) @ m[:3, :3]
    weight = (body_model.skin_weights * (body_model.skin_indices == head)).sum(axis=1)
    rows = np.zeros(fm.num_vertices, bool)
    rows[:fm.num_head_vertices] = weight[fm.body_vertex] > 0.999
    assert rows.sum() > 1000
    nf = len(fm.body_face)
    np.testing.assert_array_equal(body_model.faces[fm.body_face], fm.body_vertex[fm.faces[:nf]])
    padded = fm.mean[None, :fm.num_vertices].copy()
    padded[0, :fm.num_head_vertices] = v
    fit = fm.vertices(fm.fit_identity(padded, mask=rows))[0]
    assert np.linalg.norm(fit[rows] - padded[0, rows], axis=1).max() < 0.002
    # torch agrees, and at rest the map is the translation to the rest head joint.
    mt = head_to_world(out.bone_transforms, out.rest_bone_transforms, head)[0]
    np.testing.assert_allclose(mt.numpy(), m, atol=1e-5)
    rest = head_to_world(out.rest_bone_transforms.numpy(), out.rest_bone_transforms.numpy(),
                         head)[0]
    np.testing.assert_allclose(rest[:3, :3], np.eye(3), atol=1e-6)
    np.testing.assert_allclose(rest[:3, 3], out.rest_bone_transforms[0, head, :3, 3], atol=1e-6)


# -- the build script's geometry -------------------------------------------------------------------

def test_cast_rays_matches_a_naive_loop(script):
    rng = np.random.default_rng(5)
    tris = rng.normal(size=(40, 3, 3))
    origins = rng.normal(size=(25, 3)) * 0.2 + np.array([0, 0, 4.0])
    dirs = rng.normal(size=(25, 3)) * 0.2 + np.array([0, 0, -1.0])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    face, t, bary = script.cast_rays(origins, dirs, tris, chunk=7)
    for i in range(len(origins)):
        best = (np.inf, -1)
        for k, (a, b, c) in enumerate(tris):  # solve o + t d = a + u (b - a) + v (c - a)
            m = np.stack((-dirs[i], b - a, c - a), axis=1)
            if abs(np.linalg.det(m)) < 1e-12:
                continue
            tt, u, v = np.linalg.solve(m, origins[i] - a)
            if u >= 0 and v >= 0 and u + v <= 1 and tt > 0 and tt < best[0]:
                best = (tt, k)
        assert face[i] == best[1]
        if best[1] >= 0:
            assert t[i] == pytest.approx(best[0])
            np.testing.assert_allclose(bary[i] @ tris[face[i]], origins[i] + t[i] * dirs[i],
                                       atol=1e-9)
    assert (face >= 0).sum() > 3


def test_screened_cast_matches_the_full_cast(script):
    from avatar.synth.people import SynthCamera

    rng = np.random.default_rng(8)
    tris = rng.normal(size=(300, 3, 3)) * 0.05
    view = np.eye(4)
    view[:3, 3] = (0.0, 0.0, 5.0)
    cam = SynthCamera("ortho", 128, 128, view, scale=800.0, cx=64.0, cy=64.0)
    uv = rng.uniform(20, 108, (60, 2))
    origins, dirs = script.pixel_rays(cam, uv)
    tri_uv = cam.project(tris.reshape(-1, 3)).reshape(-1, 3, 2)
    full = script.cast_rays(origins, dirs, tris)
    screened = script.cast_rays_screened(origins, dirs, uv, tris, tri_uv)
    np.testing.assert_array_equal(full[0], screened[0])
    assert (full[0] >= 0).sum() > 10
    hit = full[0] >= 0
    np.testing.assert_allclose(full[2][hit], screened[2][hit], atol=1e-12)


@pytest.mark.parametrize("kind", ["ortho", "persp"])
def test_pixel_rays_invert_the_camera(script, kind):
    from avatar.synth.people import SynthCamera

    view = np.eye(4)
    view[:3, 3] = (0.02, 1.6, 5.0 if kind == "ortho" else 0.6)
    if kind == "ortho":
        cam = SynthCamera("ortho", 256, 256, view, scale=900.0, cx=110.0, cy=1600.0)
    else:
        a = 0.2
        view[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        cam = SynthCamera("persp", 256, 256, view, fx=700.0, fy=700.0, cx=130.0, cy=120.0)
    pts = np.random.default_rng(6).normal(size=(10, 3)) * 0.05 + np.array([0.0, 1.6, 0.0])
    origins, dirs = script.pixel_rays(cam, cam.project(pts))
    rel = pts - origins
    off_ray = rel - (rel * dirs).sum(axis=1, keepdims=True) * dirs
    assert np.linalg.norm(off_ray, axis=1).max() < 1e-9
    assert ((rel * dirs).sum(axis=1) > 0).all()  # in front of the camera


def test_geometric_median_ignores_outliers(script):
    pts = np.concatenate((np.random.default_rng(7).normal(size=(30, 3)) * 1e-3,
                          np.full((8, 3), 0.5)))
    assert np.linalg.norm(script.geometric_median(pts)) < 2e-3

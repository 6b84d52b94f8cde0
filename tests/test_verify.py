"""Tests of avatar.stages.verify: mesh invariants and silhouette IoU."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from avatar.geometry.mesh import mesh_checks
from avatar.stages.verify import silhouette_iou


def _box(extents=(1.0, 1.0, 1.0)):
    b = trimesh.creation.box(extents=extents)
    return np.asarray(b.vertices, np.float64), np.asarray(b.faces, np.int64)


def _sphere():
    s = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    return np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)


def _agree_with_trimesh(v, f, checks):
    tm = trimesh.Trimesh(v, f, process=False)
    # trimesh: is_watertight = every edge in exactly two faces; winding checked separately.
    assert checks["edge_manifold"] == tm.is_watertight
    assert checks["watertight"] == (tm.is_watertight and tm.is_winding_consistent)


@pytest.mark.parametrize("make", [_box, _sphere], ids=["box", "icosphere"])
def test_closed_meshes_pass(make):
    v, f = make()
    c = mesh_checks(v, f)
    assert c["vertices"] == len(v) and c["faces"] == len(f)
    assert c["finite"] and c["watertight"] and c["edge_manifold"] and c["winding_consistent"]
    assert c["components"] == 1
    assert c["volume_m3"] > 0
    assert c["degenerate_faces"] == 0
    _agree_with_trimesh(v, f, c)


def test_box_volume_is_exact():
    v, f = _box((2.0, 3.0, 4.0))
    assert mesh_checks(v, f)["volume_m3"] == pytest.approx(24.0, abs=1e-9)


def test_box_volume_is_translation_invariant():
    v, f = _box((2.0, 3.0, 4.0))
    assert mesh_checks(v + [10.0, -7.0, 3.0], f)["volume_m3"] == pytest.approx(24.0, abs=1e-9)


def test_icosphere_volume_below_sphere():
    v, f = _sphere()
    vol = mesh_checks(v, f)["volume_m3"]
    assert 0.9 * 4 / 3 * np.pi < vol < 4 / 3 * np.pi
    assert vol == pytest.approx(trimesh.Trimesh(v, f, process=False).volume, rel=1e-12)


def test_inside_out_box_has_negative_volume_but_stays_watertight():
    v, f = _box((2.0, 3.0, 4.0))
    c = mesh_checks(v, f[:, ::-1])
    assert c["watertight"] and c["winding_consistent"]
    assert c["volume_m3"] == pytest.approx(-24.0, abs=1e-9)


def test_box_with_a_face_removed_is_open():
    v, f = _box()
    f = f[1:]
    c = mesh_checks(v, f)
    assert not c["watertight"]
    assert not c["edge_manifold"]
    assert not c["winding_consistent"]
    assert c["components"] == 1
    _agree_with_trimesh(v, f, c)


def test_box_with_a_face_flipped_is_manifold_but_inconsistent():
    v, f = _box()
    f = f.copy()
    f[0] = f[0, ::-1]
    c = mesh_checks(v, f)
    assert c["edge_manifold"]
    assert not c["winding_consistent"]
    assert not c["watertight"]
    _agree_with_trimesh(v, f, c)
    assert not trimesh.Trimesh(v, f, process=False).is_winding_consistent


def test_two_disjoint_boxes_are_two_components():
    v, f = _box()
    v2 = np.concatenate((v, v + [5.0, 0.0, 0.0]))
    f2 = np.concatenate((f, f + len(v)))
    c = mesh_checks(v2, f2)
    assert c["components"] == 2
    assert c["watertight"]
    assert c["volume_m3"] == pytest.approx(2.0, abs=1e-12)
    _agree_with_trimesh(v2, f2, c)


def test_unreferenced_vertices_are_not_components():
    v, f = _box()
    v2 = np.concatenate((v, [[9.0, 9.0, 9.0], [8.0, 8.0, 8.0]]))
    c = mesh_checks(v2, f)
    assert c["components"] == 1 and c["vertices"] == 10


def test_edge_shared_by_four_faces_is_not_manifold():
    v, f = _box()
    # a second box sharing one edge of the first: that edge is used by four faces
    edge = f[0, :2]
    a, b = v[edge[0]], v[edge[1]]
    v2 = np.concatenate((v, (a + b) - v))  # point reflection through the edge centre
    f2 = np.concatenate((f, f[:, ::-1] + len(v)))  # a reflection turns the winding inside out
    # weld the reflected copies of the two edge vertices onto the originals
    remap = np.arange(len(v2))
    for i in edge:
        j = len(v) + int(np.argmin(np.linalg.norm(v2[len(v):] - v[i], axis=1)))
        remap[j] = i
    f2 = remap[f2]
    c = mesh_checks(v2, f2)
    assert not c["edge_manifold"] and not c["watertight"]
    assert c["components"] == 1
    _agree_with_trimesh(v2, f2, c)


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_nan_vertex_is_not_finite():
    v, f = _box()
    v = v.copy()
    v[3, 1] = np.nan
    c = mesh_checks(v, f)
    assert c["finite"] is False
    assert c["watertight"]  # topology alone is unchanged
    v[3, 1] = np.inf
    assert mesh_checks(v, f)["finite"] is False


def test_degenerate_face_counted():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0]], np.float64)
    f = np.array([[0, 1, 2], [0, 1, 3]])  # the second triangle is collinear
    assert mesh_checks(v, f)["degenerate_faces"] == 1


def test_checks_are_plain_python_types():
    v, f = _box()
    c = mesh_checks(v.astype(np.float32), f.astype(np.int32))
    for key in ("finite", "watertight", "edge_manifold", "winding_consistent"):
        assert type(c[key]) is bool, key
    for key in ("vertices", "faces", "components", "degenerate_faces"):
        assert type(c[key]) is int, key
    assert type(c["volume_m3"]) is float


# ---------------------------------------------------------------------------------------------
# silhouette_iou


def test_iou_disjoint_is_zero():
    a = np.zeros((8, 8), bool)
    b = np.zeros((8, 8), bool)
    a[:, :4] = True
    b[:, 4:] = True
    assert silhouette_iou(a, b) == 0.0


def test_iou_identical_is_one():
    a = np.zeros((8, 8), bool)
    a[2:6, 1:7] = True
    assert silhouette_iou(a, a.copy()) == 1.0


def test_iou_half_overlap_is_one_third():
    a = np.zeros((8, 8), bool)
    b = np.zeros((8, 8), bool)
    a[:, 0:4] = True
    b[:, 2:6] = True  # same area, overlapping by half: I = A/2, U = 3A/2
    assert silhouette_iou(a, b) == pytest.approx(1 / 3, abs=1e-15)


def test_iou_both_empty_is_one():
    z = np.zeros((5, 7), bool)
    assert silhouette_iou(z, z) == 1.0


def test_iou_one_empty_is_zero_and_symmetric():
    a = np.zeros((6, 6), bool)
    b = np.zeros((6, 6), bool)
    a[1:3, 1:5] = True
    assert silhouette_iou(a, b) == 0.0
    rng = np.random.default_rng(0)
    x, y = rng.random((2, 20, 20)) > 0.5
    assert silhouette_iou(x, y) == silhouette_iou(y, x)
    assert 0.0 <= silhouette_iou(x, y) <= 1.0
    assert isinstance(silhouette_iou(x, y), float)


def test_the_rasterised_silhouette_matches_the_render(tmp_path):
    """The "check" render level's silhouette (numpy/OpenCV, no OpenGL) against pyrender's
    front view through the same camera: the same pixels but for the outline."""
    import trimesh

    from avatar.body.rig import Skeleton
    from avatar.geometry.camera import Camera
    from avatar.records import AvatarMesh
    from avatar.render import camera_view, get_renderer
    from avatar.stages.verify import silhouette, silhouette_iou

    sphere = trimesh.creation.icosphere(3, radius=0.4)
    v = np.asarray(sphere.vertices, np.float32) + [0.1, 0.9, 0.0]
    f = np.asarray(sphere.faces, np.int64)
    cam = Camera(scale=200.0, cx=160.0, cy=260.0, width=320, height=300)
    mesh = AvatarMesh(vertices=v, faces=f, uv=np.zeros((1, 2), np.float32),
                      face_uv=np.zeros_like(f), texture=np.zeros((4, 4, 3), np.uint8),
                      skeleton=Skeleton(names=("root",), parents=np.array([-1]),
                                        transforms=np.eye(4)[None]),
                      joints=np.zeros((len(v), 4), np.uint16),
                      weights=np.tile([1.0, 0, 0, 0], (len(v), 1)).astype(np.float32))
    fast = silhouette(mesh, cam)
    view, xmag, ymag = camera_view(cam)
    _, reference, _ = get_renderer().render(v, f, view=view, xmag=xmag, ymag=ymag,
                                            size=(cam.width, cam.height))
    assert fast.shape == reference.shape == (300, 320)
    assert silhouette_iou(fast, reference) > 0.98


def test_studio_lighting_shows_the_shape_and_headlight_is_unchanged():
    """The verification's shaded renders light a sphere from the upper left: its upper-left
    is brighter than its lower-right by a margin a fold would show; the headlight (the
    synthetic photos' and the evaluation's) lights it evenly round the view, as before."""
    import trimesh

    from avatar.render import get_renderer, look_from

    s = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    r = get_renderer()
    views = dict(size=(128, 128), view=look_from(np.zeros(3), 0), xmag=0.6, ymag=0.6,
                 flat=False)
    v, f = np.asarray(s.vertices, np.float32), np.asarray(s.faces)
    studio = r.render(v, f, lighting="studio", **views)[0][..., 0].astype(int)
    head = r.render(v, f, **views)[0][..., 0].astype(int)
    assert studio[32, 32] - studio[96, 96] > 50
    assert abs(head[32, 32] - head[96, 96]) < 10 and head[64, 64] > head[32, 32]
    with pytest.raises(ValueError, match="unknown lighting 'sun': choose one of headlight, "
                                         "studio"):
        r.render(v, f, lighting="sun", **views)

"""The body-network stage: octree against dense evaluation, surfaces, frames, transfer, ONNX."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from avatar.stages.bodynet import (SDF_RANGE_M, BodyField, CropFrame, Normaliser, OnnxBodyNetwork,
                            TorchBodyNetwork, crop_frame, crop_image, reconstruct_body,
                            transfer_skin_weights, transfer_surface_attributes)
from avatar.config import BodyNetConfig
from avatar.geometry.grid import dense_grid, grid_surface, is_clean, octree_grid
from avatar.geometry.mesh import mesh_checks


def _icosphere(radius=0.3, subdivisions=4, centre=(0, 0, 0)):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(s.vertices) + np.asarray(centre), np.asarray(s.faces, np.int64)


def _spheres_function(cells, lo, h):
    """Two spheres; the small one is thinner than a coarse cell (0.32), but holds a coarse
    grid point, so the coarse level sees it."""
    def value(idx):
        p = lo + idx * h
        a = 0.6 - np.linalg.norm(p - [0.0, 0.0, 0.0], axis=1)
        b = 0.15 - np.linalg.norm(p - [0.92, 0.28, -0.04], axis=1)  # on a coarse point
        return np.maximum(a, b).astype(np.float32)
    return value


def test_octree_matches_dense_grid_where_it_matters():
    cells, levels, h = (12, 10, 10), 3, 0.04
    lo = np.array([-1.0, -1.0, -1.0])
    fn = _spheres_function(cells, lo, h)
    oct_ = octree_grid(fn, cells, levels, band=1)
    dense = dense_grid(fn, tuple(c * 2 ** levels for c in cells))
    assert oct_.values.shape == dense.values.shape
    assert (np.sign(oct_.values) == np.sign(dense.values)).all()
    v1, f1 = grid_surface(oct_.values, lo, h)
    v2, f2 = grid_surface(dense.values, lo, h)
    # The same zero crossings: the same marching-cubes mesh, vertex for vertex.
    assert len(f1) == len(f2)
    np.testing.assert_allclose(np.sort(v1, axis=0), np.sort(v2, axis=0), atol=1e-6)
    assert oct_.queries < dense.queries / 4
    assert oct_.points == dense.points == int(np.prod([c * 8 + 1 for c in cells]))


def test_grid_surface_of_a_sphere_is_clean_and_the_right_size():
    n, h = 64, 2.0 / 64
    lo = np.full(3, -1.0)
    idx = np.stack(np.meshgrid(*[np.arange(n + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    values = (0.5 - np.linalg.norm(lo + idx * h, axis=1)).reshape((n + 1,) * 3)
    v, f = grid_surface(values, lo, h)
    checks = mesh_checks(v, f)
    assert checks["watertight"] and checks["components"] == 1
    assert checks["volume_m3"] == pytest.approx(4 / 3 * np.pi * 0.5 ** 3, rel=0.01)
    with pytest.raises(Exception, match="empty or fills"):
        grid_surface(-np.ones((4, 4, 4)), lo, h)


def test_normaliser_round_trip_and_pixel_alignment():
    frame = CropFrame(cx=300.0, cy=260.0, half=220.0, size=256)
    norm = Normaliser(scale=250.0, cam_cx=310.0, cam_cy=400.0, frame=frame, z_ref=0.1)
    p = np.random.default_rng(0).normal(0, 0.5, (100, 3))
    np.testing.assert_allclose(norm.to_world(norm.to_crop(p)), p, atol=1e-5)
    # The crop centre is the window centre in photo pixels.
    u, v = frame.cx, frame.cy
    world = np.array([[(u - 310.0) / 250.0, -(v - 400.0) / 250.0, 0.1]])
    np.testing.assert_allclose(norm.to_crop(world), [[0, 0, 0]], atol=1e-6)
    assert norm.metres_per_unit == pytest.approx(220.0 / 250.0)


def test_crop_image_puts_the_mask_in_the_middle():
    mask = np.zeros((400, 600), bool)
    mask[100:300, 350:450] = True
    frame = crop_frame(mask, size=128)
    crop = crop_image(mask.astype(np.uint8) * 255, frame)
    ys, xs = np.nonzero(crop > 127)
    assert abs(xs.mean() - 63.5) < 1.0 and abs(ys.mean() - 63.5) < 1.0
    # the long side fills 1 / margin of the crop
    assert (ys.max() - ys.min() + 1) == pytest.approx(128 / 1.12, abs=2)
    with pytest.raises(Exception, match="mask is empty"):
        crop_frame(np.zeros((10, 10), bool))


def test_body_field_of_a_sphere():
    v, f = _icosphere(0.3, subdivisions=5)
    field = BodyField(v, f, spacing=0.01)
    rng = np.random.default_rng(1)
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.uniform(0.1, 0.8, 500)
    sdf, normal = field.query(d * r[:, None])
    inner = r < 0.4  # inside the grid (10 cm margin): trilinear reads of the distance
    np.testing.assert_allclose(sdf[inner], r[inner] - 0.3, atol=4e-3)
    # beyond it: an upper bound (1-Lipschitz), already past the features' clip range
    assert (sdf[~inner] >= r[~inner] - 0.3 - 4e-3).all() and (sdf[~inner] > 0.09).all()
    near = inner & (r > 0.15)
    assert (np.einsum("ij,ij->i", normal[near], d[near]) > 0.99).all()


def test_body_field_is_inside_where_the_body_overlaps_itself():
    """An arm through the torso: two closed parts that overlap. Inside both (winding 2) and
    inside one are inside; the distance is the exact distance to the nearest surface."""
    import igl

    va, fa = _icosphere(0.2, subdivisions=4)
    vb, fb = _icosphere(0.2, subdivisions=4, centre=(0.15, 0.0, 0.0))
    v, f = np.concatenate((va, vb)), np.concatenate((fa, fb + len(va)))
    field = BodyField(v, f, spacing=0.01)
    points = np.array([[0.075, 0.0, 0.0], [-0.1, 0.0, 0.0], [0.25, 0.0, 0.0],
                       [0.075, 0.3, 0.0], [-0.3, 0.0, 0.0]])
    sdf, _ = field.query(points)
    assert (sdf[:3] < 0).all() and (sdf[3:] > 0).all()
    nodes = field.lo + field.spacing * np.argwhere(np.isfinite(field.sdf))
    exact = np.sqrt(igl.point_mesh_squared_distance(nodes, v, f)[0])
    np.testing.assert_allclose(np.abs(field.sdf[np.isfinite(field.sdf)]), exact, atol=1e-6)


def test_body_field_on_demand_reads_what_the_full_grid_holds():
    v, f = _icosphere(0.3, subdivisions=4)
    full = BodyField(v, f, spacing=0.02, eager=True)
    assert full.computed == 1.0
    part = BodyField(v, f, spacing=0.02)
    assert part.computed == 0.0
    rng = np.random.default_rng(2)
    # Queries only in a thin strip x in [0.05, 0.08], then beyond the grid (its sides).
    q = np.column_stack((rng.uniform(0.05, 0.08, 400), rng.uniform(-0.5, 0.5, 400),
                         rng.uniform(-0.5, 0.5, 400)))
    beyond = np.column_stack((np.full(50, 0.06), rng.uniform(0.45, 0.9, 50),
                              rng.uniform(-0.3, 0.3, 50)))
    for points in (q, beyond):
        for a, b in zip(full.query(points), part.query(points)):
            np.testing.assert_array_equal(a, b)
    assert 0.0 < part.computed < 0.6 and np.isnan(part.sdf).any()
    # A later query anywhere computes what it needs, and earlier answers stay as they were.
    anywhere = rng.uniform(-0.45, 0.45, (300, 3))
    for points in (anywhere, q):
        for a, b in zip(full.query(points), part.query(points)):
            np.testing.assert_array_equal(a, b)


class _OffsetBody:
    """An analytic 'network': inside where the body's signed distance is below ``offset``
    metres (logit 200 per metre)."""

    body_features, input_size = True, 128

    def __init__(self, offset: float = 0.02):
        self.offset = offset

    def encode(self, image):
        assert image.shape == (7, 128, 128) and np.isfinite(image).all()
        return np.zeros((1, 1, 1, 1), np.float32), np.zeros((1, 1, 1, 1), np.float32)

    def query(self, feats, points, body):
        return (-(body[:, 0] * SDF_RANGE_M - self.offset) * 200.0).astype(np.float32)


class _Cam:
    scale, cx, cy = 200.0, 200.0, 200.0


def _sphere_photo(mask_radius: float):
    """A body sphere of 0.4 m and a 400 px photo of a disc of ``mask_radius`` metres through
    :class:`_Cam`: (vertices, faces, mask (400, 400) bool, black rgb)."""
    v, f = _icosphere(0.4, subdivisions=4)
    yy, xx = np.mgrid[:400, :400]
    mask = (xx + 0.5 - 200) ** 2 + (yy + 0.5 - 200) ** 2 < (mask_radius * 200) ** 2
    return v, f, mask, np.zeros((400, 400, 3), np.uint8)


def test_reconstruct_body_of_an_analytic_network_gives_the_offset_surface():
    from avatar.eval.metrics import chamfer

    v, f, mask, rgb = _sphere_photo(0.42)
    config = BodyNetConfig(resolution=128, coarse=32, max_faces=8000)
    surf = reconstruct_body(_OffsetBody(), rgb, mask, _Cam(), v, f, config)
    assert is_clean(surf.vertices, surf.faces)
    assert mesh_checks(surf.vertices, surf.faces)["volume_m3"] == pytest.approx(
        4 / 3 * np.pi * 0.42 ** 3, rel=0.03)  # outward normals, the right size
    assert len(surf.faces) <= 1.2 * 8000
    radius = np.linalg.norm(surf.vertices, axis=1)
    assert abs(np.median(radius) - 0.42) < 0.005
    target_v, target_f = _icosphere(0.42, subdivisions=5)
    assert chamfer(surf.vertices, surf.faces, target_v, target_f) < 0.005
    dense = reconstruct_body(_OffsetBody(), rgb, mask, _Cam(), v, f,
                             BodyNetConfig(resolution=128, coarse=32, max_faces=8000, octree=False))
    assert surf.queries * 4 < dense.queries
    assert surf.grid_points == dense.grid_points


def test_smoothing_removes_a_thin_sheet_and_keeps_a_ball():
    from avatar.stages.bodynet import smooth_occupancy

    n, h = 64, 1.0 / 32
    idx = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1) * h - 1.0
    ball = 0.5 - np.linalg.norm(idx, axis=-1)
    values = np.clip(40.0 * ball, -8, 8).astype(np.float32)
    sheet = (np.abs(idx[..., 1] - 0.75) < 0.5 * h) & (np.abs(idx[..., 0]) < 0.4)
    values[sheet] = 2.0  # a fin one cell thick, weakly inside
    out = smooth_occupancy(values, 1.5)
    assert out.dtype == np.float32 and out.shape == values.shape
    assert not (out[sheet] > 0).any()  # the fin is gone
    inside = out > 0
    radius = np.linalg.norm(idx[inside], axis=-1).max()
    assert abs(radius - 0.5) < 2 * h  # the ball keeps its size
    far = (np.abs(ball) > 0.45) & (np.abs(idx[..., 1] - 0.75) > 0.3)  # far from both: as it was
    assert (np.sign(out[far]) == np.sign(values[far])).all()
    # A network unsure just inside its surface (logit +0.2) and sure outside (-3): the filter
    # alone shrinks the ball; keeping the volume does not.
    shy = np.where(ball > 0, np.minimum(0.2 + 40.0 * ball, 8), -3.0).astype(np.float32)
    r0 = (3 * (shy > 0).sum() * h ** 3 / (4 * np.pi)) ** (1 / 3)
    for keep, low, high in ((True, -0.2 * h, 0.2 * h), (False, -3 * h, -0.3 * h)):
        r = (3 * (smooth_occupancy(shy, 1.5, keep_volume=keep) > 0).sum() * h ** 3
             / (4 * np.pi)) ** (1 / 3)
        assert low < r - r0 < high, (keep, (r - r0) / h)
    # Along the vertical only, a fin one cell high goes while one cell wide (a thin edge of the
    # silhouette, thin across) stays.
    wall = (np.abs(idx[..., 0] - 0.75) < 0.5 * h) & (np.abs(idx[..., 1]) < 0.4)
    both = values.copy()
    both[wall] = 2.0
    rows = smooth_occupancy(both, 1.5, sideways=0.0)
    assert not (rows[sheet] > 0).any() and (rows[wall] > 0).mean() > 0.9
    same = smooth_occupancy(np.full((8, 8, 8), -8, np.float32), 1.5)
    np.testing.assert_array_equal(same, -8)  # nothing inside: nothing to filter


def test_the_body_prior_keeps_the_surface_near_the_body():
    v, f, mask, rgb = _sphere_photo(0.5)
    far = _OffsetBody(0.08)  # a network that puts the surface 8 cm out
    loose = reconstruct_body(far, rgb, mask, _Cam(), v, f,
                             BodyNetConfig(resolution=128, coarse=32, max_faces=8000,
                                           body_prior_per_m=0.0, smooth_cells=0.0))
    held = reconstruct_body(far, rgb, mask, _Cam(), v, f,
                            BodyNetConfig(resolution=128, coarse=32, max_faces=8000,
                                          body_prior_per_m=400.0, body_prior_free_m=0.03,
                                          smooth_cells=0.0))
    r_loose = np.median(np.linalg.norm(loose.vertices, axis=1))
    r_held = np.median(np.linalg.norm(held.vertices, axis=1))
    assert abs(r_loose - 0.48) < 0.01
    # logit 200 * (0.08 - d) - 400 * (d - 0.03) = 0 at d = (16 + 12) / 600 = 0.0467
    assert abs(r_held - 0.4467) < 0.006


def test_the_offsets_pull_draws_the_surface_to_the_dressed_body():
    """A network putting the surface 8 cm out (logit 200 per metre) over a body of 0.40 m
    dressed 2 cm thick: pulled at 200 per metre, 200 (0.08 - d) = 200 (d - 0.02) puts it at
    d = 5 cm; with the pull capped at 1 cm (2 logits), 200 (0.08 - d) = 2 at d = 7 cm."""
    v, f, mask, rgb = _sphere_photo(0.5)
    common = dict(resolution=128, coarse=32, max_faces=8000, body_prior_per_m=0.0,
                  smooth_cells=0.0, surface_smooth_iterations=0, offsets_pull_per_m=200.0)
    dressed = np.full(len(v), 0.02, np.float32)
    for within, want in ((0.1, 0.45), (0.01, 0.47)):
        surf = reconstruct_body(_OffsetBody(0.08), rgb, mask, _Cam(), v, f,
                                BodyNetConfig(offsets_pull_within_m=within, **common),
                                clothing_offsets=dressed)
        r = np.median(np.linalg.norm(surf.vertices, axis=1))
        assert abs(r - want) < 0.004, (within, r)
    free = reconstruct_body(_OffsetBody(0.08), rgb, mask, _Cam(), v, f, BodyNetConfig(**common))
    assert abs(np.median(np.linalg.norm(free.vertices, axis=1)) - 0.48) < 0.004  # no offsets


def test_skin_weight_transfer_on_the_body_itself(body_model):
    m = body_model
    phen = torch.full((1, 6), 0.5)
    v = m(phen, m.identity_pose()).vertices[0].numpy().astype(np.float64)
    j, w = transfer_skin_weights(v, m.faces, v, m.faces, m.skin_indices, m.skin_weights,
                                 m.num_bones, smooth_iterations=0)
    from avatar.body.rig import top_k_weights

    j0, w0 = top_k_weights(m.skin_indices, m.skin_weights, 4)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-5)
    # Each vertex is its own closest point: the same dominant joint almost everywhere.
    assert (j[:, 0] == j0[:, 0]).mean() > 0.98
    j2, w2 = transfer_skin_weights(v * 1.02, m.faces, v, m.faces, m.skin_indices,
                                   m.skin_weights, m.num_bones)
    assert np.isfinite(w2).all() and (w2 >= 0).all()
    np.testing.assert_allclose(w2.sum(axis=1), 1.0, atol=1e-5)
    uv, face_uv, part = transfer_surface_attributes(v, m.faces, v, m.faces, m.uv, m.face_uv,
                                                    m.vertex_bone[m.faces[:, 0]])
    assert uv.shape == (3 * len(m.faces), 2) and face_uv.shape == m.faces.shape
    assert (part == m.vertex_bone[m.faces[:, 0]]).mean() > 0.98
    # On the body itself the transferred UVs are the body's.
    assert np.median(np.abs(uv[face_uv] - m.uv[m.face_uv])) < 1e-6


def test_onnx_export_matches_torch(tmp_path):
    pytest.importorskip("onnx", reason="ONNX export needs the onnx package (the test extra)")
    from avatar.models.pifu import PifuConfig, PixelAlignedOccupancy, export_onnx

    torch.manual_seed(0)
    for body in (True, False):
        cfg = PifuConfig(input_size=64, body_features=body, widths=(8, 8, 16, 16),
                         half_channels=8, quarter_channels=8, mlp=(16, 16))
        net = PixelAlignedOccupancy(cfg).eval()
        export_onnx(net, tmp_path / "enc.onnx", tmp_path / "qry.onnx")
        onnx_net = OnnxBodyNetwork(tmp_path / "enc.onnx", tmp_path / "qry.onnx", cfg.to_dict(), 1)
        torch_net = TorchBodyNetwork(net)
        rng = np.random.default_rng(0)
        image = rng.random((cfg.image_channels, 64, 64)).astype(np.float32)
        points = rng.uniform(-1, 1, (3000, 3)).astype(np.float32)
        feats = rng.uniform(-1, 1, (3000, 4)).astype(np.float32) if body else None
        a, b = onnx_net.encode(image), torch_net.encode(image)
        np.testing.assert_allclose(a[0], b[0], atol=1e-4)
        np.testing.assert_allclose(onnx_net.query(a, points, feats, chunk=1000),
                                   torch_net.query(b, points, feats), atol=1e-4)


def test_shipped_network_matches_its_torch_weights():
    from avatar.stages.bodynet import load_body_network
    from avatar.registry import models_dir as _models_dir, registry
    from avatar.models.pifu import PifuConfig, PixelAlignedOccupancy

    for name in ("body_pifu", "body_pifu_nobody"):
        entry = registry()[name]
        ckpt = torch.load(_models_dir() / entry["files"]["torch"]["file"], map_location="cpu")
        net = PixelAlignedOccupancy(PifuConfig.from_dict(ckpt["config"]))
        net.load_state_dict(ckpt["state_dict"])
        onnx_net = load_body_network(name, 1)
        # The encoder is compared on a random input; the normal network has its own test.
        torch_net = TorchBodyNetwork(net, onnx_net.normals)
        assert onnx_net.body_features == (name == "body_pifu")
        assert (onnx_net.normals is not None) == (name == "body_pifu")
        rng = np.random.default_rng(1)
        c = net.config.image_channels
        image = rng.random((c, 256, 256)).astype(np.float32)
        points = rng.uniform(-1, 1, (5000, 3)).astype(np.float32)
        feats = rng.uniform(-1, 1, (5000, 4)).astype(np.float32) if onnx_net.body_features else None
        a, b = onnx_net.encode(image), torch_net.encode(image)
        la, lb = onnx_net.query(a, points, feats), torch_net.query(b, points, feats)
        # Occupancy within 1e-4; logits (up to ~100 in magnitude) to float32 precision.
        sig = lambda x: 1 / (1 + np.exp(-x.astype(np.float64)))  # noqa: E731
        assert np.abs(sig(la) - sig(lb)).max() < 1e-4
        np.testing.assert_allclose(la, lb, rtol=1e-5, atol=1e-4)


def test_damaged_or_missing_weights_are_refused(monkeypatch, tmp_path):
    import json

    import avatar.stages.bodynet as bodynet
    import avatar.registry
    from avatar.errors import DependencyError

    (tmp_path / "weights").mkdir()
    (tmp_path / "weights" / "e.onnx").write_bytes(b"not a network")
    entry = {"kind": "body", "config": {}, "files": {
        "encoder": {"file": "weights/e.onnx", "sha256": "0" * 64},
        "query": {"file": "weights/q.onnx", "sha256": "0" * 64}}}
    (tmp_path / "registry.json").write_text(json.dumps({"broken": entry}))
    monkeypatch.setattr(avatar.registry, "models_dir", lambda: tmp_path)
    bodynet.load_body_network.cache_clear()
    with pytest.raises(DependencyError, match="damaged"):
        bodynet.load_body_network("broken")
    with pytest.raises(DependencyError, match="no body network 'nope'"):
        bodynet.load_body_network("nope")
    assert bodynet.available_networks() == frozenset()  # q.onnx is missing
    bodynet.load_body_network.cache_clear()


def test_warming_the_shipped_networks_changes_no_output():
    from avatar.face.params import CROP_SIZE
    from avatar.face.regressor import load_face_regressor
    from avatar.stages.bodynet import load_body_network

    net = load_body_network("body_pifu", 2)
    rng = np.random.default_rng(4)
    channels = int(net.encoder.get_inputs()[0].shape[1])
    image = rng.random((channels, net.input_size, net.input_size), dtype=np.float32)
    points = rng.uniform(-1, 1, (3000, 3)).astype(np.float32)
    body = rng.uniform(-1, 1, (3000, 4)).astype(np.float32)
    before = net.query(net.encode(image), points, body)
    net.warm(chunk=4096)
    np.testing.assert_array_equal(net.query(net.encode(image), points, body), before)
    regressor = load_face_regressor()
    crop = rng.random((1, 3, CROP_SIZE, CROP_SIZE), dtype=np.float32)
    first = regressor.run(crop)
    regressor.warm()
    for a, b in zip(regressor.run(crop), first):
        np.testing.assert_array_equal(a, b)

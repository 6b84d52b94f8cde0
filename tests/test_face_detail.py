"""The face detail stage (avatar.face.detail) and its network (avatar.models.face_detail)."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

from avatar.errors import DependencyError
from avatar.face.detail import INPUT_CHANNELS
from avatar.face.params import FaceParams


@pytest.fixture(scope="module")
def domain():
    from avatar.face.detail import detail_domain

    return detail_domain()


@pytest.fixture(scope="module")
def head():
    from avatar.face.model import load_face_model

    fm = load_face_model()
    rng = np.random.default_rng(0)
    return fm.vertices(rng.normal(0, 0.5, (1, fm.num_identity)).astype(np.float32))[0]


def _params(size: int = 224, rotation=None) -> FaceParams:
    z = np.zeros
    return FaceParams(identity=z(1, np.float32), expression=z(52, np.float32),
                      jaw=z(3, np.float32), eyes=z((2, 3), np.float32),
                      rotation=np.eye(3, dtype=np.float32) if rotation is None else rotation,
                      scale=size / 0.25, translation=np.array([size / 2, size / 2 - 10.0],
                                                              np.float32),
                      light=z((9, 3), np.float32), albedo=z(3, np.float32))


def _small_net(seed: int = 0):
    from avatar.models.face_detail import DetailConfig, DetailUNet

    torch.manual_seed(seed)
    net = DetailUNet(DetailConfig(width=256, height=224, widths=(8, 8, 8, 8)))
    torch.nn.init.normal_(net.head.weight, std=0.5)  # non-zero output
    torch.nn.init.normal_(net.prior, std=0.3)
    return net.eval()


def test_domain_shapes_and_tables(domain):
    from avatar.face.model import load_face_model

    fm = load_face_model()
    assert (domain.width, domain.height) == (256, 224)
    assert domain.uv_channels.shape == (2, 224, 256)
    assert 0.0005 < domain.texel_uv < 0.005
    t0 = domain.table(0)
    np.testing.assert_array_equal(t0.faces, fm.faces[:domain.num_head_faces])
    t = domain.table(1)
    assert t.parent.shape == t.weight.shape == (t.operator.shape[0], 3)
    np.testing.assert_allclose(t.weight.sum(axis=1), 1.0, atol=1e-6)
    assert 0.5 < t.valid.mean() < 1.0 and t.vertex_in.sum() > 1000
    with pytest.raises(ValueError, match="levels"):
        domain.table(5)


def test_subdivision_barycentrics_match_subdivide(head):
    from avatar.geometry.subdivide import subdivision_barycentrics
    from avatar.face.model import load_face_model
    from avatar.geometry.subdivide import subdivide

    fm = load_face_model()
    f0 = fm.faces[:len(fm.body_face)]
    v0 = head[:fm.num_head_vertices].astype(np.float64)
    faces, op = subdivide(f0, len(v0), 2)
    root, bary = subdivision_barycentrics(len(f0), 2)
    corners = np.einsum("fkc,fcd->fkd", bary, v0[f0[root]])
    np.testing.assert_allclose(corners, (op @ v0)[faces], atol=1e-9)


def test_parent_weights_interpolate(domain, head):
    t = domain.table(2)
    v = head[:domain.num_head_vertices].astype(np.float64)
    np.testing.assert_allclose((t.weight[..., None] * v[t.parent]).sum(axis=1), t.operator @ v,
                               atol=1e-6)


def test_rasterize_sample_round_trip(domain):
    """A field linear in the texel coordinates survives rasterising and sampling back."""
    from avatar.face.detail import rasterize_vertex_values, sample_map

    t = domain.table(1)
    xy = np.nan_to_num(t.vertex_uv.astype(np.float64))
    values = 0.01 * xy[:, 0] - 0.02 * xy[:, 1] + 1.0
    m, valid = rasterize_vertex_values(values, 1, domain)
    assert m.shape == valid.shape == (224, 256)
    back = sample_map(m, 1, domain)
    # Vertices whose four neighbouring texels are all on the island.
    x0 = np.floor(xy[:, 0] - 0.5).astype(int)
    y0 = np.floor(xy[:, 1] - 0.5).astype(int)
    ok = t.vertex_in & (x0 >= 0) & (y0 >= 0) & (x0 < 255) & (y0 < 223)
    ok[ok] = (valid[y0[ok], x0[ok]] & valid[y0[ok] + 1, x0[ok]] & valid[y0[ok], x0[ok] + 1]
              & valid[y0[ok] + 1, x0[ok] + 1])
    assert ok.sum() > 1000
    err = np.abs(back[ok] - values[ok])
    assert np.median(err) < 1e-4 and np.quantile(err, 0.95) < 5e-3
    assert np.all(back[~t.vertex_in] == 0)
    with pytest.raises(ValueError, match="values must have shape"):
        rasterize_vertex_values(values[:-1], 1, domain)


def test_zero_map_leaves_surface_unchanged(domain, head):
    from avatar.face.detail import apply_map, detail_surface

    t = domain.table(2)
    sub = t.operator @ head[:domain.num_head_vertices].astype(np.float64)
    for face in (apply_map(head, np.zeros((224, 256)), 2, domain),
                 detail_surface(None, np.zeros((224, 224, 3), np.uint8), _params(), head)):
        np.testing.assert_allclose(face.vertices, sub, atol=1e-6)
        assert np.all(face.displacement == 0)
        np.testing.assert_array_equal(face.faces, t.faces)
    # A constant map moves the island's vertices by exactly that much along the normals.
    face = apply_map(head, np.full((224, 256), 0.5), 2, domain)
    moved = np.linalg.norm(face.vertices - sub, axis=1)
    np.testing.assert_allclose(moved[t.vertex_in], 0.0005, atol=1e-6)
    assert np.all(moved[~t.vertex_in] < 1e-7)


def test_unwrap_visibility(domain, head):
    from avatar.face.detail import network_input, unwrap

    rgb = np.full((224, 224, 3), (200, 100, 50), np.uint8)
    front = unwrap(rgb, _params(), head, domain)
    assert front.rgb.shape == (224, 256, 3) and front.visible.dtype == bool
    assert front.visible.sum() > 0.3 * front.valid.sum()
    np.testing.assert_array_equal(front.rgb[front.visible], [[200, 100, 50]] * front.visible.sum())
    assert np.all(front.rgb[~front.visible] == 0) and np.all(front.facing[~front.visible] == 0)
    turned = np.diag([-1.0, 1.0, -1.0]).astype(np.float32)  # the back of the head to the camera
    back = unwrap(rgb, _params(rotation=turned), head, domain)
    assert back.visible.sum() < 0.1 * front.visible.sum()
    x = network_input(front, domain)
    assert x.shape == (INPUT_CHANNELS, 224, 256) and x.dtype == np.float32 and np.isfinite(x).all()
    with pytest.raises(ValueError, match="rgb must be"):
        unwrap(rgb[..., 0], _params(), head, domain)
    with pytest.raises(ValueError, match="head_vertices"):
        unwrap(rgb, _params(), head[:100], domain)


def test_detail_surface_with_network(domain, head):
    from avatar.face.detail import TorchDetailNetwork, detail_surface

    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 255, (224, 224, 3), dtype=np.uint8)
    face = detail_surface(TorchDetailNetwork(_small_net()), rgb, _params(), head, levels=2)
    n = domain.table(2).operator.shape[0]
    assert face.vertices.shape == (n, 3) and face.vertices.dtype == np.float32
    assert face.displacement.shape == (n,) and face.normals.shape == (n, 3)
    assert face.faces.shape == (domain.num_head_faces * 16, 3)
    assert np.isfinite(face.vertices).all() and np.abs(face.displacement).max() <= 0.002
    assert np.abs(face.displacement).max() > 0
    np.testing.assert_allclose(face.vertices[:domain.num_head_vertices],
                               head[:domain.num_head_vertices]
                               + face.displacement[:domain.num_head_vertices, None]
                               * face.normals[:domain.num_head_vertices], atol=1e-6)


def test_onnx_matches_torch(tmp_path):
    from avatar.face.detail import OnnxDetailNetwork, TorchDetailNetwork
    from avatar.models.face_detail import export_onnx

    net = _small_net(2)
    path = tmp_path / "detail.onnx"
    export_onnx(net, path)
    x = np.random.default_rng(2).normal(0, 1, (INPUT_CHANNELS, 224, 256)).astype(np.float32)
    a = OnnxDetailNetwork(path, net.config.to_dict(), threads=1).predict(x)
    b = TorchDetailNetwork(net).predict(x)
    assert a.shape == b.shape == (224, 256)
    np.testing.assert_allclose(a, b, atol=1e-4)


def test_damaged_or_missing_weights_refused(tmp_path, monkeypatch):
    import avatar.face.detail as fd
    import avatar.registry

    (tmp_path / "weights").mkdir()
    f = tmp_path / "weights" / "x.onnx"
    f.write_bytes(b"not a network")
    good = hashlib.sha256(f.read_bytes()).hexdigest()
    entry = {"kind": "face_detail", "config": {},
             "files": {"onnx": {"file": "weights/x.onnx", "sha256": "0" * 64}}}
    monkeypatch.setattr(avatar.registry, "models_dir", lambda: tmp_path)
    monkeypatch.setattr(avatar.registry, "registry", lambda: {"x": entry, "missing": {
        "kind": "face_detail", "files": {"onnx": {"file": "weights/y.onnx", "sha256": good}}}})
    fd.load_detail_network.cache_clear()
    try:
        with pytest.raises(DependencyError, match="damaged"):
            fd.load_detail_network("x")
        with pytest.raises(DependencyError, match="missing"):
            fd.load_detail_network("missing")
        with pytest.raises(DependencyError, match="no face detail network"):
            fd.load_detail_network("nope")
        entry["files"]["onnx"]["sha256"] = good
        assert fd.checked_weight("x", "onnx")[0] == f
    finally:
        fd.load_detail_network.cache_clear()


def test_shipped_network_loads():
    from avatar.registry import registry
    from avatar.face.detail import load_detail_network

    if "face_detail" not in registry():
        pytest.skip("no face_detail network registered")
    net = load_detail_network()
    x = np.zeros((INPUT_CHANNELS, net.config["height"], net.config["width"]), np.float32)
    out = net.predict(x)
    assert out.shape == (net.config["height"], net.config["width"]) and np.isfinite(out).all()

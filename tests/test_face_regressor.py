"""Tests of the face regressor (models/face.py) and its runtime (avatar.face.regressor). Fast."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from avatar.face import regressor as faceregress
from avatar.errors import DependencyError
from avatar.face.params import CROP_SIZE, FaceCrop, crop_window, face_crop
from avatar.models.face import OUTPUTS, FaceRegressor, FaceRegressorConfig, export_onnx, rotation_6d


@pytest.fixture(scope="module")
def random_net():
    torch.manual_seed(0)
    net = FaceRegressor(FaceRegressorConfig())
    # Random weights that give non-trivial outputs (the head starts near zero).
    with torch.no_grad():
        net.head.weight.normal_(std=0.05)
    return net.eval()


def _image(seed: int, batch: int = 2) -> np.ndarray:
    return np.random.default_rng(seed).random((batch, 3, CROP_SIZE, CROP_SIZE), np.float32)


def _check_outputs(out: list, config: FaceRegressorConfig, batch: int) -> None:
    o = dict(zip(OUTPUTS, (np.asarray(x, np.float64) for x in out)))
    shapes = {"identity": (batch, config.identity), "expression": (batch, 52),
              "eyes": (batch, 2, 3), "rotation": (batch, 3, 3), "scale": (batch,),
              "translation": (batch, 2), "light": (batch, 9, 3), "albedo": (batch, 3)}
    for name, shape in shapes.items():
        assert o[name].shape == shape, name
        assert np.isfinite(o[name]).all(), name
    assert ((o["expression"] >= 0) & (o["expression"] <= 1)).all()
    assert ((o["albedo"] >= 0) & (o["albedo"] <= 1)).all()
    assert (np.abs(o["eyes"]) <= config.max_eye + 1e-6).all()
    assert (o["scale"] > 0).all()
    assert ((o["translation"] >= 0) & (o["translation"] <= config.input_size)).all()
    r = o["rotation"]
    np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), r.shape),
                               atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-5)


def test_outputs_have_their_shapes_and_ranges(random_net):
    out = faceregress.TorchFaceRegressor(random_net).run(_image(0, batch=3))
    _check_outputs(out, random_net.config, 3)


def test_output_names_agree_between_model_and_runtime():
    assert faceregress.OUTPUTS == OUTPUTS


def test_rotation_6d_is_a_rotation_and_keeps_rotations():
    raw = torch.randn(64, 6, dtype=torch.float64)
    r = rotation_6d(raw)
    eye = torch.eye(3, dtype=torch.float64).expand(64, 3, 3)
    assert torch.allclose(r @ r.transpose(1, 2), eye, atol=1e-10)
    assert torch.allclose(torch.linalg.det(r), torch.ones(64, dtype=torch.float64))
    # A rotation's first two columns map back to itself.
    assert torch.allclose(rotation_6d(torch.cat((r[:, :, 0], r[:, :, 1]), dim=1)), r,
                          atol=1e-10)


def test_config_round_trip():
    c = FaceRegressorConfig(identity=20, widths=(16, 32, 48, 64))
    assert FaceRegressorConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c


def test_export_matches_torch(random_net, tmp_path):
    path = tmp_path / "face.onnx"
    export_onnx(random_net, path)
    onnx_net = faceregress.OnnxFaceRegressor(path, random_net.config.to_dict(), threads=1)
    image = _image(1, batch=2)  # dynamic batch
    a = onnx_net.run(image)
    b = faceregress.TorchFaceRegressor(random_net).run(image)
    for name, x, y in zip(OUTPUTS, a, b):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-4, err_msg=name)


def test_shipped_regressor_matches_its_torch_weights_and_is_deterministic():
    onnx_net = faceregress.load_face_regressor(threads=1)
    torch_net = faceregress.load_torch_face_regressor()
    image = _image(2, batch=1)
    a, b = onnx_net.run(image), torch_net.run(image)
    _check_outputs(a, torch_net.net.config, 1)
    for name, x, y in zip(OUTPUTS, a, b):
        scale = max(1.0, float(np.abs(y).max()))
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-4 * scale, err_msg=name)
    again = faceregress.load_face_regressor(threads=1).run(image)  # cached session
    for x, y in zip(a, again):
        np.testing.assert_array_equal(x, y)
    from avatar.registry import models_dir as _models_dir, registry

    path = _models_dir() / registry()["face_regressor"]["files"]["onnx"]["file"]
    fresh = faceregress.OnnxFaceRegressor(path, onnx_net.config, threads=2)  # another session
    for x, y in zip(a, fresh.run(image)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-5)
    assert faceregress.available()


def test_predict_and_round_trip_through_crop_and_photo():
    rng = np.random.default_rng(3)
    photo = rng.integers(0, 255, (400, 300, 3), dtype=np.uint8)
    landmarks = rng.uniform((100, 150), (180, 260), (478, 2))
    crop = face_crop(photo, *crop_window(landmarks))
    params = faceregress.load_face_regressor(threads=1).predict(crop)
    assert params.is_finite() and params.identity.shape == (32,)
    assert np.array_equal(params.jaw, np.zeros(3))
    in_photo = crop.to_photo(params)
    back = crop.from_photo(in_photo)
    assert np.isclose(back.scale, params.scale, rtol=1e-6)
    np.testing.assert_allclose(back.translation, params.translation, atol=1e-3)
    # A head-frame point lands on the same photo pixel either way.
    p = rng.normal(0, 0.08, (20, 3))
    uv_crop = params.project(p)
    np.testing.assert_allclose(in_photo.project(p), (uv_crop - crop.offset) / crop.scale,
                               atol=1e-3)


def test_crop_input_is_validated():
    bad = FaceCrop(image=np.zeros((100, 100, 3), np.uint8), scale=1.0, offset=np.zeros(2),
                   inside=1.0)
    with pytest.raises(ValueError, match=r"must be \(224, 224, 3\) uint8"):
        faceregress.crop_tensor(bad)


def test_damaged_or_missing_weights_are_refused(monkeypatch, tmp_path):
    import avatar.registry

    (tmp_path / "weights").mkdir()
    (tmp_path / "weights" / "f.onnx").write_bytes(b"not a network")
    entry = {"kind": "face", "config": {}, "files": {
        "onnx": {"file": "weights/f.onnx", "sha256": "0" * 64},
        "torch": {"file": "weights/f.pt", "sha256": "0" * 64}}}
    missing = {"kind": "face", "config": {}, "files": {
        "onnx": {"file": "weights/gone.onnx", "sha256": "0" * 64}}}
    (tmp_path / "registry.json").write_text(json.dumps({"broken": entry, "missing": missing}))
    monkeypatch.setattr(avatar.registry, "models_dir", lambda: tmp_path)
    faceregress.load_face_regressor.cache_clear()
    try:
        with pytest.raises(DependencyError, match="damaged"):
            faceregress.load_face_regressor("broken")
        with pytest.raises(DependencyError, match="is missing"):
            faceregress.load_face_regressor("missing")
        with pytest.raises(DependencyError, match="no face regressor 'nope'"):
            faceregress.load_face_regressor("nope")
        with pytest.raises(DependencyError, match="is missing"):
            faceregress.load_torch_face_regressor("broken")
        # Installed: every registered file exists (the checksums are checked on loading).
        assert not faceregress.available("broken") and not faceregress.available("missing")
        (tmp_path / "weights" / "f.pt").write_bytes(b"")
        assert faceregress.available("broken")
    finally:
        faceregress.load_face_regressor.cache_clear()

"""The normal networks (models/normals.py) and the normal-map inputs of the body network."""

import numpy as np
import pytest
import torch

from avatar.models.normals import IN_CHANNELS, NormalNet, NormalNetConfig, unit
from avatar.stages.bodynet import (CropFrame, Normaliser, TorchBodyNetwork, TorchNormalNetwork,
                                   body_normal_image, network_image, repeat2)


def _sphere(n: int = 24):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    return np.asarray(m.vertices), np.asarray(m.faces)


def _norm(size: int = 64) -> Normaliser:
    # Camera: 100 px per metre centred on the crop's centre; the crop covers 1 m.
    return Normaliser(100.0, 50.0, 50.0, CropFrame(50.0, 50.0, 50.0, size), 0.0)


def test_front_and_back_normal_maps_of_a_sphere():
    v, f = _sphere()
    norm = _norm()
    front, back = (body_normal_image(v, f, norm, side) for side in ("front", "back"))
    covered = np.abs(front).sum(-1) > 0
    assert covered.sum() > 0.5 * np.pi * (0.3 * 64) ** 2
    np.testing.assert_array_equal(covered, np.abs(back).sum(-1) > 0)
    # The front faces the camera (+Z), the back away from it; x and y agree, z is mirrored.
    assert (front[covered, 2] > 0).mean() > 0.99 and (back[covered, 2] < 0).mean() > 0.99
    np.testing.assert_allclose(front[covered, :2], back[covered, :2], atol=0.08)
    with pytest.raises(ValueError, match="side must be 'front' or 'back'"):
        body_normal_image(v, f, norm, "left")


def test_normal_net_is_a_masked_unit_residual_over_the_body():
    torch.manual_seed(0)
    net = NormalNet(NormalNetConfig(input_size=64, widths=(8, 8, 8, 8))).eval()
    with torch.no_grad():
        for p in net.out.parameters():
            p.zero_()
    image = torch.zeros(1, IN_CHANNELS, 64, 64)
    image[:, 3, 16:48, 16:48] = 1.0  # the mask
    image[:, 6, :, :] = 1.0  # the body's front normal: +Z everywhere
    image[:, 9, :, :] = -1.0  # its back: -Z
    with torch.no_grad():
        out = net(image)
    assert out.shape == (1, 6, 32, 32)
    # With a zero residual the prediction is the body's normals, inside the mask only.
    np.testing.assert_allclose(out[0, 2, 8:24, 8:24], 1.0, atol=1e-5)
    np.testing.assert_allclose(out[0, 5, 8:24, 8:24], -1.0, atol=1e-5)
    assert float(out[0, :, :8].abs().max()) == 0.0
    x = torch.randn(2, 6, 5, 5)
    np.testing.assert_allclose(unit(x).reshape(2, 2, 3, 5, 5).norm(dim=2), 1.0, atol=1e-4)


def test_normal_net_onnx_matches_torch(tmp_path):
    pytest.importorskip("onnx", reason="ONNX export needs the onnx package (the test extra)")
    from avatar.models.normals import export_onnx
    from avatar.stages.bodynet import OnnxNormalNetwork

    torch.manual_seed(0)
    net = NormalNet(NormalNetConfig(input_size=64, widths=(8, 8, 16, 16))).eval()
    export_onnx(net, tmp_path / "n.onnx")
    image = np.random.default_rng(0).random((IN_CHANNELS, 64, 64)).astype(np.float32)
    a = OnnxNormalNetwork(tmp_path / "n.onnx", 1).predict(image)
    b = TorchNormalNetwork(net).predict(image)
    assert a.shape == (6, 32, 32)
    np.testing.assert_allclose(a, b, atol=1e-4)


def test_network_image_with_normal_maps():
    from avatar.models.pifu import PifuConfig, PixelAlignedOccupancy

    v, f = _sphere()
    norm = _norm()
    rgb = np.full((100, 100, 3), 128, np.uint8)
    mask = np.zeros((100, 100), bool)
    mask[20:80, 20:80] = True
    normals = TorchNormalNetwork(NormalNet(NormalNetConfig(input_size=64, widths=(8, 8, 8, 8))))
    plain = network_image(rgb, mask, norm, v, f)
    image = network_image(rgb, mask, norm, v, f, normals)
    assert plain.shape == (7, 64, 64) and image.shape == (16, 64, 64)
    np.testing.assert_array_equal(image[:7], plain)
    np.testing.assert_allclose(image[7:10], body_normal_image(v, f, norm, "back").transpose(2, 0, 1))
    # The predicted maps come at half resolution, each pixel repeated 2x2.
    np.testing.assert_array_equal(image[10:, ::2, ::2], image[10:, 1::2, 1::2])
    assert repeat2(np.arange(4).reshape(2, 2)).tolist() == [[0, 0, 1, 1]] * 2 + [[2, 2, 3, 3]] * 2
    with pytest.raises(ValueError, match="the normal maps need the fitted body"):
        network_image(rgb, mask, norm, None, None, normals)
    cfg = PifuConfig(input_size=64, widths=(8, 8, 16, 16), half_channels=8, quarter_channels=8,
                     mlp=(16,), normal_maps="body_normals")
    assert cfg.image_channels == 16
    net = PixelAlignedOccupancy(cfg)
    with pytest.raises(ValueError, match="pass the normal network exactly when"):
        TorchBodyNetwork(net)
    with pytest.raises(ValueError, match="normal_maps needs body_features"):
        PifuConfig(body_features=False, normal_maps="body_normals")
    feats = TorchBodyNetwork(net, normals).encode(image)
    assert feats[0].shape == (1, 8, 32, 32)


def test_normal_maps_render():
    from avatar.stages.verify import normal_maps_render

    maps = np.zeros((6, 4, 5), np.float32)
    maps[2] = 1.0  # front: +Z
    maps[5] = -1.0  # back: -Z
    img = normal_maps_render(maps, scale=2)
    assert img.shape == (8, 20, 3) and img.dtype == np.uint8
    assert img[0, 0].tolist() == [128, 128, 255] and img[0, 10].tolist() == [128, 128, 0]
    with pytest.raises(ValueError, match=r"normal maps of shape \(6, h, w\) expected"):
        normal_maps_render(maps[:3])


def test_shipped_normal_network_matches_its_torch_weights():
    from avatar.models.normals import NormalNet, NormalNetConfig
    from avatar.registry import models_dir, registry
    from avatar.stages.bodynet import load_normal_network

    entry = registry()["body_normals"]
    assert entry["kind"] == "normals"
    ckpt = torch.load(models_dir() / entry["files"]["torch"]["file"], map_location="cpu")
    net = NormalNet(NormalNetConfig.from_dict(ckpt["config"]))
    net.load_state_dict(ckpt["state_dict"])
    rng = np.random.default_rng(2)
    image = rng.random((IN_CHANNELS, 256, 256)).astype(np.float32)
    image[3] = (image[3] > 0.3).astype(np.float32)
    a = load_normal_network("body_normals", 1).predict(image)
    b = TorchNormalNetwork(net).predict(image)
    np.testing.assert_allclose(a, b, atol=1e-4)
    # Unit normals inside the mask, zero outside.
    length = np.linalg.norm(a.reshape(2, 3, 128, 128), axis=1)
    assert np.all((np.abs(length - 1) < 1e-3) | (length == 0))

"""The normal networks: the clothed person's front and back normal maps from the photo.

PIFuHD decides depth from normal maps: what the front of a garment does is in the photo's
shading, what its back does is a prediction. This is one image-to-image network for both maps.
Its input is the body network's crop (RGB, person mask, the fitted body's front normal map) and
the fitted body's **back** normal map; it predicts, per pixel at half the crop's resolution, the
clothed person's normal on the surface nearest the camera (front) and farthest from it (back),
as a residual over the fitted body's normals, so that it learns what clothing and hair add.

Frames and shapes:

* ``image`` (B, 10, S, S) float32: RGB and mask in [0, 1], the body's front and back world
  normals in [-1, 1] (zero where the body does not cover the pixel), in the crop of
  :mod:`avatar.stages.bodynet` (x right, y down; world normals, +Y up, +Z towards the camera).
* output (B, 6, S/2, S/2) float32: front (channels 0-2) and back (3-5) unit world normals,
  zero outside the person mask.

The network is exported to ONNX (``export_onnx``) and run through onnxruntime at build time.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F

from avatar.models.pifu import conv_block

#: Input channels: RGB, mask, body front normals, body back normals.
IN_CHANNELS = 10
#: Output channels: front normals, back normals.
OUT_CHANNELS = 6


@dataclass(frozen=True)
class NormalNetConfig:
    """Architecture of :class:`NormalNet`.

    Attributes:
        input_size: crop side in pixels (S); the maps come out at S/2.
        widths: encoder channels at 1/2, 1/4, 1/8 and 1/16 of the crop.
    """

    input_size: int = 256
    widths: tuple = (24, 32, 48, 64)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "NormalNetConfig":
        d = dict(d)
        if "widths" in d:
            d["widths"] = tuple(d["widths"])
        return cls(**d)


def unit(x: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """(B, 3k, H, W) -> each triple of channels scaled to unit length."""
    b, c, h, w = x.shape
    v = x.reshape(b, c // 3, 3, h, w)
    v = v * torch.rsqrt((v * v).sum(dim=2, keepdim=True) + eps)
    return v.reshape(b, c, h, w)


class NormalNet(nn.Module):
    """A U-Net from the crop to the front and back normal maps (see the module docstring)."""

    def __init__(self, config: NormalNetConfig = NormalNetConfig()):
        super().__init__()
        self.config = config
        w1, w2, w3, w4 = config.widths
        self.down1 = conv_block(IN_CHANNELS, w1, 2)  # 1/2
        self.down2 = conv_block(w1, w2, 2)  # 1/4
        self.down3 = conv_block(w2, w3, 2)  # 1/8
        self.down4 = conv_block(w3, w4, 2)  # 1/16
        self.up3 = conv_block(w4 + w3, w3, 1)
        self.up2 = conv_block(w3 + w2, w2, 1)
        self.up1 = conv_block(w2 + w1, w1, 1)
        self.out = nn.Conv2d(w1, OUT_CHANNELS, 3, padding=1)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        d1 = self.down1(image)
        d2 = self.down2(d1)
        d3 = self.down3(d2)
        d4 = self.down4(d3)
        u3 = self.up3(torch.cat((F.interpolate(d4, scale_factor=2.0, mode="nearest"), d3), 1))
        u2 = self.up2(torch.cat((F.interpolate(u3, scale_factor=2.0, mode="nearest"), d2), 1))
        u1 = self.up1(torch.cat((F.interpolate(u2, scale_factor=2.0, mode="nearest"), d1), 1))
        half = F.avg_pool2d(image, 2)
        body = torch.cat((half[:, 4:7], half[:, 7:10]), 1)
        mask = (half[:, 3:4] > 0.5).to(image.dtype)
        return unit(body + self.out(u1)) * mask


class _Export(nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, image):
        return self.net(image)


def export_onnx(net: NormalNet, path, opset: int = 17) -> None:
    """Write the network as one ONNX graph (batch 1; needs the ``onnx`` package of the
    ``train`` extra; inference needs only onnxruntime)."""
    import warnings

    s = net.config.input_size
    image = torch.zeros(1, IN_CHANNELS, s, s)
    net = net.eval()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        torch.onnx.export(_Export(net), (image,), str(path), dynamo=False,
                          input_names=["image"], output_names=["normals"],
                          opset_version=opset)

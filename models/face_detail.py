"""The face detail network: a small U-Net from the unwrapped photo to a UV displacement map.

``forward(image (B, 8, H, W) float32) -> displacement (B, 1, H, W) float32 mm`` along the coarse
surface's outward normal, bounded to ``±max_mm`` by a tanh. The input channels and the map's
UV domain are :mod:`avatar.face.detail`'s (:func:`avatar.face.detail.network_input`).

``displacement = max_mm * tanh(unet(image) + prior)``: a U-Net (the photo-conditioned part) plus
a learned per-texel ``prior`` (1, 1, H, W) (where wrinkles tend to be, in the map: under an L1
loss it learns the texels' median). The convolutions train on crops of the map
(``forward(crop, y0, x0)`` takes the crop's place in the prior); at run time the whole map.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F


@dataclass(frozen=True)
class DetailConfig:
    """Architecture of :class:`DetailUNet`.

    Attributes:
        width, height: the UV map's size (texels) it runs on (the registry's preprocessing).
        in_channels: input channels (8, :data:`avatar.face.detail.INPUT_CHANNELS`).
        widths: channels at full, 1/2, 1/4 and 1/8 resolution.
        max_mm: the output bound, mm.
    """

    width: int = 256
    height: int = 224
    in_channels: int = 8
    widths: tuple = (16, 32, 48, 64)
    max_mm: float = 2.0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["widths"] = list(self.widths)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> DetailConfig:
        d = dict(d)
        d["widths"] = tuple(d["widths"])
        return cls(**d)


def _block(cin: int, cout: int) -> nn.Sequential:
    groups = 4 if cout % 4 == 0 else 1
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1), nn.GroupNorm(groups, cout), nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1), nn.GroupNorm(groups, cout), nn.ReLU(inplace=True))


class DetailUNet(nn.Module):
    """U-Net: encoder blocks with max-pooling, decoder with bilinear upsampling and skips."""

    def __init__(self, config: DetailConfig = DetailConfig()):
        super().__init__()
        self.config = config
        w = list(config.widths)
        self.down = nn.ModuleList()
        cin = config.in_channels
        for c in w:
            self.down.append(_block(cin, c))
            cin = c
        self.up = nn.ModuleList(_block(w[i + 1] + w[i], w[i]) for i in reversed(range(len(w) - 1)))
        self.head = nn.Conv2d(w[0], 1, 1)
        nn.init.normal_(self.head.weight, std=1e-3)  # starts near the zero map
        nn.init.zeros_(self.head.bias)
        self.prior = nn.Parameter(torch.zeros(1, 1, config.height, config.width))

    def forward(self, image: torch.Tensor, y0: int = 0, x0: int = 0) -> torch.Tensor:
        """(B, C, h, w) the map or a crop of it at row ``y0``, column ``x0`` -> (B, 1, h, w)
        displacement, mm."""
        h, w = int(image.shape[-2]), int(image.shape[-1])
        prior = self.prior[..., y0:y0 + h, x0:x0 + w]
        return self.config.max_mm * torch.tanh(self.logits(image) + prior)

    def logits(self, image: torch.Tensor) -> torch.Tensor:
        """(B, C, h, w) -> (B, 1, h, w) the U-Net's part of the pre-tanh output."""
        if image.ndim != 4 or image.shape[1] != self.config.in_channels:
            raise ValueError(f"image must be (B, {self.config.in_channels}, H, W), got "
                             f"{tuple(image.shape)}")
        skips = []
        x = image
        for i, block in enumerate(self.down):
            if i:
                x = F.max_pool2d(x, 2)
            x = block(x)
            skips.append(x)
        for block, skip in zip(self.up, reversed(skips[:-1])):
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = block(torch.cat((x, skip), dim=1))
        return self.head(x)


class _WholeMap(nn.Module):
    """The network on the whole map (the prior unsliced), for export."""

    def __init__(self, net: DetailUNet):
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.net.config.max_mm * torch.tanh(self.net.logits(image) + self.net.prior)


def export_onnx(net: DetailUNet, path) -> None:
    """Write the network as ONNX (input ``image`` (1, C, H, W) with H, W the config's map size,
    output ``displacement`` (1, 1, H, W) mm)."""
    cfg = net.config
    dummy = torch.zeros(1, cfg.in_channels, cfg.height, cfg.width)
    net.eval()
    with torch.no_grad():
        torch.onnx.export(_WholeMap(net).eval(), (dummy,), str(path), input_names=["image"],
                          output_names=["displacement"], opset_version=17, dynamo=False)

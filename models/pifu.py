"""The body network: a PIFu-style pixel-aligned implicit function, conditioned on the fitted body.

An image encoder turns a square crop of the photo (RGB, person mask and, ICON-style, the normal
map of the fitted body) into two feature maps (1/2 and 1/4 of the crop's resolution). A query
point is given in the crop's normalised frame (``x, y`` in [-1, 1] as ``grid_sample`` reads them,
``z`` in the same units, towards the camera positive); the features at its pixel are sampled
bilinearly from both maps and, with its depth and its **body-relative features** (signed
distance to the fitted body and the body's outward normal there), fed to an MLP that gives the
occupancy logit (> 0: inside the clothed person).

The API is stateless, so the same two functions run through torch (training, parity tests) or
onnxruntime (``avatar build``):

* ``encode(image (B, C, S, S) float32) -> (f_half (B, C1, S/2, S/2), f_quarter (B, C2, S/4, S/4))``
* ``query(f_half, f_quarter, points (B, N, 3), body (B, N, 4)) -> logits (B, N)``

See :mod:`avatar.stages.bodynet` for how crops, points and body features are made.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F


@dataclass(frozen=True)
class PifuConfig:
    """Architecture of :class:`PixelAlignedOccupancy`.

    Attributes:
        input_size: crop side in pixels (S).
        body_features: condition on the fitted body (its normal map as 3 input channels and
            the 4 body-relative point features); False gives the plain pixel-aligned baseline.
        widths: encoder channels at 1/2, 1/4, 1/8 and 1/16 of the crop.
        half_channels, quarter_channels: channels of the two sampled feature maps.
        mlp: hidden widths of the occupancy MLP.
        normal_maps: name of the normal network (:mod:`avatar.models.normals`) whose
            predicted front and back normal maps the encoder reads, with the fitted body's back
            normal map (9 more input channels: body back, front, back; the predicted maps
            repeated 2x2 to the crop's resolution); "" for none. Needs ``body_features``.
    """

    input_size: int = 256
    body_features: bool = True
    widths: tuple = (32, 48, 64, 96)
    half_channels: int = 24
    quarter_channels: int = 48
    mlp: tuple = (128, 96, 64)
    normal_maps: str = ""

    def __post_init__(self):
        if self.normal_maps and not self.body_features:
            raise ValueError("normal_maps needs body_features: the normal network reads the "
                             "fitted body's normal maps")

    @property
    def image_channels(self) -> int:
        """RGB + mask (+ body normal map (+ body back, predicted front and back normals))."""
        return (7 + (9 if self.normal_maps else 0)) if self.body_features else 4

    @property
    def body_channels(self) -> int:
        """Per-point body features: signed distance and normal (0 without the body)."""
        return 4 if self.body_features else 0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PifuConfig":
        d = dict(d)
        for key in ("widths", "mlp"):
            if key in d:
                d[key] = tuple(d[key])
        return cls(**d)


def conv_block(cin: int, cout: int, stride: int) -> nn.Sequential:
    """Two 3x3 convolutions (the first with ``stride``), each with group norm and ReLU."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        nn.GroupNorm(8, cout), nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1, bias=False),
        nn.GroupNorm(8, cout), nn.ReLU(inplace=True))


class Encoder(nn.Module):
    """A small U-Net: four stride-2 stages down to 1/16, decoded back to 1/4 and 1/2."""

    def __init__(self, config: PifuConfig):
        super().__init__()
        w1, w2, w3, w4 = config.widths
        self.down1 = conv_block(config.image_channels, w1, 2)  # 1/2
        self.down2 = conv_block(w1, w2, 2)  # 1/4
        self.down3 = conv_block(w2, w3, 2)  # 1/8
        self.down4 = conv_block(w3, w4, 2)  # 1/16
        self.up3 = conv_block(w4 + w3, w3, 1)
        self.up2 = conv_block(w3 + w2, config.quarter_channels, 1)
        self.up1 = nn.Sequential(nn.Conv2d(config.quarter_channels + w1, config.half_channels, 3,
                                           padding=1), nn.ReLU(inplace=True))

    def forward(self, image: torch.Tensor):
        d1 = self.down1(image)
        d2 = self.down2(d1)
        d3 = self.down3(d2)
        d4 = self.down4(d3)
        u3 = self.up3(torch.cat((F.interpolate(d4, scale_factor=2.0, mode="nearest"), d3), 1))
        u2 = self.up2(torch.cat((F.interpolate(u3, scale_factor=2.0, mode="nearest"), d2), 1))
        u1 = self.up1(torch.cat((F.interpolate(u2, scale_factor=2.0, mode="nearest"), d1), 1))
        return u1, u2


class QueryHead(nn.Module):
    """Pixel-aligned features + depth + body features -> occupancy logit."""

    def __init__(self, config: PifuConfig):
        super().__init__()
        self.body_channels = config.body_channels
        dims = [config.half_channels + config.quarter_channels + 1 + config.body_channels,
                *config.mlp]
        layers = []
        for a, b in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(a, b), nn.LeakyReLU(0.1, inplace=True)]
        layers.append(nn.Linear(dims[-1], 1))
        self.mlp = nn.Sequential(*layers)

    def forward(self, f_half, f_quarter, points, body):
        grid = points[:, :, None, :2]  # (B, N, 1, 2)
        a = F.grid_sample(f_half, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        b = F.grid_sample(f_quarter, grid, mode="bilinear", padding_mode="zeros",
                          align_corners=False)
        feats = [a[..., 0].transpose(1, 2), b[..., 0].transpose(1, 2), points[:, :, 2:3]]
        if self.body_channels:
            feats.append(body)
        return self.mlp(torch.cat(feats, dim=2))[..., 0]


class PixelAlignedOccupancy(nn.Module):
    """The body network (see the module docstring for shapes and frames)."""

    def __init__(self, config: PifuConfig = PifuConfig()):
        super().__init__()
        self.config = config
        self.encoder = Encoder(config)
        self.head = QueryHead(config)

    def encode(self, image: torch.Tensor):
        """(B, C, S, S) float32 in [0, 1] (normal channels in [-1, 1]) -> the two feature maps."""
        return self.encoder(image)

    def query(self, f_half, f_quarter, points, body):
        """Occupancy logits (B, N) of crop-normalised points (B, N, 3) with body features
        (B, N, 4) (ignored, and may be (B, N, 0), without body features)."""
        return self.head(f_half, f_quarter, points, body)

    def forward(self, image, points, body):
        f_half, f_quarter = self.encode(image)
        return self.query(f_half, f_quarter, points, body)


class _EncoderExport(nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, image):
        return self.net.encode(image)


class _QueryExport(nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, f_half, f_quarter, points, body):
        return self.net.query(f_half, f_quarter, points, body)


def export_onnx(net: PixelAlignedOccupancy, encoder_path, query_path, opset: int = 17) -> None:
    """Write the encoder and the query head as two ONNX files (needs the ``onnx`` package,
    installed with the ``train`` extra; inference needs only onnxruntime).

    The query head takes any number of points N (dynamic axis); batch size 1.
    """
    import warnings

    cfg = net.config
    s = cfg.input_size
    image = torch.zeros(1, cfg.image_channels, s, s)
    net = net.eval()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        f_half, f_quarter = net.encode(image)
        torch.onnx.export(_EncoderExport(net), (image,), str(encoder_path), dynamo=False,
                          input_names=["image"], output_names=["f_half", "f_quarter"],
                          opset_version=opset)
        points = torch.zeros(1, 1000, 3)
        body = torch.zeros(1, 1000, max(cfg.body_channels, 1))
        torch.onnx.export(_QueryExport(net), (f_half, f_quarter, points, body), str(query_path),
                          dynamo=False, input_names=["f_half", "f_quarter", "points", "body"],
                          output_names=["logits"], opset_version=opset,
                          dynamic_axes={"points": {1: "n"}, "body": {1: "n"}, "logits": {1: "n"}})

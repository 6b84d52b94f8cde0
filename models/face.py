"""The face regressor: a small ResNet on a 224 x 224 face crop -> the face's parameters (DECA-style).

One image encoder (a stride-2 stem, four stages of basic residual blocks, global average pool)
and one linear head whose output vector is split into the fields of
:class:`avatar.face.params.FaceParams`, each through a bounded or constructive map:

* identity: (B, Ki) the first Ki of :class:`avatar.face.model.FaceModel`'s coefficients
  (~N(0, 1)), linear;
* expression: (B, 52) facial-action weights in [0, 1] (sigmoid);
* eyes: (B, 2, 3) rotation vectors, radians, head-frame axes, ``max_eye`` * tanh;
* rotation: (B, 3, 3) head frame -> view frame, from the 6D representation (Zhou et al. 2019:
  Gram-Schmidt of two 3-vectors, the columns of the matrix);
* scale: (B,) crop pixels per metre, ``input_size / 0.25 m * exp(raw)``;
* translation: (B, 2) crop pixels (u, v) of the head frame's origin,
  ``input_size / 2 * (1 + tanh(raw))``;
* light: (B, 9, 3) SH lighting (:func:`avatar.face.params.sh_basis` order), linear;
* albedo: (B, 3) linear RGB in [0, 1] (sigmoid).

The jaw is not predicted (the default rig has no jaw bone; ``jawOpen`` is an expression action).

Input: (B, 3, S, S) float32 RGB in [0, 1] (S = ``input_size``), the crop of
:func:`avatar.face.params.face_crop`. All parameters refer to the crop's pixels; see
:mod:`avatar.face.regressor` for the runtime.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch import nn
from torch.nn import functional as F

#: Names and order of :meth:`FaceRegressor.forward`'s outputs (also the ONNX output names).
OUTPUTS = ("identity", "expression", "eyes", "rotation", "scale", "translation", "light",
           "albedo")
#: Metres across the crop at ``exp(raw) = 1``: sets the scale's prior.
CROP_METRES = 0.25


@dataclass(frozen=True)
class FaceRegressorConfig:
    """Architecture of :class:`FaceRegressor`.

    Attributes:
        input_size: crop side, pixels (S).
        stem: channels of the stride-2 stem convolution (at S/2).
        widths: channels of the four stages (at S/4, S/8, S/16, S/32).
        blocks: basic blocks per stage.
        identity: Ki, identity coefficients predicted (the first of the face model's).
        expression: Ke, facial actions (52).
        max_eye: radians, the bound of each eye rotation vector's components.
    """

    input_size: int = 224
    stem: int = 24
    widths: tuple = (32, 64, 96, 128)
    blocks: tuple = (1, 1, 2, 1)
    identity: int = 32
    expression: int = 52
    max_eye: float = 0.6
    outputs: tuple = field(default=OUTPUTS, init=False)

    @property
    def sizes(self) -> dict:
        """Output name -> number of raw numbers in the head's vector."""
        return {"identity": self.identity, "expression": self.expression, "eyes": 6,
                "rotation": 6, "scale": 1, "translation": 2, "light": 27, "albedo": 3}

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("outputs")
        d["widths"], d["blocks"] = list(self.widths), list(self.blocks)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> FaceRegressorConfig:
        d = {k: v for k, v in d.items() if k != "outputs"}
        for k in ("widths", "blocks"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


class _Block(nn.Module):
    """A basic residual block (two 3 x 3 convolutions, batch norm, ReLU; 1 x 1 projection when
    the shape changes)."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.skip = None
        if stride != 1 or cin != cout:
            self.skip = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False),
                                      nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.skip is None else self.skip(x)))


def rotation_6d(raw: torch.Tensor) -> torch.Tensor:
    """(B, 6) -> (B, 3, 3) rotation matrices: Gram-Schmidt of the two 3-vectors, which become
    the first two columns (the third is their cross product). Continuous, ONNX-exportable."""
    a1, a2 = raw[:, :3], raw[:, 3:]
    b1 = F.normalize(a1, dim=1, eps=1e-6)
    b2 = F.normalize(a2 - (b1 * a2).sum(dim=1, keepdim=True) * b1, dim=1, eps=1e-6)
    b3 = torch.stack((b1[:, 1] * b2[:, 2] - b1[:, 2] * b2[:, 1],
                      b1[:, 2] * b2[:, 0] - b1[:, 0] * b2[:, 2],
                      b1[:, 0] * b2[:, 1] - b1[:, 1] * b2[:, 0]), dim=1)
    return torch.stack((b1, b2, b3), dim=2)


class FaceRegressor(nn.Module):
    """Face crop -> face parameters (see the module docstring for the outputs' maps)."""

    def __init__(self, config: FaceRegressorConfig = FaceRegressorConfig()) -> None:
        super().__init__()
        self.config = config
        c = config
        self.stem = nn.Sequential(nn.Conv2d(3, c.stem, 3, 2, 1, bias=False),
                                  nn.BatchNorm2d(c.stem), nn.ReLU(inplace=True))
        stages = []
        cin = c.stem
        for width, n in zip(c.widths, c.blocks):
            blocks = [_Block(cin, width, 2)] + [_Block(width, width, 1) for _ in range(n - 1)]
            stages.append(nn.Sequential(*blocks))
            cin = width
        self.stages = nn.Sequential(*stages)
        self.head = nn.Linear(cin, sum(c.sizes.values()))
        nn.init.normal_(self.head.weight, std=1e-3)
        bias = torch.zeros(self.head.out_features)
        off = self._offsets()
        bias[off["rotation"]] = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
        bias[off["expression"]] = -3.0  # most actions are off
        with torch.no_grad():
            self.head.bias.copy_(bias)

    def _offsets(self) -> dict:
        out, start = {}, 0
        for name, n in self.config.sizes.items():
            out[name] = slice(start, start + n)
            start += n
        return out

    def encode(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) in [0, 1] -> (B, C) pooled features."""
        x = self.stages(self.stem(image - 0.5))
        return x.mean(dim=(2, 3))

    def forward(self, image: torch.Tensor) -> tuple:
        """(B, 3, S, S) float32 RGB in [0, 1] -> the :data:`OUTPUTS` tensors (identity (B, Ki),
        expression (B, Ke), eyes (B, 2, 3), rotation (B, 3, 3), scale (B,), translation (B, 2),
        light (B, 9, 3), albedo (B, 3)), crop pixels and metres as the module docstring says."""
        raw = self.head(self.encode(image))
        o = self._offsets()
        c = self.config
        b = raw.shape[0]
        half = c.input_size / 2.0
        return (raw[:, o["identity"]],
                torch.sigmoid(raw[:, o["expression"]]),
                (c.max_eye * torch.tanh(raw[:, o["eyes"]])).reshape(b, 2, 3),
                rotation_6d(raw[:, o["rotation"]]),
                c.input_size / CROP_METRES * torch.exp(raw[:, o["scale"]][:, 0]),
                half * (1.0 + torch.tanh(raw[:, o["translation"]])),
                raw[:, o["light"]].reshape(b, 9, 3),
                torch.sigmoid(raw[:, o["albedo"]]))


def export_onnx(net: FaceRegressor, path, opset: int = 17) -> None:
    """Write the regressor as one ONNX graph: input ``image`` (B, 3, S, S) (dynamic batch),
    outputs :data:`OUTPUTS` (needs the ``onnx`` package, the ``train`` extra; inference needs
    only onnxruntime)."""
    import warnings

    s = net.config.input_size
    image = torch.zeros(1, 3, s, s)
    net = net.eval()
    axes = {"image": {0: "b"}, **{name: {0: "b"} for name in OUTPUTS}}
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        torch.onnx.export(net, (image,), str(path), dynamo=False, input_names=["image"],
                          output_names=list(OUTPUTS), opset_version=opset, dynamic_axes=axes)

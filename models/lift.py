"""The limb-direction network: MediaPipe's 2D and 3D pose landmarks -> the body's limb
directions in depth (the body fit's world-landmark term, :mod:`avatar.fitting.body`).

A residual MLP in the manner of Martinez et al.'s 2D-to-3D lifting baseline (2017): the input
is :func:`avatar.body.lift.network_input` (normalised 2D landmarks, their visibility, the world
landmarks); the output corrects MediaPipe's own unit limb directions (which are part of the
input), renormalised. Trained by ``scripts/train_lift.py`` on synthetic people seen by
MediaPipe; inference runs through onnxruntime.

Shapes: x (B, D) float32 with D = :attr:`LiftConfig.inputs`; out (B, L, 3) unit vectors, world
axes (x to the photo's right, y up, z towards the camera), L = :attr:`LiftConfig.limbs`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

#: 33 x (u, v) + 33 visibilities + 33 x (x, y, z) + 14 x 3 MediaPipe limb directions
INPUTS = 33 * 2 + 33 + 33 * 3 + 14 * 3


@dataclass(frozen=True)
class LiftConfig:
    """Architecture of :class:`LimbLift`."""

    inputs: int = INPUTS
    limbs: int = 14
    hidden: int = 512
    blocks: int = 2
    dropout: float = 0.1


class _Block(nn.Module):
    def __init__(self, width: int, dropout: float):
        super().__init__()
        self.body = nn.Sequential(nn.Linear(width, width), nn.LayerNorm(width), nn.ReLU(),
                                  nn.Dropout(dropout), nn.Linear(width, width),
                                  nn.LayerNorm(width), nn.ReLU(), nn.Dropout(dropout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class LimbLift(nn.Module):
    """(B, inputs) -> (B, limbs, 3) unit limb directions (see the module docstring)."""

    def __init__(self, config: LiftConfig = LiftConfig()):
        super().__init__()
        self.config = config
        self.stem = nn.Sequential(nn.Linear(config.inputs, config.hidden), nn.ReLU())
        self.blocks = nn.Sequential(*[_Block(config.hidden, config.dropout)
                                      for _ in range(config.blocks)])
        self.head = nn.Linear(config.hidden, config.limbs * 3)
        nn.init.zeros_(self.head.weight)  # starts as MediaPipe's own directions
        nn.init.zeros_(self.head.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        base = x[:, -3 * self.config.limbs:].reshape(-1, self.config.limbs, 3)
        delta = self.head(self.blocks(self.stem(x))).reshape(-1, self.config.limbs, 3)
        out = base + delta
        return out / out.norm(dim=-1, keepdim=True).clamp_min(1e-6)


def export_onnx(net: LimbLift, path, opset: int = 17) -> None:
    """Write ``net`` as ONNX: input ``x`` (B, inputs), output ``directions`` (B, limbs, 3)."""
    net = net.eval()
    dummy = torch.zeros(1, net.config.inputs)
    torch.onnx.export(net, (dummy,), str(path), input_names=["x"], output_names=["directions"],
                      dynamic_axes={"x": {0: "batch"}, "directions": {0: "batch"}},
                      opset_version=opset, dynamo=False)

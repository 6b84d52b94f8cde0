"""The shape network: MediaPipe's pose landmarks and the silhouette's widths -> the body's six
phenotypes (the body fit's start and shape-prior centre, :mod:`avatar.body.shape`).

A residual MLP like the limb-direction network's (:mod:`avatar.models.lift`): the input is
:func:`avatar.body.shape.network_input` (the lift network's pose input, then the silhouette's
widths across the torso and the limbs in torso lengths); the output is a sigmoid, so each
phenotype lies in (0, 1), and starts at 0.5, the fit's start without the network. Trained by
``scripts/train_shape.py`` on synthetic people seen by MediaPipe; inference runs through
onnxruntime.

Shapes: x (B, D) float32 with D = :attr:`ShapeConfig.inputs`; out (B, 6) in (0, 1),
:data:`avatar.body.model.PHENOTYPES` order.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from avatar.models.lift import INPUTS as POSE_INPUTS, ResidualBlock

#: :data:`avatar.body.shape.SILHOUETTE_FEATURES` (kept here so the model imports no numpy code)
SILHOUETTE_INPUTS = 41


@dataclass(frozen=True)
class ShapeConfig:
    """Architecture of :class:`ShapeNet`."""

    inputs: int = POSE_INPUTS + SILHOUETTE_INPUTS
    phenotypes: int = 6
    hidden: int = 256
    blocks: int = 2
    dropout: float = 0.1


class ShapeNet(nn.Module):
    """(B, inputs) -> (B, phenotypes) in (0, 1) (see the module docstring)."""

    def __init__(self, config: ShapeConfig = ShapeConfig()):
        super().__init__()
        self.config = config
        self.stem = nn.Sequential(nn.Linear(config.inputs, config.hidden), nn.ReLU())
        self.blocks = nn.Sequential(*[ResidualBlock(config.hidden, config.dropout)
                                      for _ in range(config.blocks)])
        self.head = nn.Linear(config.hidden, config.phenotypes)
        nn.init.zeros_(self.head.weight)  # starts at 0.5 each: the fit's start without it
        nn.init.zeros_(self.head.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.head(self.blocks(self.stem(x))))


def export_onnx(net: ShapeNet, path, opset: int = 17) -> None:
    """Write ``net`` as ONNX: input ``x`` (B, inputs), output ``phenotypes`` (B, 6)."""
    net = net.eval()
    dummy = torch.zeros(1, net.config.inputs)
    torch.onnx.export(net, (dummy,), str(path), input_names=["x"], output_names=["phenotypes"],
                      dynamic_axes={"x": {0: "batch"}, "phenotypes": {0: "batch"}},
                      opset_version=opset, dynamo=False)

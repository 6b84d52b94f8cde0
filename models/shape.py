"""The shape network: MediaPipe's pose landmarks and the silhouette's widths -> the body's six
phenotypes (the body fit's start and shape-prior centre, :mod:`avatar.body.shape`).

A small MLP: the input is :func:`avatar.body.shape.network_input` (the silhouette's widths
across the torso and the limbs in torso lengths, the limbs' lengths in the world landmarks and
in the photo), standardised by the training set's mean and spread (kept in the network); the
output is a sigmoid, so each phenotype lies in (0, 1), and starts at 0.5, the fit's start
without the network. With a few thousand samples a wider input (the 2D and world landmarks
themselves, as the limb-direction network reads) only overfits: validation phenotype error
0.207 against 0.192. Trained by
``scripts/train_shape.py`` on synthetic people seen by MediaPipe; inference runs through
onnxruntime.

Shapes: x (B, D) float32 with D = :attr:`ShapeConfig.inputs`; out (B, 6) in (0, 1),
:data:`avatar.body.model.PHENOTYPES` order.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

#: :data:`avatar.body.shape.SILHOUETTE_FEATURES` + 28 limb lengths
INPUTS = 41 + 28


@dataclass(frozen=True)
class ShapeConfig:
    """Architecture of :class:`ShapeNet`."""

    inputs: int = INPUTS
    phenotypes: int = 6
    hidden: int = 128
    layers: int = 2
    dropout: float = 0.3


class ShapeNet(nn.Module):
    """(B, inputs) -> (B, phenotypes) in (0, 1) (see the module docstring)."""

    def __init__(self, config: ShapeConfig = ShapeConfig()):
        super().__init__()
        self.config = config
        self.register_buffer("mean", torch.zeros(config.inputs))
        self.register_buffer("std", torch.ones(config.inputs))
        layers, width = [], config.inputs
        for _ in range(config.layers):
            layers += [nn.Linear(width, config.hidden), nn.ReLU(), nn.Dropout(config.dropout)]
            width = config.hidden
        self.body = nn.Sequential(*layers)
        self.head = nn.Linear(width, config.phenotypes)
        nn.init.zeros_(self.head.weight)  # starts at 0.5 each: the fit's start without it
        nn.init.zeros_(self.head.bias)

    def set_standardisation(self, x: torch.Tensor) -> None:
        """Standardise inputs by the mean and spread of ``x`` (N, inputs), the training set."""
        self.mean.copy_(x.mean(dim=0))
        self.std.copy_(x.std(dim=0).clamp_min(1e-6))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.head(self.body((x - self.mean) / self.std)))


def export_onnx(net: ShapeNet, path, opset: int = 17) -> None:
    """Write ``net`` as ONNX: input ``x`` (B, inputs), output ``phenotypes`` (B, 6)."""
    net = net.eval()
    dummy = torch.zeros(1, net.config.inputs)
    torch.onnx.export(net, (dummy,), str(path), input_names=["x"], output_names=["phenotypes"],
                      dynamic_axes={"x": {0: "batch"}, "phenotypes": {0: "batch"}},
                      opset_version=opset, dynamo=False)

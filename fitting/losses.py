"""Robust losses shared by the body and face fits (torch tensors, differentiable, or numpy
arrays: plain arithmetic, so this module does not import torch)."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch


def gmof(residual_sq: torch.Tensor, rho: float) -> torch.Tensor:
    """Geman-McClure robust penalty of squared residuals: ``rho^2 r^2 / (r^2 + rho^2)``, ~r^2
    for small residuals and bounded by ``rho^2`` for outliers (same shape as the input)."""
    return rho ** 2 * residual_sq / (residual_sq + rho ** 2)

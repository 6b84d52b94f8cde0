"""Robust losses of the body and face fits."""

from __future__ import annotations

import numpy as np


def gmof(residual_sq, rho: float):
    """Geman-McClure robust penalty of squared residuals: ``rho^2 r^2 / (r^2 + rho^2)``, ~r^2
    for small residuals and bounded by ``rho^2`` for outliers (same shape as the input; numpy
    arrays or torch tensors, whose arithmetic it is, differentiable)."""
    return rho ** 2 * residual_sq / (residual_sq + rho ** 2)


def gmof_and_slope(residual_sq: np.ndarray, rho: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`gmof` of squared residuals ``r`` and its derivative in ``r``,
    ``(rho^2 / (r + rho^2))^2``, for fits with analytic gradients (numpy)."""
    rho2 = rho * rho
    den = residual_sq + rho2
    return rho2 * residual_sq / den, (rho2 / den) ** 2

"""Rotation vectors to rotation matrices, for torch tensors (differentiable) and numpy arrays
(with the derivative, for analytic gradients). torch is imported only for torch inputs."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from avatar.system import is_tensor

if TYPE_CHECKING:
    import torch


def rotvec_to_matrix(rotvec):
    """Rodrigues' formula: rotation vectors (radians, axis times angle) -> rotation matrices.

    Args:
        rotvec: (..., 3) torch tensor (differentiable everywhere, also at zero; same dtype and
            device out) or (B, 3) array-like (float32 array out).

    Returns:
        (..., 3, 3) rotation matrices.
    """
    if is_tensor(rotvec):
        return _torch(rotvec)
    return _numpy(rotvec)


def _torch(rotvec: torch.Tensor) -> torch.Tensor:
    import torch

    theta2 = (rotvec * rotvec).sum(dim=-1, keepdim=True)[..., None]  # (B, 1, 1)
    small = theta2 < 1e-8
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(safe2)
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    c = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / safe2)
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack((zero, -z, y, z, zero, -x, -y, x, zero), dim=-1).reshape(*x.shape, 3, 3)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return eye + a * k + c * (k @ k)


def rodrigues_with_derivative(rotvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rodrigues' formula and its derivative, in float64 numpy: the arithmetic of the torch
    path of :func:`rotvec_to_matrix` (``I + a K + c K^2``, with the same series below
    ``theta^2 = 1e-8``), for fits with analytic gradients.

    Args:
        rotvec: (B, 3) rotation vectors (radians).

    Returns:
        R (B, 3, 3) and dR (B, 3, 3, 3) with ``dR[b, i] = dR[b] / d rotvec[b, i]``.
    """
    v = np.asarray(rotvec, np.float64).reshape(-1, 3)
    t = (v * v).sum(axis=1)  # theta^2
    small = t < 1e-8
    safe = np.where(small, 1.0, t)
    theta = np.sqrt(safe)
    sin, cos = np.sin(theta), np.cos(theta)
    a = np.where(small, 1.0 - t / 6.0, sin / theta)
    c = np.where(small, 0.5 - t / 24.0, (1.0 - cos) / safe)
    da = np.where(small, -1.0 / 6.0, (theta * cos - sin) / (2.0 * safe * theta))  # d a / d t
    dc = np.where(small, -1.0 / 24.0, (theta * sin - 2.0 * (1.0 - cos)) / (2.0 * safe * safe))
    k = _skew(v)  # (B, 3, 3)
    kk = k @ k
    r = np.eye(3) + a[:, None, None] * k + c[:, None, None] * kk
    e = _skew(np.eye(3))  # (3, 3, 3): d K / d v_i
    dr = (2.0 * v[:, :, None, None] * (da[:, None, None, None] * k[:, None]
                                         + dc[:, None, None, None] * kk[:, None])
          + a[:, None, None, None] * e[None]
          + c[:, None, None, None] * (e[None] @ k[:, None] + k[:, None] @ e[None]))
    return r, dr


def _skew(v: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3, 3) cross-product matrices ``[v]_x``."""
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    zero = np.zeros_like(x)
    return np.stack((zero, -z, y, z, zero, -x, -y, x, zero), axis=1).reshape(-1, 3, 3)


def _numpy(rotvec) -> np.ndarray:
    rotvec = np.asarray(rotvec, np.float64)
    out = np.empty((len(rotvec), 3, 3))
    for i, r in enumerate(rotvec):
        theta = math.sqrt(float(r @ r))
        if theta < 1e-12:
            out[i] = np.eye(3)
            continue
        x, y, z = r / theta
        k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
        out[i] = np.eye(3) + math.sin(theta) * k + (1 - math.cos(theta)) * (k @ k)
    return out.astype(np.float32)

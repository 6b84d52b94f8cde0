"""Rotation vectors to rotation matrices, for torch tensors (differentiable) and numpy arrays."""

from __future__ import annotations

import math

import numpy as np
import torch


def rotvec_to_matrix(rotvec):
    """Rodrigues' formula: rotation vectors (radians, axis times angle) -> rotation matrices.

    Args:
        rotvec: (..., 3) torch tensor (differentiable everywhere, also at zero; same dtype and
            device out) or (B, 3) array-like (float32 array out).

    Returns:
        (..., 3, 3) rotation matrices.
    """
    if isinstance(rotvec, torch.Tensor):
        return _torch(rotvec)
    return _numpy(rotvec)


def _torch(rotvec: torch.Tensor) -> torch.Tensor:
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

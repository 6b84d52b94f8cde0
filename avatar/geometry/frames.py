"""Coordinate frames: the one place where frames are converted.

Frames used in the toolkit:

* **anny** — the body model's native frame: metres, +Z up, the body faces -Y, its left is +X.
* **world** — every exported file and every public result: metres, +Y up, the body faces +Z
  (glTF / OpenGL convention), its left is +X.
* **image** — pixels, origin at the top-left corner of the top-left pixel, u to the right,
  v downwards.

The camera of a fit is orthographic and looks down world -Z: a world point (x, y, z) lands at
pixel ``u = scale * x + cx``, ``v = -scale * y + cy``.

Each function takes numpy arrays or torch tensors; torch is imported only for tensors.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from avatar.system import is_tensor

if TYPE_CHECKING:
    import torch

#: Rotation taking anny coordinates to world coordinates: (x, y, z) -> (x, z, -y).
ANNY_TO_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def anny_to_world_points(points: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Convert points from the anny frame (Z up) to the world frame (Y up).

    Args:
        points: (..., 3) metres, anny frame; numpy array or torch tensor.

    Returns:
        (..., 3) metres, world frame, same type, dtype and device as the input.
    """
    if is_tensor(points):
        import torch

        return torch.stack((points[..., 0], points[..., 2], -points[..., 1]), dim=-1)
    points = np.asarray(points)
    return np.stack((points[..., 0], points[..., 2], -points[..., 1]), axis=-1)


def anny_to_world_transforms(transforms: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Convert rigid bone frames (bone-local -> anny) into bone-local -> world.

    Args:
        transforms: (..., 4, 4) homogeneous matrices mapping bone-local coordinates to the
            anny frame; numpy array or torch tensor.

    Returns:
        (..., 4, 4) matrices mapping the same bone-local coordinates to the world frame: a
        float64 array for an array, a tensor of the input's dtype and device for a tensor.
    """
    if is_tensor(transforms):
        import torch

        c = torch.eye(4, dtype=transforms.dtype, device=transforms.device)
        c[:3, :3] = torch.from_numpy(ANNY_TO_WORLD).to(transforms.dtype)
        return c @ transforms
    c = np.eye(4)
    c[:3, :3] = ANNY_TO_WORLD
    return c @ np.asarray(transforms, dtype=np.float64)


def project_orthographic(points: np.ndarray | torch.Tensor, scale, cx, cy):
    """Project world points with the orthographic fit camera.

    Args:
        points: (..., 3) world frame, metres.
        scale: pixels per metre (scalar or broadcastable tensor).
        cx, cy: image position (pixels) of the world origin.

    Returns:
        (..., 2) pixel coordinates (u, v), same type as ``points``.
    """
    if is_tensor(points):
        import torch

        return torch.stack((scale * points[..., 0] + cx, -scale * points[..., 1] + cy), dim=-1)
    points = np.asarray(points)
    return np.stack((scale * points[..., 0] + cx, -scale * points[..., 1] + cy), axis=-1)

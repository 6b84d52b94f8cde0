"""Skeleton and skin weights in the form the exporters need."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Skeleton:
    """A posed skeleton; its pose is the bind pose of the exported mesh.

    Attributes:
        names: J joint names.
        parents: (J,) int64 parent index, -1 for the root.
        transforms: (J, 4, 4) float64 joint-local -> world (metres, +Y up), rigid.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    transforms: np.ndarray

    def local_transforms(self) -> np.ndarray:
        """(J, 4, 4) each joint's transform relative to its parent (the root's to the world)."""
        local = self.transforms.copy()
        child = self.parents >= 0
        local[child] = np.linalg.inv(self.transforms[self.parents[child]]) @ self.transforms[child]
        return local


def top_k_weights(indices: np.ndarray, weights: np.ndarray, k: int = 4):
    """Keep the ``k`` largest influences per vertex and renormalise them to sum to 1.

    Args:
        indices: (V, M) int joint indices.
        weights: (V, M) float weights >= 0.
        k: influences to keep (glTF: 4 per JOINTS_n/WEIGHTS_n set).

    Returns:
        (V, k) uint16 joints and (V, k) float32 weights, sorted by decreasing weight; unused
        slots hold joint 0 with weight 0. Every row sums to 1 (to float32 precision).

    Raises:
        ValueError: a vertex has no positive weight.
    """
    weights = np.asarray(weights, dtype=np.float64)
    if (weights < 0).any():
        raise ValueError("skin weights must be >= 0")
    order = np.argsort(-weights, axis=1, kind="stable")[:, :k]
    w = np.take_along_axis(weights, order, axis=1)
    j = np.take_along_axis(np.asarray(indices), order, axis=1)
    if w.shape[1] < k:
        pad = k - w.shape[1]
        w = np.pad(w, ((0, 0), (0, pad)))
        j = np.pad(j, ((0, 0), (0, pad)))
    total = w.sum(axis=1, keepdims=True)
    if (total <= 0).any():
        raise ValueError(f"{int((total <= 0).sum())} vertices have no skin weight")
    w = w / total
    j = np.where(w > 0, j, 0)
    w32 = w.astype(np.float32)
    # Put float32 rounding into the largest weight so each row sums to 1 in float32.
    w32[:, 0] += np.float32(1.0) - w32.sum(axis=1, dtype=np.float32)
    return j.astype(np.uint16), w32


def skin(vertices_bind: np.ndarray, joints: np.ndarray, weights: np.ndarray,
         bind: np.ndarray, posed: np.ndarray) -> np.ndarray:
    """Linear blend skinning, as a glTF viewer does it.

    Args:
        vertices_bind: (V, 3) vertices in the bind pose.
        joints, weights: (V, k) influences.
        bind: (J, 4, 4) joint -> world in the bind pose.
        posed: (J, 4, 4) joint -> world in the new pose.

    Returns:
        (V, 3) skinned vertices.
    """
    mats = posed @ np.linalg.inv(bind)  # (J, 4, 4)
    blended = (weights[..., None, None] * mats[joints]).sum(axis=1)  # (V, 4, 4)
    homo = np.concatenate((vertices_bind, np.ones((len(vertices_bind), 1))), axis=1)
    return np.einsum("vij,vj->vi", blended, homo)[:, :3]

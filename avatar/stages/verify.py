"""Checks of a built avatar: mesh invariants, silhouette agreement, keypoint reprojection."""

from __future__ import annotations

import numpy as np

from avatar.geometry.mesh import mesh_checks  # noqa: F401 - the verify stage reports it


def silhouette_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (H, W) bool masks (1.0 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0

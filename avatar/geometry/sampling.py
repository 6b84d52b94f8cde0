"""Sampling helpers: bilinear image samples and the smoothstep ramp."""

from __future__ import annotations

import numpy as np


def smoothstep(x: np.ndarray, edge0: float = 0.0, edge1: float = 1.0) -> np.ndarray:
    """Hermite ramp: 0 at or below ``edge0``, 1 at or above ``edge1`` (``edge1 < edge0``
    gives a falling ramp), ``3t^2 - 2t^3`` between; elementwise, float64."""
    t = np.clip((np.asarray(x, np.float64) - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of an (H, W) or (H, W, C) image at (N,) float pixel coordinates whose
    integers are pixel centres (clamped at the border): (N,) or (N, C) float32."""
    img = np.asarray(image, np.float32)
    h, w = img.shape[:2]
    x = np.clip(np.asarray(x, np.float64), 0, w - 1)
    y = np.clip(np.asarray(y, np.float64), 0, h - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 2 if w > 1 else 0)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2 if h > 1 else 0)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    if img.ndim == 3:
        fx, fy = fx[:, None], fy[:, None]
    top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    bottom = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)

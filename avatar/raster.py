"""Triangle rasterisation for texture baking and visibility (OpenCV polygon filling).

Pixel (x, y) covers [x, x+1) x [y, y+1). A triangle is drawn with 1/16 pixel precision; like
every scan converter, pixels on its edges may be claimed by either neighbour.
"""

from __future__ import annotations

import cv2
import numpy as np

_SHIFT = 4  # fractional bits of cv2's fixed-point vertex positions


def face_id_buffer(triangles: np.ndarray, width: int, height: int,
                   order: np.ndarray | None = None) -> np.ndarray:
    """Which triangle covers each pixel.

    Args:
        triangles: (F, 3, 2) float vertex positions in pixels (x right, y down).
        width, height: raster size.
        order: (F,) drawing order; later triangles overwrite earlier ones (painter's
            algorithm: pass far-to-near for visibility). Default: index order.

    Returns:
        (height, width) int32 triangle index, -1 where none.
    """
    buf = np.full((height, width), -1, np.int32)
    pts = np.round(np.asarray(triangles, np.float64) * (1 << _SHIFT)).astype(np.int32)
    lo = pts.min(axis=1) >> _SHIFT
    hi = pts.max(axis=1) >> _SHIFT
    onscreen = (hi[:, 0] >= 0) & (hi[:, 1] >= 0) & (lo[:, 0] < width) & (lo[:, 1] < height)
    # Keep fixed-point coordinates inside cv2's range for far off-screen triangles.
    limit = (8 * max(width, height)) << _SHIFT
    pts = np.clip(pts, -limit, limit)
    idx = np.arange(len(pts)) if order is None else np.asarray(order)
    for i in idx[onscreen[idx]]:
        cv2.fillConvexPoly(buf, pts[i], int(i), lineType=cv2.LINE_8, shift=_SHIFT)
    return buf


def barycentric(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Barycentric coordinates of points in their triangles, clipped into the triangle.

    Args:
        points: (N, 2). triangles: (N, 3, 2).

    Returns:
        (N, 3) float64, each row >= 0 and summing to 1 (points outside, e.g. edge pixels,
        are moved onto the triangle; degenerate triangles give (1/3, 1/3, 1/3)).
    """
    t = np.asarray(triangles, np.float64)
    p = np.asarray(points, np.float64)
    v0, v1 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    v2 = p - t[:, 0]
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    ok = np.abs(den) > 1e-12
    den = np.where(ok, den, 1.0)
    b1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
    b2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    bary = np.stack((1.0 - b1 - b2, b1, b2), axis=1)
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    bary[~ok] = 1.0 / 3.0
    return bary


def rasterize(triangles: np.ndarray, width: int, height: int, order: np.ndarray | None = None):
    """Covered pixels, their triangle and barycentric coordinates.

    Returns:
        pixel: (N,) int64 flat index ``y * width + x``; face: (N,) int64; bary: (N, 3).
    """
    buf = face_id_buffer(triangles, width, height, order).ravel()
    pixel = np.flatnonzero(buf >= 0)
    face = buf[pixel].astype(np.int64)
    centres = np.stack((pixel % width + 0.5, pixel // width + 0.5), axis=1)
    return pixel, face, barycentric(centres, np.asarray(triangles)[face])


def depth_buffer(vertices_px: np.ndarray, depth: np.ndarray, faces: np.ndarray, width: int,
                 height: int) -> np.ndarray:
    """Depth of the nearest surface per pixel (larger depth = nearer the camera).

    Args:
        vertices_px: (V, 2) pixel positions. depth: (V,). faces: (F, 3).

    Returns:
        (height, width) float64, -inf where nothing is drawn.
    """
    order = np.argsort(depth[faces].mean(axis=1))  # far first: nearer faces overwrite
    pixel, face, bary = rasterize(vertices_px[faces], width, height, order)
    buf = np.full(width * height, -np.inf)
    buf[pixel] = (depth[faces[face]] * bary).sum(axis=1)
    return buf.reshape(height, width)

"""A small vectorised triangle rasteriser (numpy), for texture baking and visibility.

Pixel (x, y) covers [x, x+1) x [y, y+1); a triangle covers a pixel when the pixel centre
(x + 0.5, y + 0.5) is inside it (edges included).
"""

from __future__ import annotations

import numpy as np


def rasterize(triangles: np.ndarray, width: int, height: int, chunk: int = 4_000_000):
    """Every (pixel, triangle) pair where the pixel centre lies in the triangle.

    Args:
        triangles: (F, 3, 2) float vertex positions in pixels (x right, y down).
        width, height: the raster size in pixels.
        chunk: upper bound on candidate pixels handled at once (memory bound).

    Returns:
        pixel: (N,) int64 flat pixel index ``y * width + x``.
        face: (N,) int64 triangle index.
        bary: (N, 3) float64 barycentric coordinates of the pixel centre.
    """
    tri = np.asarray(triangles, dtype=np.float64)
    lo = np.floor(tri.min(axis=1) - 0.5).astype(np.int64)
    hi = np.ceil(tri.max(axis=1) - 0.5).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [width - 1, height - 1])
    nx = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0)
    ny = np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    counts = nx * ny
    area = ((tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1])
            - (tri[:, 2, 0] - tri[:, 0, 0]) * (tri[:, 1, 1] - tri[:, 0, 1]))
    valid = (counts > 0) & (np.abs(area) > 1e-12)
    faces_all = np.flatnonzero(valid)
    out_pix, out_face, out_bary = [], [], []
    # Process triangles in groups whose candidate pixels fit in ``chunk``.
    cum = np.cumsum(counts[faces_all])
    starts = np.searchsorted(cum, np.arange(0, cum[-1] if len(cum) else 0, chunk), side="right")
    bounds = list(starts) + [len(faces_all)]
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b <= a:
            continue
        f = faces_all[a:b]
        c = counts[f]
        fid = np.repeat(f, c)
        local = np.arange(c.sum()) - np.repeat(np.cumsum(c) - c, c)
        x = lo[fid, 0] + local % nx[fid]
        y = lo[fid, 1] + local // nx[fid]
        px, py = x + 0.5, y + 0.5
        t = tri[fid]
        d = area[fid]
        w0 = ((t[:, 1, 0] - px) * (t[:, 2, 1] - py) - (t[:, 2, 0] - px) * (t[:, 1, 1] - py)) / d
        w1 = ((t[:, 2, 0] - px) * (t[:, 0, 1] - py) - (t[:, 0, 0] - px) * (t[:, 2, 1] - py)) / d
        w2 = 1.0 - w0 - w1
        inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
        out_pix.append(y[inside] * width + x[inside])
        out_face.append(fid[inside])
        out_bary.append(np.stack((w0[inside], w1[inside], w2[inside]), axis=1))
    if not out_pix:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    return np.concatenate(out_pix), np.concatenate(out_face), np.concatenate(out_bary)


def zbuffer(vertices_px: np.ndarray, depth: np.ndarray, faces: np.ndarray, width: int,
            height: int) -> np.ndarray:
    """Nearest-surface depth per pixel (larger depth = nearer the camera).

    Args:
        vertices_px: (V, 2) pixel positions.
        depth: (V,) depth per vertex; larger is nearer.
        faces: (F, 3) int.
        width, height: raster size.

    Returns:
        (height, width) float64, -inf where no triangle covers the pixel.
    """
    pix, face, bary = rasterize(vertices_px[faces], width, height)
    z = (depth[faces[face]] * bary).sum(axis=1)
    buf = np.full(width * height, -np.inf)
    np.maximum.at(buf, pix, z)
    return buf.reshape(height, width)

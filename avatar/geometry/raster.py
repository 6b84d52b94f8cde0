"""Triangle rasterisation, in two kinds with different contracts.

* :func:`face_id_buffer` / :func:`rasterize`: a scan converter (OpenCV polygon filling, 1/16
  pixel precision, painter's order): every pixel a triangle touches is claimed, edges by
  either neighbour. For texture layouts and masks, where coverage without gaps matters more
  than exactness.
* :func:`pixel_raster` / :func:`covered_pixels` / :func:`depth_buffer`: exact pixel-centre
  sampling with a depth test, independent of drawing order. For metrics (normal maps),
  visibility (the texture's depth test) and maps whose texels must sit exactly on the
  surface (face detail).

Pixel (x, y) covers [x, x+1) x [y, y+1); its centre is (x + 0.5, y + 0.5).
"""

from __future__ import annotations

import cv2
import numpy as np

from avatar.geometry.barycentric import barycentric_in
from avatar.geometry.mesh import run_positions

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


def rasterize(triangles: np.ndarray, width: int, height: int, order: np.ndarray | None = None):
    """Covered pixels, their triangle and barycentric coordinates.

    Returns:
        pixel: (N,) int64 flat index ``y * width + x``; face: (N,) int64; bary: (N, 3).
    """
    buf = face_id_buffer(triangles, width, height, order).ravel()
    pixel = np.flatnonzero(buf >= 0)
    face = buf[pixel].astype(np.int64)
    centres = np.stack((pixel % width + 0.5, pixel // width + 0.5), axis=1)
    return pixel, face, barycentric_in(centres, triangles, face, clip=(0.0, None))


def depth_buffer(vertices_px: np.ndarray, depth: np.ndarray, faces: np.ndarray, width: int,
                 height: int) -> np.ndarray:
    """Depth of the nearest surface at each pixel centre (larger depth = nearer the camera).

    Exact (:func:`pixel_raster`): the depth is interpolated at the pixel centre and the nearest
    triangle there wins, whatever the triangles' drawing order (a painter's order by each
    triangle's mean depth puts a long triangle in front of a shorter one it passes behind).

    Args:
        vertices_px: (V, 2) pixel positions. depth: (V,). faces: (F, 3).

    Returns:
        (height, width) float64, -inf where no triangle covers the pixel centre.
    """
    depth = np.asarray(depth, np.float64)
    face, bary = pixel_raster(vertices_px, faces, width, height, depth=-depth)
    buf = np.full(width * height, -np.inf)
    hit = np.flatnonzero(face >= 0)
    buf[hit] = (depth[np.asarray(faces)[face[hit]]] * bary[hit]).sum(axis=1)
    return buf.reshape(height, width)


def pixel_raster(xy: np.ndarray, faces: np.ndarray, width: int, height: int,
                 depth: np.ndarray | None = None, max_candidates: int = 1 << 18):
    """The triangle at every pixel centre, exactly, and its barycentric coordinates.

    Unlike the scan converter :func:`face_id_buffer`, a pixel belongs to a triangle only when
    its centre ``(x + 0.5, y + 0.5)`` lies inside it (within 1e-9 in barycentric terms), and
    the coordinates are exact there: for metrics and maps that must not depend on drawing order.

    Args:
        xy: (V, 2) float pixel positions (x right, y down).
        faces: (F, 3) int.
        width, height: raster size.
        depth: (V,) distance along the view direction (smaller = nearer), or None: every
            triangle at the same depth.
        max_candidates: pixel-triangle pairs tested at once (memory bound).

    Returns:
        face (H*W,) int64 (-1: background) and bary (H*W, 3) float64 (>= 0, summing to 1;
        zeros for background). A pixel centre covered twice goes to the nearer face, on a
        depth tie to the lower face index.
    """
    xy = np.asarray(xy, np.float64)
    faces = np.asarray(faces, np.int64)
    if depth is None:
        depth = np.zeros(len(xy))
    tri = xy[faces]
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    x0 = np.maximum(np.ceil(lo[:, 0] - 0.5), 0).astype(np.int64)
    y0 = np.maximum(np.ceil(lo[:, 1] - 0.5), 0).astype(np.int64)
    x1 = np.minimum(np.floor(hi[:, 0] - 0.5), width - 1).astype(np.int64)
    y1 = np.minimum(np.floor(hi[:, 1] - 0.5), height - 1).astype(np.int64)
    nx, ny = np.maximum(x1 - x0 + 1, 0), np.maximum(y1 - y0 + 1, 0)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    den = e1[:, 0] * e2[:, 1] - e2[:, 0] * e1[:, 1]
    count = np.where(np.abs(den) > 1e-12, nx * ny, 0)
    # Per face, the barycentric coordinates b1, b2 as linear functions of q = centre - a:
    # b1 = (qx e2y - e2x qy) / den, b2 = (e1x qy - qx e1y) / den.
    inv = np.where(count > 0, 1.0 / np.where(den == 0, 1.0, den), 0.0)
    c1 = np.stack((e2[:, 1] * inv, -e2[:, 0] * inv), axis=1)
    c2 = np.stack((-e1[:, 1] * inv, e1[:, 0] * inv), axis=1)
    fz = depth[faces]
    best = np.full(width * height, np.inf)
    face_buf = np.full(width * height, -1, np.int64)
    bary_buf = np.zeros((width * height, 3))
    live = np.flatnonzero(count)
    cum = np.cumsum(count[live])
    start = 0
    while start < len(live):
        base = cum[start - 1] if start else 0
        stop = max(int(np.searchsorted(cum, base + max_candidates, side="right")), start + 1)
        f_rep, px, py = _row_spans(tri, live[start:stop], x0, y0, x1, ny)
        a = tri[f_rep, 0]
        qx, qy = px + 0.5 - a[:, 0], py + 0.5 - a[:, 1]
        b1 = qx * c1[f_rep, 0] + qy * c1[f_rep, 1]
        b2 = qx * c2[f_rep, 0] + qy * c2[f_rep, 1]
        b0 = 1.0 - b1 - b2
        eps = -1e-9
        inside = (b0 >= eps) & (b1 >= eps) & (b2 >= eps)
        f_rep, b0, b1, b2 = f_rep[inside], b0[inside], b1[inside], b2[inside]
        pid = (py * width + px)[inside]
        fzr = fz[f_rep]
        z = b0 * fzr[:, 0] + b1 * fzr[:, 1] + b2 * fzr[:, 2]
        # The nearest candidate per pixel, on a depth tie the lowest face (candidates run in
        # face order, so an earlier chunk wins a tie with a later one below).
        zmin = np.full(width * height, np.inf)
        np.minimum.at(zmin, pid, z)
        win = np.flatnonzero(z == zmin[pid])
        fmin = np.full(width * height, np.iinfo(np.int64).max)
        np.minimum.at(fmin, pid[win], f_rep[win])
        sel = win[f_rep[win] == fmin[pid[win]]]
        pid, zs = pid[sel], z[sel]
        nearer = zs < best[pid]
        pid, sel = pid[nearer], sel[nearer]
        best[pid] = zs[nearer]
        face_buf[pid] = f_rep[sel]
        bary = np.clip(np.stack((b0[sel], b1[sel], b2[sel]), axis=1), 0.0, None)
        bary_buf[pid] = bary / bary.sum(axis=1, keepdims=True)
        start = stop
    return face_buf, bary_buf


#: Pixels (x) by which :func:`_row_spans` widens each row's span of a triangle: far more than
#: the 1e-9 barycentric slack of :func:`pixel_raster`'s inside test on any triangle smaller
#: than 10^5 pixels across, so the spans hold every centre the test accepts.
_SPAN_SLACK_PX = 1e-3


def _row_spans(tri: np.ndarray, fi: np.ndarray, x0, y0, x1, ny):
    """The candidate pixel centres of triangles ``fi``: on each pixel row of a triangle's box,
    the columns whose centres lie within the triangle's span on that row's centre line (widened
    by :data:`_SPAN_SLACK_PX`), instead of the whole box. Returns (face, x, y) (M,) int64 each,
    in face order."""
    rows = ny[fi]
    f_row = np.repeat(fi, rows)
    y = y0[f_row] + run_positions(rows)
    yc = y + 0.5
    t = tri[f_row]  # (P, 3, 2)
    left = np.full(len(f_row), np.inf)
    right = np.full(len(f_row), -np.inf)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        xa, ya, xb, yb = t[:, i, 0], t[:, i, 1], t[:, j, 0], t[:, j, 1]
        dy = yb - ya
        crosses = (np.minimum(ya, yb) - _SPAN_SLACK_PX <= yc) & \
            (yc <= np.maximum(ya, yb) + _SPAN_SLACK_PX)
        flat = np.abs(dy) < 1e-12
        s = np.clip((yc - ya) / np.where(flat, 1.0, dy), 0.0, 1.0)
        x = xa + s * (xb - xa)
        lo_x = np.where(flat, np.minimum(xa, xb), x)
        hi_x = np.where(flat, np.maximum(xa, xb), x)
        left = np.where(crosses, np.minimum(left, lo_x), left)
        right = np.where(crosses, np.maximum(right, hi_x), right)
    ok = np.isfinite(left)
    xs = np.maximum(np.ceil(np.where(ok, left, 0.0) - _SPAN_SLACK_PX - 0.5), x0[f_row])
    xe = np.minimum(np.floor(np.where(ok, right, -1.0) + _SPAN_SLACK_PX - 0.5), x1[f_row])
    width = np.where(ok, np.maximum(xe - xs + 1, 0), 0).astype(np.int64)
    face = np.repeat(f_row, width)
    x = np.repeat(xs.astype(np.int64), width) + run_positions(width)
    return face, x, np.repeat(y, width)


def covered_pixels(triangles: np.ndarray, width: int, height: int):
    """The pixels whose centres lie in triangles (:func:`pixel_raster`, sparse).

    Args:
        triangles: (F, 3, 2) float pixel coordinates (x right, y down).
        width, height: raster size.

    Returns:
        pixel: (T,) int64 flat index ``y * width + x``; face: (T,) int64; bary: (T, 3) float64
        (>= 0, sum 1). Ties: the lowest triangle index.
    """
    tri = np.asarray(triangles, np.float64)
    face, bary = pixel_raster(tri.reshape(-1, 2), np.arange(3 * len(tri)).reshape(-1, 3),
                              width, height)
    pixel = np.flatnonzero(face >= 0)
    return pixel, face[pixel], bary[pixel]

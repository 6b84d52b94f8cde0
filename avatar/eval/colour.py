"""Colour from every side: the textured avatar and the textured scan rendered from four yaws
and compared per view (masked L1 in sRGB, SSIM).

Frames: both meshes are given in one view frame (metres; x right, y up, z toward the photo's
camera, the scan at 1.8 m), so yaw 0 is what the photo showed and 90, 180, 270 are the sides
and the back it did not. Both are rendered orthographically with the same square view framed
on the scan: the avatar unlit (its texture as stored), the scan as the evaluation photographs
it (:func:`avatar.eval.thuman.render_view`: its colours under a headlight from the view), so
the reference of every side is what a photo taken from that side would show, and the front
view's error is near zero where the geometry agrees.

* ``l1``: mean absolute difference of the two images in sRGB, over 0..1, on the pixels both
  silhouettes cover (the colour where the geometry agrees);
* ``ssim``: the mean SSIM (7 x 7 windows, per channel) over the union of the silhouettes,
  the background black in both (so a surface where the scan has none counts against it);
* ``iou``: the silhouettes' overlap, to read the two beside (a colour error on a wrong shape).
"""

from __future__ import annotations

import numpy as np

YAWS = (0.0, 90.0, 180.0, 270.0)
UNSEEN_YAWS = (90.0, 180.0, 270.0)


def view_images(vertices, faces, yaws=YAWS, *, centre, half: float, size: int, uv=None,
                texture=None, colors=None, lit: bool = False
                ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Renders of a mesh from each yaw about +Y round ``centre`` (3,) metres, ``half`` metres
    either side, ``size`` x ``size`` pixels: [(rgb (S, S, 3) uint8, mask (S, S) bool)].
    ``uv`` (V, 2, glTF convention) with ``texture``, or ``colors`` (V, 3) uint8. Unlit (the
    stored sRGB colours), or ``lit`` with a headlight as the evaluation's photos are."""
    from avatar.render import get_renderer, look_from

    views = [(look_from(centre, yaw), half, half, (size, size)) for yaw in yaws]
    out = get_renderer().render_views(vertices, faces, views, uv=uv, texture=texture,
                                      colors=colors, flat=not lit, encode=lit)
    return [(rgb, mask) for rgb, mask, _ in out]


def compare_view(pred: np.ndarray, pred_mask: np.ndarray, gt: np.ndarray,
                 gt_mask: np.ndarray) -> dict:
    """Masked colour error of one view: ``l1`` (0..1, on both masks), ``ssim`` (mean over the
    union, background black), ``iou`` of the masks, ``pixels`` both cover. Images (S, S, 3)
    uint8, masks (S, S) bool. With no pixel in common, ``l1`` is None."""
    from skimage.metrics import structural_similarity

    both = pred_mask & gt_mask
    union = pred_mask | gt_mask
    p = np.where(pred_mask[..., None], pred, 0).astype(np.float64)
    g = np.where(gt_mask[..., None], gt, 0).astype(np.float64)
    l1 = float(np.abs(p - g)[both].mean() / 255.0) if both.any() else None
    if union.any():
        _, smap = structural_similarity(p, g, channel_axis=2, data_range=255.0, win_size=7,
                                        full=True)
        ssim = float(smap.mean(axis=2)[union].mean())
    else:
        ssim = None
    return {"l1": l1, "ssim": ssim, "iou": float(both.sum() / max(union.sum(), 1)),
            "pixels": int(both.sum())}


def colour_views(pred_vertices, pred_faces, pred_uv, pred_texture, gt_vertices, gt_faces,
                 gt_colours, *, size: int = 384, yaws=YAWS, images: bool = False) -> dict:
    """The avatar against the scan from each yaw (both in the same view frame, metres).

    Args:
        pred_vertices: (V, 3) split at UV seams (one UV per vertex); pred_faces: (F, 3);
        pred_uv: (V, 2) glTF-convention UVs; pred_texture: (S, S, 3) uint8.
        gt_vertices: (V', 3); gt_faces: (F', 3); gt_colours: (V', 3) uint8.
        size: render side in pixels (the view is the scan's height plus 10%).
        images: also return the renders (``images``: [(pred, gt)] per yaw, uint8 RGB).

    Returns:
        ``by_view`` {yaw: :func:`compare_view`}, ``front`` (yaw 0's l1/ssim), ``unseen``
        (the means of 90, 180, 270 over the views that scored).
    """
    gt_vertices = np.asarray(gt_vertices, np.float64)
    lo, hi = gt_vertices.min(axis=0), gt_vertices.max(axis=0)
    centre, half = (lo + hi) / 2, 0.55 * float(np.max(hi - lo))
    pred = view_images(pred_vertices, pred_faces, yaws, centre=centre, half=half, size=size,
                       uv=pred_uv, texture=pred_texture)
    gt = view_images(gt_vertices, gt_faces, yaws, centre=centre, half=half, size=size,
                     colors=np.asarray(gt_colours, np.uint8), lit=True)
    by_view = {f"{y:g}": compare_view(p[0], p[1], g[0], g[1])
               for y, p, g in zip(yaws, pred, gt)}
    out = {"by_view": by_view, "front": _mean(by_view, ("0",)),
           "unseen": _mean(by_view, tuple(f"{y:g}" for y in UNSEEN_YAWS))}
    if images:
        out["images"] = [(p[0], g[0]) for p, g in zip(pred, gt)]
    return out


def _mean(by_view: dict, keys) -> dict:
    out = {}
    for metric in ("l1", "ssim"):
        vals = [by_view[k][metric] for k in keys if k in by_view and by_view[k][metric] is not None]
        out[metric] = float(np.mean(vals)) if vals else None
    return out


def sheet(images) -> np.ndarray:
    """The renders of :func:`colour_views` as one image: the avatar's views in the top row,
    the scan's below, yaws left to right. Returns (2S, 4S, 3) uint8."""
    top = np.concatenate([p for p, _ in images], axis=1)
    bottom = np.concatenate([g for _, g in images], axis=1)
    return np.concatenate((top, bottom), axis=0)

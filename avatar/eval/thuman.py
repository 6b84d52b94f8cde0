"""The THuman2.0 / ICON evaluation protocol: scans normalised to 1.8 m, rendered as ICON
renders them, predictions brought back into the scan's frame through the pixels, and scored
(:mod:`avatar.eval.metrics`). Used by ``scripts/evaluate_thuman.py`` and the benchmarks."""

from __future__ import annotations

from pathlib import Path

import numpy as np

HEIGHT_M = 1.8
RENDER_SIZE = 512
VIEW_HALF_M = 1.0  # the orthographic view spans 2 m: 256 px per metre


def load_scan(path: Path):
    """The scan as (vertices (V, 3) metres, faces, vertex colours (V, 3) uint8), scaled to
    1.8 m tall, centred on the origin, +Y up."""
    import trimesh

    mesh = trimesh.load(path, force="mesh", process=False)
    colours = None
    try:
        colours = np.asarray(mesh.visual.to_color().vertex_colors)[:, :3]
    except (AttributeError, ValueError):
        colours = None
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=colours, process=True)
    v = np.asarray(mesh.vertices, np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    scale = HEIGHT_M / (hi[1] - lo[1])
    v = (v - (lo + hi) / 2) * scale
    if colours is not None:
        colours = np.asarray(mesh.visual.vertex_colors)[:, :3]
    else:
        colours = np.full((len(v), 3), 160, np.uint8)
    return v, np.asarray(mesh.faces, np.int64), colours.astype(np.uint8), float(scale)


def rotation_y(degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def render_view(v, f, colours, angle: float, seed: int) -> np.ndarray:
    """The scan turned by ``angle`` about +Y, seen by the fixed orthographic camera, as RGBA
    (the alpha is the silhouette, as in ICON's renders)."""
    from avatar.render import get_renderer

    rv = v @ rotation_y(angle).T
    view = np.eye(4)
    view[2, 3] = 5.0
    colour, mask, _ = get_renderer().render(rv, f, colors=colours, view=view, xmag=VIEW_HALF_M,
                                            ymag=VIEW_HALF_M, flat=False,
                                            size=(RENDER_SIZE, RENDER_SIZE))
    return np.dstack((colour, np.where(mask, 255, 0).astype(np.uint8)))


def to_scan_frame(pred_v: np.ndarray, camera: dict, angle: float, gt_rotated: np.ndarray):
    """Map predicted vertices (the build's world frame) into the scan's frame via the pixels.

    x, y go through the prediction's camera to pixels and back through the render camera;
    depth is scaled alike and shifted so the mean depths agree (an orthographic photo does not
    fix depth); then the view rotation is undone.
    """
    s_p, cx, cy = camera["scale_px_per_m"], camera["cx"], camera["cy"]
    s_g = RENDER_SIZE / (2 * VIEW_HALF_M)
    x = (s_p * pred_v[:, 0] + cx - RENDER_SIZE / 2) / s_g
    y = (RENDER_SIZE / 2 + s_p * pred_v[:, 1] - cy) / s_g
    z = pred_v[:, 2] * s_p / s_g
    z = z - z.mean() + gt_rotated[:, 2].mean()
    rotated = np.stack((x, y, z), axis=1)
    return rotated @ rotation_y(angle)  # undo the turn: R^T applied to row vectors


def marching_cubes_reference(v, f, resolution: int):
    """The scan through a winding-number occupancy grid and marching cubes (the floor)."""
    import igl
    from skimage.measure import marching_cubes

    lo, hi = v.min(axis=0) - 0.02, v.max(axis=0) + 0.02
    step = float((hi - lo).max() / (resolution - 1))
    axes = [np.arange(lo[i], hi[i] + step, step) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    w = igl.fast_winding_number(v.astype(np.float64), f.astype(np.int64), grid)
    occ = w.reshape(len(axes[0]), len(axes[1]), len(axes[2]))
    verts, faces, _, _ = marching_cubes(occ, level=0.5, spacing=(step, step, step),
                                        allow_degenerate=False)
    return verts + lo, faces[:, ::-1].astype(np.int64)  # outward winding


def score(pred_v, pred_f, gt_v, gt_f, seed: int) -> dict:
    from avatar.eval.metrics import evaluate_shapes, normal_consistency

    shapes = evaluate_shapes(pred_v, pred_f, gt_v, gt_f, n=1000, seed=seed, height_m=HEIGHT_M)
    total, per_view = normal_consistency(pred_v, pred_f, gt_v, gt_f, size=512)
    keep = ("chamfer_cm", "p2s_cm", "chamfer_icon", "p2s_icon", "fscore", "chamfer_cm_icp",
            "p2s_cm_icp", "chamfer_icon_icp", "p2s_icon_icp", "fscore_icp")
    out = {k: float(shapes[k]) for k in keep if k in shapes}
    out["normal"] = float(total)
    out["normal_per_view"] = [float(x) for x in per_view]
    return out

"""The THuman2.0 / ICON evaluation protocol: scans normalised to 1.8 m, rendered as ICON
renders them, predictions brought back into the scan's frame through the pixels, and scored
(:mod:`avatar.eval.metrics`). Used by ``scripts/evaluate_thuman.py`` and the benchmarks.

Frames: the evaluation frame is the scan's, scaled to 1.8 m along +Y and centred on its
bounding box (metres). A render's view frame is that frame turned by the view angle about +Y
(x right, y up, z toward the camera); the render sees it orthographically, 2 m across
(:data:`VIEW_HALF_M`), 512 x 512 (256 px per metre). ICON's renders have their own view frame,
the calib's NDC (:mod:`avatar.eval.icon_layout`).

:func:`load_scan` and :func:`to_scan_frame` are the first protocol's (kept for the
benchmarks); the evaluation script reads scans through
:func:`avatar.eval.scans.prepare_scan` (tolerant, oriented, checked), guards the references
(:func:`mc_reference`), retries detection with a margin (:data:`DETECTION_ATTEMPTS`) and maps
predictions through :func:`view_from_pixels`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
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
    """(3, 3) rotation by ``degrees`` about +Y (right-handed: +Z turns towards +X); a view
    frame is ``points @ rotation_y(angle).T`` (also ICON's ``make_rotate(0, angle, 0)``)."""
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


def to_scan_frame(pred_v: np.ndarray, camera: dict, angle: float, gt_rotated: np.ndarray,
                  pred_faces: np.ndarray | None = None, gt_faces: np.ndarray | None = None):
    """Map predicted vertices (the build's world frame) into the scan's frame via the pixels.

    x, y go through the prediction's camera to pixels and back through the render camera;
    depth is scaled alike and shifted so the mean depths agree (an orthographic photo does not
    fix depth; area-weighted means where the faces are given, :func:`surface_mean`); then the
    view rotation is undone.
    """
    rotated = view_from_pixels(pred_v, camera, (RENDER_SIZE, RENDER_SIZE), (0, 0),
                               RENDER_SIZE / (2 * VIEW_HALF_M),
                               float(surface_mean(gt_rotated, gt_faces)[2]),
                               pred_faces=pred_faces)
    return rotated @ rotation_y(angle)  # undo the turn: R^T applied to row vectors


def score(pred_v, pred_f, gt_v, gt_f, seed: int) -> dict:
    """ICON's metrics of one prediction against the GT, both (V, 3) metres in the evaluation
    frame (the scan at 1.8 m): Chamfer / P2S in cm and ICON units over 1,000 samples, raw and
    after rigid ICP, the F-score, and the normal error (4 views, 512 x 512) with its per-view
    values (``normal_per_view``, yaws 0, 90, 180, 270)."""
    from avatar.eval.metrics import evaluate_shapes, normal_consistency

    shapes = evaluate_shapes(pred_v, pred_f, gt_v, gt_f, n=1000, seed=seed, height_m=HEIGHT_M)
    total, per_view = normal_consistency(pred_v, pred_f, gt_v, gt_f, size=512)
    keep = ("chamfer_cm", "p2s_cm", "chamfer_icon", "p2s_icon", "fscore", "chamfer_cm_icp",
            "p2s_cm_icp", "chamfer_icon_icp", "p2s_icon_icp", "fscore_icp")
    out = {k: float(shapes[k]) for k in keep if k in shapes}
    out["normal"] = float(total)
    out["normal_per_view"] = [float(x) for x in per_view]
    return out


# --------------------------------------------------------------------------------------------
# robust protocol: prepared scans, detection on renders, every view frame, guarded references
# --------------------------------------------------------------------------------------------

#: Detection attempts on a render: (name, pad fraction of the side added round it, use alpha).
#: The first is the render as it is (as ICON's renders are: the person fills ~90% of the
#: height); MediaPipe's pose detector misses some tightly framed views (bent, from behind),
#: which a margin round the person recovers.
DETECTION_ATTEMPTS = (("as rendered", 0.0), ("padded 25%", 0.25), ("padded 50%", 0.5))


class ReferenceSkipped(Exception):
    """A reference that needs something the scan lacks (a closed surface, a body fit)."""


def matte_from_background(rgb: np.ndarray, tolerance: int = 3) -> tuple[np.ndarray | None, str]:
    """An alpha matte from a plain background: where every border pixel has one colour.

    Args:
        rgb: (H, W, 3) uint8. tolerance: per-channel difference still counted as background.

    Returns:
        ((H, W) uint8 alpha (255 = person) or None, what was found, one line).
    """
    rgb = np.asarray(rgb)
    border = np.concatenate((rgb[0], rgb[-1], rgb[:, 0], rgb[:, -1])).astype(np.int16)
    colour = np.median(border, axis=0)
    plain = float((np.abs(border - colour).max(axis=1) <= tolerance).mean())
    if plain < 0.99:
        return None, f"background not plain ({100 * plain:.1f}% of the border one colour)"
    person = np.abs(rgb.astype(np.int16) - colour).max(axis=2) > tolerance
    share = float(person.mean())
    if not 0.01 <= share <= 0.98:
        return None, f"no figure on the plain background ({100 * share:.1f}% of the pixels)"
    return np.where(person, 255, 0).astype(np.uint8), (
        f"alpha from the plain background colour {colour.astype(int).tolist()}")


def detection_input(rgba: np.ndarray, pad: float) -> tuple[np.ndarray, tuple[int, int]]:
    """The render on a larger transparent canvas: ((H', W', 4) uint8, (du, dv) offset of the
    render's top-left pixel in it). ``pad`` is the margin added on each side, as a fraction
    of the render's width and height."""
    h, w = rgba.shape[:2]
    du, dv = int(round(pad * w)), int(round(pad * h))
    if du == 0 and dv == 0:
        return rgba, (0, 0)
    out = np.zeros((h + 2 * dv, w + 2 * du, 4), np.uint8)
    out[dv:dv + h, du:du + w] = rgba
    return out, (du, dv)


def surface_mean(vertices: np.ndarray, faces: np.ndarray | None = None) -> np.ndarray:
    """(3,) the area-weighted mean of a surface (its centroid as a shell), or the vertex mean
    without ``faces``.

    The depth an orthographic photo leaves free is placed by it: a vertex mean depends on how
    the mesh is tessellated (the body model's dense face and hands pull it up to 11 cm toward
    the face on the synthetic people), an area mean only on the surface.
    """
    from avatar.geometry.mesh import face_areas

    v = np.asarray(vertices, np.float64)
    if faces is None:
        return v.mean(axis=0)
    f = np.asarray(faces, np.int64)
    area = face_areas(v, f)
    if not area.sum() > 0:
        return v.mean(axis=0)
    return (v[f].mean(axis=1) * area[:, None]).sum(axis=0) / area.sum()


def view_from_pixels(pred_v: np.ndarray, camera, image_size: tuple[int, int],
                     offset: tuple[int, int], px_per_unit: float, reference_depth: float,
                     processed_size: tuple[int, int] | None = None,
                     pred_faces: np.ndarray | None = None) -> np.ndarray:
    """Predicted vertices (the build's world frame) in a render's view frame, through pixels.

    The render's view frame has x right, y up, z toward the camera, its origin at the
    render's centre, ``px_per_unit`` render pixels per unit (metres for this project's
    renders: 256; ICON's NDC: half the image side). x and y go through the build's camera to
    the pixels of the image it was given (``processed_size`` is the size the build worked at,
    when it downscaled), minus ``offset`` (the render's place in a padded canvas), and back
    through the render's camera; depth is scaled alike and shifted so that the mean depth is
    ``reference_depth`` (an orthographic photo fixes no depth): the surface's area-weighted
    mean with ``pred_faces`` (:func:`surface_mean`; pass the GT's area mean as
    ``reference_depth``), else the vertex mean.

    Args:
        pred_v: (V, 3) metres, the build's world frame (+Y up, facing +Z).
        camera: the build's camera: a dict (``scale_px_per_m``, ``cx``, ``cy``) or an object
            with ``scale``, ``cx``, ``cy``.
        image_size: (width, height) of the render (before padding).
        offset: (du, dv) of the render in the image given to the build.
        px_per_unit: render pixels per view-frame unit.
        reference_depth: the mean z to give the prediction (view-frame units).
        processed_size: (width, height) the build's camera refers to, when it is not the
            padded image's.
        pred_faces: (F, 3) the prediction's faces, or None (see above).

    Returns:
        (V, 3) float64 in the view frame.
    """
    if isinstance(camera, dict):
        s_p, cx, cy = camera["scale_px_per_m"], camera["cx"], camera["cy"]
    else:
        s_p, cx, cy = camera.scale, camera.cx, camera.cy
    w, h = image_size
    du, dv = offset
    k = 1.0
    if processed_size is not None:
        k = (w + 2 * du) / processed_size[0]  # input pixels per processed pixel
    pv = np.asarray(pred_v, np.float64)
    u = k * (s_p * pv[:, 0] + cx) - du
    v = k * (cy - s_p * pv[:, 1]) - dv
    x = (u - w / 2) / px_per_unit
    y = (h / 2 - v) / px_per_unit
    z = pv[:, 2] * k * s_p / px_per_unit
    out = np.stack((x, y, z), axis=1)
    out[:, 2] += reference_depth - surface_mean(out, pred_faces)[2]
    return out


def render_scan(scan, angle: float) -> np.ndarray:
    """A prepared :class:`~avatar.eval.scans.Scan` rendered as :func:`render_view` renders:
    (512, 512, 4) uint8 RGBA, the alpha its silhouette."""
    return render_view(scan.vertices, scan.faces, scan.colours, angle, seed=int(angle))


def mc_reference(v, f, resolution: int, max_ambiguous: float = 0.02):
    """The scan through a winding-number occupancy grid and marching cubes, guarded.

    Returns ((V', 3) vertices, (F', 3) faces outward, info: ``ambiguous_share`` (grid points
    with a winding number in (0.1, 0.9), over the points inside: 0 for a closed surface,
    large where holes leave inside and outside undecided), ``resolution``).

    Raises:
        ReferenceSkipped: the occupancy is unreliable (ambiguous share over
            ``max_ambiguous``), or the winding number never crosses 0.5 (no enclosed volume).
    """
    import igl
    from skimage.measure import marching_cubes

    v = np.ascontiguousarray(v, np.float64)
    f = np.ascontiguousarray(f, np.int64)
    lo, hi = v.min(axis=0) - 0.02, v.max(axis=0) + 0.02
    step = float((hi - lo).max() / (resolution - 1))
    axes = [np.arange(lo[i], hi[i] + step, step) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    w = np.asarray(igl.fast_winding_number(v, f, grid), np.float64)
    inside = int((w > 0.5).sum())
    if inside == 0 or inside == len(w):
        raise ReferenceSkipped(f"the winding number never crosses 0.5 on a {resolution}^3 grid "
                               f"(max {float(w.max()):.2f}, min {float(w.min()):.2f}): the scan "
                               "encloses no volume at this resolution")
    ambiguous = float(((w > 0.1) & (w < 0.9)).sum() / inside)
    info = {"ambiguous_share": ambiguous, "resolution": int(resolution)}
    if ambiguous > max_ambiguous:
        raise ReferenceSkipped(f"occupancy unreliable: {100 * ambiguous:.1f}% of the inside "
                               f"grid points have a winding number between 0.1 and 0.9 (limit "
                               f"{100 * max_ambiguous:.0f}%): the holes leave inside and outside "
                               "undecided")
    occ = w.reshape(len(axes[0]), len(axes[1]), len(axes[2]))
    try:
        verts, faces, _, _ = marching_cubes(occ, level=0.5, spacing=(step, step, step),
                                            allow_degenerate=False)
    except (ValueError, RuntimeError) as exc:
        raise ReferenceSkipped(f"marching cubes failed: {exc}") from exc
    return verts + lo, faces[:, ::-1].astype(np.int64), info


def score_view(pred_v, pred_f, gt_v, gt_f, seed: int, stray_samples: int = 10_000) -> dict:
    """Everything measured for one prediction in the evaluation frame (metres, 1.8 m scan):
    :func:`score` (ICON's metrics in cm and ICON units, raw and after ICP; the normal error
    with its per-view values), the normal error of the sides (90 + 270) and of front + back,
    the stray surface (share of the prediction > 5 cm from the scan after ICP) and the creases
    (share of the prediction's edge length with a dihedral angle over 60 degrees)."""
    from avatar.eval.metrics import crease_share, stray_surface, view_breakdown

    out = score(pred_v, pred_f, gt_v, gt_f, seed=seed)
    views = view_breakdown(out["normal_per_view"])
    out["normal_side"] = views["side"]
    out["normal_front_back"] = views["front_back"]
    out["stray_5cm"] = stray_surface(pred_v, pred_f, gt_v, gt_f, n=stray_samples,
                                     threshold=0.05, seed=seed)["share"]
    out["creases_60"] = crease_share(pred_v, pred_f, 60.0)["share"]
    return out


@dataclasses.dataclass(frozen=True)
class EvalOptions:
    """What changes a subject's numbers in ``scripts/evaluate_thuman.py`` (a subject done
    with other options is redone): the view angles (degrees), the marching-cubes grid, ICON's
    render folder (None: rendered here) and its loader scale, whether references are made."""

    views: tuple
    mc_resolution: int
    renders: str | None = None
    loader_scale: float = 100.0
    references: bool = True
    #: texture fills (:attr:`avatar.config.TextureConfig.back_fill`) re-baked on each build's
    #: surface and scored for colour beside the build's own (methods ``avatar[fill=...]``)
    texture_fills: tuple = ()
    #: a folder for each view's colour sheet (avatar above scan, yaws 0/90/180/270); not part
    #: of :meth:`key` (it changes no number)
    sheets: str | None = None

    def key(self) -> str:
        """A short hash of the options that change a subject's numbers."""
        fields = dataclasses.asdict(self)
        fields.pop("sheets")
        return hashlib.sha256(json.dumps(fields, sort_keys=True,
                                         default=str).encode()).hexdigest()[:16]

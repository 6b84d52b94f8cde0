"""Reconstruction metrics of the THuman / CAPE (ICON) and NoW protocols.

Every function here is pure: it reads numpy arrays and returns new ones, with no global state
(the random samples come from a :class:`numpy.random.Generator` seeded by the caller).

Protocols
---------
* **P2S** (ICON): the mean distance from ``n`` area-uniform samples on the *ground-truth*
  surface to the *predicted* surface (:func:`p2s`).
* **Chamfer** (ICON): the mean of P2S and the reverse direction, ``n`` samples on the
  prediction to the ground-truth surface (:func:`chamfer`).
* **ICON units**: ICON prints both "in cm" after its data loader has scaled every subject to a
  fixed height, so its numbers are ``100 * distance * scale`` with ``scale`` the factor making
  the subject that tall (:func:`icon_units`). :func:`evaluate_shapes` reports true centimetres
  (inputs in metres) and these units side by side, before and after rigid ICP alignment.
* **Normal consistency** (ICON): normal maps of both meshes from 0/90/180/270 degrees about +Y,
  512 x 512, colour ``(n + 1) / 2``, background 0, the per-pixel squared colour difference
  (summed over the RGB channels) averaged over all pixels of a view, then summed over the views
  (:func:`normal_consistency`). The maps are drawn by a numpy z-buffer here, so the result is
  exact and reproducible and needs no OpenGL context.
* **NoW** face error: crop the scan to a sphere, align the prediction by landmark similarity
  (Umeyama, with scale), refine by rigid ICP, then scan-to-mesh distances in millimetres
  (:func:`now_face_error`); NoW's own crop sphere from the scan's landmarks is
  :func:`now_mask`.
* **Stray surface**: the share of 10,000 area samples of the prediction farther than 5 cm
  from the GT surface after rigid ICP (:func:`stray_surface`).
* **Creases**: the share of a mesh's edge length whose dihedral angle exceeds 60 degrees,
  vertices at the same position merged first (:func:`crease_share`).
* **Normal error per view**: :func:`view_breakdown` of the per-view errors (the sides, 90 +
  270, summed apart); :func:`normal_error_fixed` is the ICON error with ICON's fixed cameras
  (the calib's NDC square) instead of the GT's bounding box.

Distances are exact point-to-triangle distances (libigl's AABB tree), never vertex-nearest.
Frames follow :mod:`avatar.geometry.frames`: world metres, +Y up, the body facing +Z.

Every public function checks its inputs and raises :class:`ValueError` naming the problem
(empty mesh, non-finite vertices, face indices out of range, wrong shapes); results are finite.
"""

from __future__ import annotations

import numpy as np

from avatar.geometry.closest import MeshTree, closest_points
from avatar.geometry.mesh import as_mesh, as_points, face_areas, vertex_normals
from avatar.geometry.raster import pixel_raster

__all__ = [
    "sample_surface", "closest_points", "point_to_surface", "p2s", "chamfer", "icon_units",
    "fscore", "evaluate_shapes", "umeyama", "rigid_icp", "camera_from_bounds", "normal_map",
    "normal_consistency", "now_face_error", "stray_surface", "crease_share",
    "normal_error_fixed", "view_breakdown", "now_mask",
]


# --------------------------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------------------------

def _check_count(n, name: str = "n") -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"{name} must be a positive integer, got {n!r}")
    return int(n)


def _check_positive(x, name: str) -> float:
    try:
        x = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive finite number, got {x!r}") from None
    if not np.isfinite(x) or x <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {x!r}")
    return x


# --------------------------------------------------------------------------------------------
# sampling and distances
# --------------------------------------------------------------------------------------------

def sample_surface(vertices, faces, n: int, seed=0) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform random points on a triangle mesh.

    Each point picks a face with probability proportional to its area, then a uniform point
    in it (``b = (1 - sqrt(r1), sqrt(r1) (1 - r2), sqrt(r1) r2)``).

    Parameters
    ----------
    vertices : (V, 3) array_like of float
        Vertex positions (any length unit; the points are in the same unit).
    faces : (F, 3) array_like of int
        Triangles as vertex indices.
    n : int
        Number of points, >= 1.
    seed : int or numpy.random.Generator
        Seed of :func:`numpy.random.default_rng`; the same seed gives the same points.

    Returns
    -------
    points : (n, 3) ndarray of float64
        The samples, in the unit of ``vertices``.
    face_index : (n,) ndarray of int64
        The face each sample lies on.

    Raises
    ------
    ValueError
        Invalid mesh, ``n`` < 1, or a mesh of zero surface area.
    """
    v, f = as_mesh(vertices, faces)
    n = _check_count(n)
    areas = face_areas(v, f)
    cdf = np.cumsum(areas)
    total = cdf[-1]
    if not total > 0:
        raise ValueError("mesh has zero surface area: every face is degenerate")
    rng = np.random.default_rng(seed)
    face = np.searchsorted(cdf, rng.random(n) * total, side="right")
    face = np.minimum(face, len(f) - 1).astype(np.int64)
    r1, r2 = rng.random((2, n))
    s = np.sqrt(r1)
    bary = np.stack((1.0 - s, s * (1.0 - r2), s * r2), axis=1)
    points = np.einsum("nk,nkd->nd", bary, v[f[face]])
    return points, face


def point_to_surface(points, vertices, faces) -> np.ndarray:
    """(n,) float64 exact distance from each of (n, 3) ``points`` to the surface of the mesh
    ``vertices`` (V, 3), ``faces`` (F, 3): the nearest point of any triangle, not the nearest
    vertex, in the mesh's unit (:func:`avatar.geometry.closest.closest_points`)."""
    return closest_points(points, vertices, faces)[0]


def p2s(pred_v, pred_f, gt_v, gt_f, n: int = 1000, seed=0) -> float:
    """ICON point-to-surface distance.

    Parameters
    ----------
    pred_v : (V, 3) array_like of float
        Predicted mesh vertices. pred_f : (F, 3) array_like of int.
    gt_v : (V', 3) array_like of float
        Ground-truth mesh vertices, same unit and frame. gt_f : (F', 3) array_like of int.
    n : int
        Number of area-uniform samples on the ground truth.
    seed : int
        Seed of the samples.

    Returns
    -------
    float
        Mean distance from the ``n`` ground-truth samples to the predicted surface, in the
        meshes' unit (ICON multiplies metres by 100 -- see :func:`icon_units`).
    """
    pred_v, pred_f = as_mesh(pred_v, pred_f, "predicted mesh")
    gt_v, gt_f = as_mesh(gt_v, gt_f, "ground-truth mesh")
    pts, _ = sample_surface(gt_v, gt_f, n, seed)
    return float(MeshTree(pred_v, pred_f).closest(pts)[0].mean())


def chamfer(pred_v, pred_f, gt_v, gt_f, n: int = 1000, seed=0) -> float:
    """ICON Chamfer distance: the mean of both point-to-surface directions.

    Parameters
    ----------
    pred_v, pred_f, gt_v, gt_f :
        As in :func:`p2s`.
    n : int
        Number of samples on *each* mesh (both use ``seed``).
    seed : int

    Returns
    -------
    float
        ``(p2s(pred, gt) + mean distance of n prediction samples to the GT surface) / 2``,
        in the meshes' unit.
    """
    pred_v, pred_f = as_mesh(pred_v, pred_f, "predicted mesh")
    gt_v, gt_f = as_mesh(gt_v, gt_f, "ground-truth mesh")
    forward = p2s(pred_v, pred_f, gt_v, gt_f, n, seed)
    pts, _ = sample_surface(pred_v, pred_f, n, seed)
    reverse = float(MeshTree(gt_v, gt_f).closest(pts)[0].mean())
    return 0.5 * (forward + reverse)


def icon_units(value_m, scale):
    """Convert a distance in metres into ICON's reported "cm".

    ICON (and the PIFu / PaMIR / ECON tables that copy its protocol) scales every subject by a
    per-subject factor so that it has a fixed height, then prints ``100 *`` the distance in that
    scaled space and calls it centimetres. Distances are 1-homogeneous in a uniform scaling of
    both meshes (the area-uniform samples scale with them), so the reported number equals
    ``100 * scale * value_m`` exactly.

    Parameters
    ----------
    value_m : float or ndarray
        Distance(s) in metres between the unscaled meshes.
    scale : float
        The factor applied to both meshes, e.g. ``height_m / gt_height``.

    Returns
    -------
    float or ndarray
        ``100 * scale * value_m`` ("icon units").
    """
    factor = 100.0 * float(scale)
    if np.ndim(value_m) == 0:
        return factor * float(value_m)
    return factor * np.asarray(value_m, np.float64)


def fscore(d_pred_to_gt, d_gt_to_pred, threshold: float) -> tuple[float, float, float]:
    """F-score of two sample sets at a distance threshold.

    Parameters
    ----------
    d_pred_to_gt : (n,) array_like of float
        Distances of samples on the prediction to the GT surface (precision side).
    d_gt_to_pred : (m,) array_like of float
        Distances of samples on the GT to the predicted surface (recall side).
    threshold : float
        Distance under which a sample counts as matched (same unit), > 0.

    Returns
    -------
    fscore, precision, recall : float
        Precision = fraction of prediction samples within ``threshold``; recall = fraction of
        GT samples within it; F = their harmonic mean (0 where both are 0).
    """
    threshold = _check_positive(threshold, "threshold")
    dp = np.asarray(d_pred_to_gt, np.float64)
    dg = np.asarray(d_gt_to_pred, np.float64)
    if dp.size == 0 or dg.size == 0:
        raise ValueError("fscore needs at least one distance on each side")
    precision = float((dp <= threshold).mean())
    recall = float((dg <= threshold).mean())
    total = precision + recall
    return (2.0 * precision * recall / total if total > 0 else 0.0), precision, recall


def evaluate_shapes(pred_v, pred_f, gt_v, gt_f, n: int = 1000, seed=0, height_m: float = 1.8,
                    align: str | None = "icp", fscore_threshold_m: float = 0.01,
                    icp_iterations: int = 30) -> dict:
    """ICON shape metrics in true centimetres and in ICON units, raw and after rigid ICP.

    Parameters
    ----------
    pred_v : (V, 3) array_like of float
        Predicted mesh, metres, world frame. pred_f : (F, 3) array_like of int.
    gt_v : (V', 3) array_like of float
        Ground-truth mesh, metres, same frame. gt_f : (F', 3) array_like of int.
    n : int
        Samples on each surface (ICON: 1000).
    seed : int
        Seed of the samples; both meshes use it.
    height_m : float
        ICON's normalised subject height: the ICON-unit factor is ``height_m / H`` with ``H``
        the GT's Y extent (metres).
    align : {"icp", None}
        ``"icp"``: also report every metric after :func:`rigid_icp` of the prediction to the
        GT (rotation + translation, no scale), under keys ending ``_icp``.
    fscore_threshold_m : float
        F-score distance threshold in metres (1 cm).
    icp_iterations : int
        ICP iterations.

    Returns
    -------
    dict
        ``p2s_cm``, ``chamfer_cm`` : float, true centimetres.
        ``p2s_icon``, ``chamfer_icon`` : float, ICON units (see :func:`icon_units`).
        ``fscore``, ``precision``, ``recall`` : float in [0, 1] at ``fscore_threshold_cm``.
        ``icon_scale`` : float, ``height_m / H``. ``gt_height_m`` : float, ``H``.
        With ``align="icp"``: ``p2s_cm_icp``, ``chamfer_cm_icp``, ``p2s_icon_icp``,
        ``chamfer_icon_icp``, ``fscore_icp``, ``precision_icp``, ``recall_icp`` and the
        transform ``icp_rotation`` (3, 3), ``icp_translation`` (3,) metres, mapping the
        prediction onto the GT: ``x -> R x + t``.

    Raises
    ------
    ValueError
        Invalid meshes, a GT of zero height, an unknown ``align``.
    """
    pred_v, pred_f = as_mesh(pred_v, pred_f, "predicted mesh")
    gt_v, gt_f = as_mesh(gt_v, gt_f, "ground-truth mesh")
    n = _check_count(n)
    height_m = _check_positive(height_m, "height_m")
    threshold = _check_positive(fscore_threshold_m, "fscore_threshold_m")
    if align not in ("icp", None):
        raise ValueError(f"align must be 'icp' or None, got {align!r}")
    gt_height = float(np.ptp(gt_v[:, 1]))
    if not gt_height > 0:
        raise ValueError("ground-truth mesh has zero height (Y extent): ICON units are undefined")
    k = height_m / gt_height

    gt_pts, _ = sample_surface(gt_v, gt_f, n, seed)
    pred_pts, _ = sample_surface(pred_v, pred_f, n, seed)
    gt_surf = MeshTree(gt_v, gt_f)
    d_gt2pred = MeshTree(pred_v, pred_f).closest(gt_pts)[0]
    d_pred2gt = gt_surf.closest(pred_pts)[0]

    def block(dg, dp, suffix):
        p2s_m = float(dg.mean())
        ch_m = 0.5 * (p2s_m + float(dp.mean()))
        f, prec, rec = fscore(dp, dg, threshold)
        return {f"p2s_cm{suffix}": 100.0 * p2s_m, f"chamfer_cm{suffix}": 100.0 * ch_m,
                f"p2s_icon{suffix}": icon_units(p2s_m, k),
                f"chamfer_icon{suffix}": icon_units(ch_m, k),
                f"fscore{suffix}": f, f"precision{suffix}": prec, f"recall{suffix}": rec}

    out = block(d_gt2pred, d_pred2gt, "")
    out.update(icon_scale=k, gt_height_m=gt_height, fscore_threshold_cm=100.0 * threshold)
    if align == "icp":
        R, t = _icp(pred_pts, gt_surf, _check_count(icp_iterations, "icp_iterations"))
        moved_v = pred_v @ R.T + t
        # The transformed samples are exactly samples of the transformed mesh (affine map).
        d_gt2pred_a = MeshTree(np.ascontiguousarray(moved_v), pred_f).closest(gt_pts)[0]
        d_pred2gt_a = gt_surf.closest(pred_pts @ R.T + t)[0]
        out.update(block(d_gt2pred_a, d_pred2gt_a, "_icp"))
        out.update(icp_rotation=R, icp_translation=t)
    return out


# --------------------------------------------------------------------------------------------
# alignment
# --------------------------------------------------------------------------------------------

def umeyama(src, dst, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity (or rigid) transform between corresponding points (Umeyama 1991).

    Minimises ``sum_i || dst_i - (s R src_i + t) ||^2`` over rotations ``R`` (det +1), ``t``
    and, with ``with_scale``, ``s > 0``.

    Parameters
    ----------
    src : (k, 3) array_like of float
        Source points.
    dst : (k, 3) array_like of float
        Corresponding target points (row i matches row i).
    with_scale : bool
        Estimate the scale; False fixes ``s = 1`` (rigid).

    Returns
    -------
    s : float
        Scale (1.0 when ``with_scale`` is False or the source has no spread).
    R : (3, 3) ndarray of float64
        Rotation.
    t : (3,) ndarray of float64
        Translation, in the unit of ``dst``.

    Notes
    -----
    The solution is unique for >= 3 non-collinear points. With no spread in ``src`` (all points
    equal, or one point) the rotation and scale are undetermined: ``R = I``, ``s = 1`` and ``t``
    moves the source centroid onto the target centroid. Never returns NaN.
    """
    src = as_points(src, "src")
    dst = as_points(dst, "dst")
    if src.shape != dst.shape:
        raise ValueError(f"src and dst must have the same shape, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = float((xs * xs).sum() / len(src))
    tiny = (np.finfo(np.float64).eps * max(1.0, float(np.abs(src).max()))) ** 2
    if var_s <= tiny:
        return 1.0, np.eye(3), mu_d - mu_s
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = (U * S) @ Vt
    s = float((D * S).sum() / var_s) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def _icp(src: np.ndarray, surf: MeshTree, iterations: int, tol: float = 1e-12):
    R, t = np.eye(3), np.zeros(3)
    span = max(1.0, float(np.abs(src).max()))
    for _ in range(iterations):
        cur = src @ R.T + t
        _, _, target = surf.closest(cur)
        _, Rs, ts = umeyama(cur, target, with_scale=False)
        R, t = Rs @ R, Rs @ t + ts
        if np.abs(Rs - np.eye(3)).max() < tol and np.abs(ts).max() < tol * span:
            break
    # Re-orthonormalise the accumulated product (round-off only).
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    return R, t


def rigid_icp(src_points, dst_vertices, dst_faces, iterations: int = 30
              ) -> tuple[np.ndarray, np.ndarray]:
    """Rigid point-to-surface ICP: move points onto a mesh by rotation and translation.

    Each iteration pairs every moved point with its exact closest point on the mesh and solves
    the rigid Procrustes problem (:func:`umeyama` without scale); it stops after
    ``iterations`` or when the update is below round-off. Deterministic.

    Parameters
    ----------
    src_points : (m, 3) array_like of float
        Points to align (e.g. area samples of a predicted surface).
    dst_vertices : (V, 3) array_like of float
        Target mesh vertices, same unit. dst_faces : (F, 3) array_like of int.
    iterations : int
        Maximum number of iterations (>= 1).

    Returns
    -------
    R : (3, 3) ndarray of float64
        Rotation.
    t : (3,) ndarray of float64
        Translation; ``src_points @ R.T + t`` is the aligned point set.

    Notes
    -----
    Without spread in the points (all equal) the rotation is the identity and ``t`` moves
    the point onto its closest surface point. Point-to-point ICP finds a local optimum: start
    it near the answer (e.g. after a landmark alignment).
    """
    src = as_points(src_points, "src_points")
    v, f = as_mesh(dst_vertices, dst_faces, "target mesh")
    return _icp(src, MeshTree(v, f), _check_count(iterations, "iterations"))


# --------------------------------------------------------------------------------------------
# normal maps
# --------------------------------------------------------------------------------------------

def camera_from_bounds(vertices, margin: float = 1.05) -> tuple[np.ndarray, float]:
    """Orthographic framing that shows a mesh whole from any yaw about +Y.

    Parameters
    ----------
    vertices : (V, 3) array_like of float
        Metres, world frame (usually the ground truth's).
    margin : float
        Factor on the half size (>= 1 leaves a border).

    Returns
    -------
    centre : (3,) ndarray
        The bounding-box centre (metres), the point every view looks at.
    mag : float
        Half the (square) view's width and height, metres: ``margin * max(half Y extent,
        half diagonal of the XZ box)``.
    """
    v = as_points(vertices, "vertices")
    lo, hi = v.min(axis=0), v.max(axis=0)
    half = 0.5 * (hi - lo)
    mag = _check_positive(margin, "margin") * max(half[1], float(np.hypot(half[0], half[2])))
    if not mag > 0:
        raise ValueError("bounding box is degenerate (a single point): no camera can frame it")
    return 0.5 * (lo + hi), float(mag)


def _check_size(size) -> tuple[int, int]:
    if isinstance(size, (int, np.integer)) and not isinstance(size, bool):
        w = h = int(size)
    else:
        try:
            w, h = (int(s) for s in size)
        except (TypeError, ValueError):
            raise ValueError(f"size must be an int or (width, height), got {size!r}") from None
    if w < 1 or h < 1 or w * h > 1 << 24:
        raise ValueError(f"size must be between 1 and 4096 x 4096 pixels, got {size!r}")
    return w, h


def _normal_map(v, f, vn, w, h, view, xmag, ymag, frame):
    rot = view[:3, :3]
    cam = (v - view[:3, 3]) @ rot  # camera coordinates (looking down -Z)
    xy = np.stack(((cam[:, 0] / xmag + 1.0) * (0.5 * w), (1.0 - cam[:, 1] / ymag) * (0.5 * h)),
                  axis=1)
    face, bary = pixel_raster(xy, f, w, h, depth=-cam[:, 2])
    colour = np.zeros((w * h, 3))
    hit = face >= 0
    nrm = np.einsum("nk,nkd->nd", bary[hit], vn[f[face[hit]]])
    if frame == "camera":
        nrm = nrm @ rot
    length = np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = np.divide(nrm, length, out=np.zeros_like(nrm), where=length > 0)
    colour[hit] = 0.5 * (nrm + 1.0)
    return colour.reshape(h, w, 3), hit.reshape(h, w)


def normal_map(vertices, faces, *, size=512, view: np.ndarray, xmag: float,
               ymag: float | None = None, frame: str = "world") -> tuple[np.ndarray, np.ndarray]:
    """Orthographic normal map of a mesh (numpy z-buffer, exact and GL-free).

    Parameters
    ----------
    vertices : (V, 3) array_like of float
        Metres, world frame. faces : (F, 3) array_like of int.
    size : int or (int, int)
        Square side, or (width, height), in pixels.
    view : (4, 4) array_like
        Camera -> world pose, camera looking down its -Z (as :func:`avatar.render.look_from`
        and :meth:`avatar.render.Renderer.render`).
    xmag, ymag : float
        Half the view's width and height in metres (``ymag`` defaults to ``xmag``).
    frame : {"world", "camera"}
        Frame of the normals coloured: world axes (default) or the camera's.

    Returns
    -------
    colour : (H, W, 3) ndarray of float64
        ``(n + 1) / 2`` per covered pixel centre, ``n`` the area-weighted vertex normals
        interpolated barycentrically and renormalised; 0 on the background.
    mask : (H, W) ndarray of bool
        Pixels the mesh covers.
    """
    v, f = as_mesh(vertices, faces)
    w, h = _check_size(size)
    view = np.asarray(view, np.float64)
    if view.shape != (4, 4) or not np.isfinite(view).all():
        raise ValueError(f"view must be a finite (4, 4) matrix, got shape {view.shape}")
    xmag = _check_positive(xmag, "xmag")
    ymag = xmag if ymag is None else _check_positive(ymag, "ymag")
    if frame not in ("world", "camera"):
        raise ValueError(f"frame must be 'world' or 'camera', got {frame!r}")
    return _normal_map(v, f, vertex_normals(v, f).astype(np.float64), w, h, view, xmag, ymag, frame)


def normal_consistency(pred_v, pred_f, gt_v, gt_f, size=512, views=(0, 90, 180, 270),
                       frame: str = "world", margin: float = 1.05
                       ) -> tuple[float, np.ndarray]:
    """ICON normal error between two meshes' normal maps.

    Both meshes are drawn with the same orthographic cameras: looking at the GT bounding-box
    centre from each yaw of ``views`` about +Y (0: from +Z, the front; 90: from +X), square,
    half size from :func:`camera_from_bounds` of the GT. Colours are ``(n + 1) / 2`` of unit
    normals in ``frame``; the background is colour 0 in both, so a part present in only one
    mesh counts as error.

    Parameters
    ----------
    pred_v : (V, 3) array_like of float
        Predicted mesh, metres, world frame. pred_f : (F, 3) array_like of int.
    gt_v : (V', 3) array_like of float
        Ground truth, same frame. gt_f : (F', 3) array_like of int.
    size : int or (int, int)
        Image size in pixels (ICON: 512).
    views : sequence of float
        Yaw angles in degrees.
    frame : {"world", "camera"}
        Normal frame (the squared difference is the same wherever both meshes cover a pixel,
        since a rotation keeps distances; only one-sided pixels differ).
    margin : float
        Border factor of the framing.

    Returns
    -------
    total : float
        Sum over the views of the per-view error (ICON's number).
    per_view : (len(views),) ndarray of float64
        Per view: the squared colour difference summed over RGB, averaged over all H x W
        pixels; each lies in [0, 3].

    Notes
    -----
    Symmetric in (pred, gt) only when both meshes have the same bounding box, because the
    cameras come from the GT's.
    """
    pred_v, pred_f = as_mesh(pred_v, pred_f, "predicted mesh")
    gt_v, gt_f = as_mesh(gt_v, gt_f, "ground-truth mesh")
    w, h = _check_size(size)
    if frame not in ("world", "camera"):
        raise ValueError(f"frame must be 'world' or 'camera', got {frame!r}")
    yaws = _check_yaws(views)
    centre, mag = camera_from_bounds(gt_v, margin)
    xmag = ymag = mag
    if w != h:  # keep square pixels: widen the shorter side
        xmag, ymag = (mag * w / h, mag) if w > h else (mag, mag * h / w)
    per_view = _normal_views(pred_v, pred_f, gt_v, gt_f, centre, xmag, ymag, 1.0 + 2.0 * mag,
                             yaws, w, h, frame)
    return float(per_view.sum()), per_view


def _check_yaws(views) -> np.ndarray:
    """(N,) float64 yaw angles in degrees from a non-empty sequence of finite numbers.

    Raises:
        ValueError: not numbers, empty or not finite.
    """
    try:
        yaws = np.asarray(views, np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"views must be a sequence of yaw angles in degrees, got {views!r}") \
            from None
    if len(yaws) == 0 or not np.isfinite(yaws).all():
        raise ValueError(f"views must be a non-empty sequence of finite angles, got {views!r}")
    return yaws


def _normal_views(pred_v, pred_f, gt_v, gt_f, centre, xmag, ymag, distance, yaws, w, h, frame
                  ) -> np.ndarray:
    """(len(yaws),) per-view normal error: both meshes' normal maps (w x h) from the
    orthographic cameras looking at ``centre`` from each yaw at ``distance``, half sizes
    ``xmag`` / ``ymag``; the squared colour difference summed over RGB, averaged over pixels."""
    from avatar.render import look_from

    pred_n = vertex_normals(pred_v, pred_f).astype(np.float64)
    gt_n = vertex_normals(gt_v, gt_f).astype(np.float64)
    per_view = np.empty(len(yaws))
    for i, yaw in enumerate(yaws):
        pose = look_from(centre, float(yaw), distance=distance)
        a, _ = _normal_map(pred_v, pred_f, pred_n, w, h, pose, xmag, ymag, frame)
        b, _ = _normal_map(gt_v, gt_f, gt_n, w, h, pose, xmag, ymag, frame)
        per_view[i] = float(((a - b) ** 2).sum(axis=2).mean())
    return per_view


# --------------------------------------------------------------------------------------------
# NoW
# --------------------------------------------------------------------------------------------

def now_face_error(pred_v, pred_f, gt_v, gt_f, pred_landmarks, gt_landmarks,
                   crop_radius: float = 0.095, crop_centre=None, icp_iterations: int = 30
                   ) -> dict:
    """NoW-style scan-to-mesh face error.

    1. Crop the GT scan: keep its vertices within ``crop_radius`` of ``crop_centre``.
    2. Align the prediction to the GT by the similarity (with scale) that best maps
       ``pred_landmarks`` onto ``gt_landmarks`` (:func:`umeyama`).
    3. Refine by rigid ICP: the cropped scan points are moved onto the aligned predicted
       surface (:func:`rigid_icp`), and the inverse motion is applied to the prediction.
    4. Distances from the cropped scan vertices to the aligned predicted surface.

    Parameters
    ----------
    pred_v : (V, 3) array_like of float
        Predicted mesh, any unit and frame. pred_f : (F, 3) array_like of int.
    gt_v : (V', 3) array_like of float
        Ground-truth scan, metres. gt_f : (F', 3) array_like of int (validated; the scan is
        used as points).
    pred_landmarks : (k, 3) array_like of float
        Landmarks on the prediction, in its unit and frame, k >= 3.
    gt_landmarks : (k, 3) array_like of float
        The same landmarks on the scan, metres.
    crop_radius : float
        Crop sphere radius, metres.
    crop_centre : (3,) array_like of float, optional
        Crop sphere centre, metres; default the mean of ``gt_landmarks``.
    icp_iterations : int
        ICP iterations.

    Returns
    -------
    dict
        ``median_mm``, ``mean_mm``, ``std_mm`` : float, millimetres.
        ``distances_mm`` : (m,) ndarray, per cropped scan vertex.
        ``n_points`` : int, m.
        ``scale`` : float, ``rotation`` : (3, 3), ``translation`` : (3,) metres -- the final
        transform of the prediction into the scan frame: ``x -> scale * rotation @ x +
        translation``.

    Raises
    ------
    ValueError
        Invalid meshes or landmarks, or no scan vertex inside the crop sphere.
    """
    pred_v, pred_f = as_mesh(pred_v, pred_f, "predicted mesh")
    gt_v, gt_f = as_mesh(gt_v, gt_f, "ground-truth scan")
    pl = as_points(pred_landmarks, "pred_landmarks", min_count=3)
    gl = as_points(gt_landmarks, "gt_landmarks", min_count=3)
    if pl.shape != gl.shape:
        raise ValueError(f"pred_landmarks and gt_landmarks must have the same shape, got "
                         f"{pl.shape} and {gl.shape}")
    radius = _check_positive(crop_radius, "crop_radius")
    if crop_centre is None:
        centre = gl.mean(axis=0)
    else:
        centre = np.asarray(crop_centre, np.float64)
        if centre.shape != (3,) or not np.isfinite(centre).all():
            raise ValueError(f"crop_centre must be a finite (3,) point, got {crop_centre!r}")
    iterations = _check_count(icp_iterations, "icp_iterations")
    scan = gt_v[np.linalg.norm(gt_v - centre, axis=1) <= radius]
    if len(scan) == 0:
        raise ValueError(f"no ground-truth scan vertex lies within crop_radius={radius} m of "
                         f"the crop centre {centre.tolist()}")
    s, R, t = umeyama(pl, gl, with_scale=True)
    if not s > 0:
        raise ValueError("landmark alignment collapsed the prediction (scale 0): the GT "
                         "landmarks are all equal")
    aligned = np.ascontiguousarray(s * pred_v @ R.T + t)
    Ri, ti = _icp(scan, MeshTree(aligned, pred_f), iterations)
    # The scan moved by (Ri, ti) onto the prediction; move the prediction by the inverse.
    R_final = Ri.T @ R
    t_final = Ri.T @ (t - ti)
    final_v = np.ascontiguousarray(s * pred_v @ R_final.T + t_final)
    d_mm = 1000.0 * MeshTree(final_v, pred_f).closest(scan)[0]
    return {"median_mm": float(np.median(d_mm)), "mean_mm": float(d_mm.mean()),
            "std_mm": float(d_mm.std()), "distances_mm": d_mm, "n_points": int(len(scan)),
            "scale": float(s), "rotation": R_final, "translation": t_final}


# --------------------------------------------------------------------------------------------
# measures of the avatar's surface itself: stray surface, creases, normal error per view
# --------------------------------------------------------------------------------------------

def stray_surface(pred_v, pred_f, gt_v, gt_f, n: int = 10_000, threshold: float = 0.05,
                  seed=0, icp_iterations: int = 30) -> dict:
    """Share of the predicted surface lying far from the ground truth after rigid alignment.

    ``n`` area-uniform samples of the prediction (:func:`sample_surface`) are aligned to the
    GT surface by rigid ICP (:func:`rigid_icp`: rotation and translation, no scale); the
    measure is the fraction of the aligned samples farther than ``threshold`` from the GT
    surface (exact point-to-triangle distances): surface the avatar has where the person has
    none (floating sheets, webbing between the legs, a skirt where there are trousers).

    Parameters
    ----------
    pred_v : (V, 3) array_like of float
        Predicted mesh, same unit and frame as the GT. pred_f : (F, 3) array_like of int.
    gt_v : (V', 3) array_like of float
        Ground truth. gt_f : (F', 3) array_like of int.
    n : int
        Samples on the prediction (10,000).
    threshold : float
        Distance beyond which a sample is stray, in the meshes' unit (0.05 = 5 cm in metres).
    seed : int
        Seed of the samples.
    icp_iterations : int
        ICP iterations (>= 1).

    Returns
    -------
    dict
        ``share`` : float in [0, 1]; ``n`` : int; ``threshold`` : float;
        ``mean_distance`` : float, mean aligned sample distance (mesh unit);
        ``rotation`` (3, 3), ``translation`` (3,): the alignment ``x -> R x + t``.
    """
    pred_v, pred_f = as_mesh(pred_v, pred_f, "predicted mesh")
    gt_v, gt_f = as_mesh(gt_v, gt_f, "ground-truth mesh")
    n = _check_count(n)
    threshold = _check_positive(threshold, "threshold")
    pts, _ = sample_surface(pred_v, pred_f, n, seed)
    gt = MeshTree(gt_v, gt_f)
    R, t = _icp(pts, gt, _check_count(icp_iterations, "icp_iterations"))
    d = gt.closest(pts @ R.T + t)[0]
    return {"share": float((d > threshold).mean()), "n": n, "threshold": threshold,
            "mean_distance": float(d.mean()), "rotation": R, "translation": t}


def crease_share(vertices, faces, angle_degrees: float = 60.0) -> dict:
    """Share of a mesh's edge length along sharp creases.

    Vertices at exactly the same position are merged first (a mesh split at UV seams, as
    glTF stores it, becomes one surface again). Over the edges shared by exactly two faces,
    the dihedral angle is the angle between the two faces' unit normals (0 on a flat
    surface, 180 degrees on a knife-edge fold); the measure is the summed length of the
    edges whose angle exceeds ``angle_degrees`` over the summed length of all such edges.
    Boundary edges, non-manifold edges and edges of zero-area faces have no dihedral angle
    and are counted apart.

    Parameters
    ----------
    vertices : (V, 3) array_like of float
        Any unit (the share has none). faces : (F, 3) array_like of int.
    angle_degrees : float
        Threshold in (0, 180).

    Returns
    -------
    dict
        ``share`` : float in [0, 1]; ``crease_length``, ``total_length`` : float (mesh unit);
        ``edges`` (interior edges measured), ``crease_edges``, ``boundary_edges``,
        ``non_manifold_edges``, ``merged_vertices`` : int.
    """
    v, f = as_mesh(vertices, faces)
    angle = _check_positive(angle_degrees, "angle_degrees")
    if angle >= 180.0:
        raise ValueError(f"angle_degrees must be below 180, got {angle_degrees!r}")
    uniq, inverse = np.unique(v, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    f = inverse[f]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    v = uniq
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    norm = np.linalg.norm(cross, axis=1)
    ok_face = norm > 0
    normal = cross / np.where(ok_face, norm, 1.0)[:, None]
    a = np.concatenate((f[:, 0], f[:, 1], f[:, 2]))
    b = np.concatenate((f[:, 1], f[:, 2], f[:, 0]))
    face = np.tile(np.arange(len(f)), 3)
    key = np.minimum(a, b) * np.int64(len(v)) + np.maximum(a, b)
    order = np.argsort(key, kind="stable")
    _, start, count = np.unique(key[order], return_index=True, return_counts=True)
    two = start[count == 2]
    fa, fb = face[order[two]], face[order[two + 1]]
    ea, eb = a[order[two]], b[order[two]]
    valid = ok_face[fa] & ok_face[fb]
    cos = np.clip(np.einsum("ij,ij->i", normal[fa[valid]], normal[fb[valid]]), -1.0, 1.0)
    length = np.linalg.norm(v[ea[valid]] - v[eb[valid]], axis=1)
    sharp = cos < np.cos(np.radians(angle))
    total = float(length.sum())
    crease = float(length[sharp].sum())
    return {"share": crease / total if total > 0 else 0.0, "crease_length": crease,
            "total_length": total, "edges": int(valid.sum()), "crease_edges": int(sharp.sum()),
            "boundary_edges": int((count == 1).sum()), "non_manifold_edges": int((count > 2).sum()),
            "merged_vertices": int(len(vertices) - len(uniq))}


def normal_error_fixed(pred_v, pred_f, gt_v, gt_f, centre=(0.0, 0.0, 0.0), mag: float = 1.0,
                       size=512, views=(0, 90, 180, 270), frame: str = "world"
                       ) -> tuple[float, np.ndarray]:
    """The ICON normal error with fixed cameras, as ICON's ``Evaluator`` renders it.

    Like :func:`normal_consistency`, but every view looks at ``centre`` with half size ``mag``
    instead of framing the GT's bounding box. In ICON's normalised device coordinates (the
    calib's projection, :mod:`avatar.eval.icon_layout`) the cameras are ``centre = 0``,
    ``mag = 1``: the square [-1, 1]^2 at 512 x 512, from +Z, +X, -Z and -X.

    Parameters
    ----------
    pred_v, pred_f, gt_v, gt_f :
        Meshes in the same frame (+Y up); any unit, ``centre`` and ``mag`` in it.
    centre : (3,) array_like of float
        The point every camera looks at.
    mag : float
        Half the square view's side.
    size, views, frame :
        As :func:`normal_consistency`.

    Returns
    -------
    total : float
        Sum over the views of the per-view error.
    per_view : (len(views),) ndarray
        Per view: squared colour difference summed over RGB, averaged over all pixels.
    """
    pred_v, pred_f = as_mesh(pred_v, pred_f, "predicted mesh")
    gt_v, gt_f = as_mesh(gt_v, gt_f, "ground-truth mesh")
    w, h = _check_size(size)
    if w != h:
        raise ValueError(f"normal_error_fixed needs a square image, got {size!r}")
    mag = _check_positive(mag, "mag")
    c = np.asarray(centre, np.float64)
    if c.shape != (3,) or not np.isfinite(c).all():
        raise ValueError(f"centre must be a finite (3,) point, got {centre!r}")
    if frame not in ("world", "camera"):
        raise ValueError(f"frame must be 'world' or 'camera', got {frame!r}")
    yaws = _check_yaws(views)
    span = float(max(np.abs(pred_v - c).max(), np.abs(gt_v - c).max(), mag))
    per_view = _normal_views(pred_v, pred_f, gt_v, gt_f, c, mag, mag, 1.0 + 2.0 * span, yaws,
                             w, h, frame)
    return float(per_view.sum()), per_view


def view_breakdown(per_view, views=(0, 90, 180, 270)) -> dict:
    """Per-view normal errors by yaw, with the sides (90 + 270) and front + back (0 + 180)
    summed apart: ``{"by_view": {"0": e0, ...}, "side": e90 + e270, "front_back": e0 +
    e180, "total": sum}`` (a sum is None when one of its views was not rendered)."""
    e = np.asarray(per_view, np.float64).reshape(-1)
    yaws = [float(x) % 360.0 for x in np.asarray(views, np.float64).reshape(-1)]
    if len(e) != len(yaws):
        raise ValueError(f"{len(e)} errors for {len(yaws)} views")
    by = {f"{y:g}": float(x) for y, x in zip(yaws, e)}

    def pair(p, q):
        return by[f"{p:g}"] + by[f"{q:g}"] if f"{p:g}" in by and f"{q:g}" in by else None

    return {"by_view": by, "side": pair(90.0, 270.0), "front_back": pair(0.0, 180.0),
            "total": float(e.sum())}


def now_mask(landmarks) -> tuple[np.ndarray, float]:
    """NoW's face crop: the sphere its evaluation keeps of a scan, from the scan's 7 landmarks.

    With the landmarks in NoW's order (right eye outer, right eye inner, left eye inner, left
    eye outer, nose bottom, right and left mouth corner): the centre is the nose bottom moved
    30% of the way to the midpoint of the inner eye corners; the radius is 1.4 times the mean
    of the outer-eye-corner distance and the nose length (that midpoint to the nose bottom).

    Parameters
    ----------
    landmarks : (7, 3) array_like of float
        The scan's landmarks, any unit.

    Returns
    -------
    centre : (3,) ndarray; radius : float (the landmarks' unit).
    """
    lm = as_points(landmarks, "landmarks", min_count=7)
    if len(lm) != 7:
        raise ValueError(f"NoW's crop needs its 7 landmarks, got {len(lm)}")
    nose_bottom = lm[4]
    bridge = 0.5 * (lm[1] + lm[2])
    centre = nose_bottom + 0.3 * (bridge - nose_bottom)
    radius = 1.4 * 0.5 * (float(np.linalg.norm(lm[0] - lm[3]))
                          + float(np.linalg.norm(bridge - nose_bottom)))
    if not radius > 0:
        raise ValueError("the landmarks coincide: NoW's crop radius is 0")
    return centre, radius

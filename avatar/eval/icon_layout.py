"""ICON's render layout: the views ICON, ECON and SIFU are scored on, read (and written).

ICON's data generation (``scripts/render_single.py``) renders every THuman2.0 scan into::

    <dataset>_<N>views/<id>/render/<deg:03d>.png   RGBA, 512 x 512, the alpha the silhouette
    <dataset>_<N>views/<id>/calib/<deg:03d>.txt    the orthographic projection (text matrix)

with ``deg`` in ``0, 360/N, ...`` (the test split uses 0, 120, 240). The calib text is 8 rows
of 4 numbers: a 4 x 4 extrinsic ``[R | -R c; 0 0 0 1]`` (``R`` the turn about +Y by ``deg``, ``c``
the scan's centre) over a 4 x 4 intrinsic ``diag(k, -k, k, 1)`` with
``k = scale / ortho_ratio / (size / 2)`` (``scale = 1.8 / scan height``, ``ortho_ratio = 0.4``
at 512 px); the projection is ``intrinsic @ extrinsic``. It maps the scan's vertices *as ICON's
loader holds them* (THuman2.0: metres x 100) to normalised device coordinates (NDC): x right
and y down in [-1, 1] over the image. ICON's ``Evaluator`` then flips y (y up), brings its
prediction into the same NDC space, and reports Chamfer and P2S as ``100 x`` the NDC distance
over 1000 surface samples, and the normal error from four fixed cameras covering the NDC
square [-1, 1]^2 (:func:`avatar.eval.metrics.normal_error_fixed`). The normal error follows
ICON's OpenGL ``Evaluator`` (its release with ``NormalRender``): colours ``(n + 1) / 2`` on a
black background, the per-view mean of the squared RGB difference, summed over the views 0,
90, 180, 270. (A later pytorch3d variant of ICON's evaluator composes the four views with
``make_grid`` on a grey background; its one-sided pixels weigh differently, so its numbers
are not this one's.)

A calib may also be given as the projection itself (4 x 4, or its top 3 x 4 rows).

Units: NDC per metre of the scan is ``ndc_per_unit(P) * loader_scale``; at ICON's defaults one
NDC unit is 102.4 cm of a subject scaled to 1.8 m, so ICON's "cm" is 1.024 cm of such a
subject (0.977 x the "cm at 1.8 m" of :func:`avatar.eval.metrics.icon_units`).
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["LayoutError", "CalibError", "ORTHO_RATIO", "THUMAN2_LOADER_SCALE", "parse_calib",
           "read_calib", "make_calib", "write_calib", "to_ndc", "from_ndc", "ndc_per_unit",
           "view_angles", "view_files", "read_render", "write_layout", "calib_centre"]

#: ICON's orthographic ratio at 512 px (``cam.ortho_ratio = 0.4 * (512 / size)``).
ORTHO_RATIO = 0.4
#: ICON's loader multiplies THuman2.0's metres by 100 before the calib applies.
THUMAN2_LOADER_SCALE = 100.0


class LayoutError(ValueError):
    """A render folder does not hold what ICON's layout needs (with what to do)."""


class CalibError(LayoutError):
    """A calib file is not a projection ICON's loader could use."""


def parse_calib(matrix) -> np.ndarray:
    """The (4, 4) projection of a calib matrix.

    Args:
        matrix: (8, 4) ICON's extrinsic over intrinsic (the projection is their product),
            (4, 4) or (3, 4) the projection itself.

    Returns:
        (4, 4) float64 ``P``: ``ndc = P[:3, :3] @ p + P[:3, 3]`` (y down, as ICON's loader).

    Raises:
        CalibError: another shape, non-finite numbers, or a projection that is not a uniform
            orthographic one (a rotation times one scale, up to the image's y flip).
    """
    m = np.asarray(matrix, np.float64)
    if m.ndim != 2 or m.shape not in ((8, 4), (4, 4), (3, 4)):
        raise CalibError(f"a calib must be 8x4 (ICON: extrinsic over intrinsic), 4x4 or 3x4 (the "
                         f"projection), got shape {m.shape}")
    if not np.isfinite(m).all():
        raise CalibError("the calib holds non-finite numbers")
    if m.shape == (8, 4):
        p = m[4:8] @ m[:4]
    elif m.shape == (4, 4):
        p = m.copy()
    else:
        p = np.vstack((m, [0.0, 0.0, 0.0, 1.0]))
    a = p[:3, :3]
    k = np.linalg.norm(a, axis=1)
    if not (k > 0).all():
        raise CalibError("the calib's projection is singular")
    r = a / k[:, None]
    if np.abs(k / k.mean() - 1).max() > 1e-4 or np.abs(r @ r.T - np.eye(3)).max() > 1e-4:
        raise CalibError(f"the calib is not a uniform orthographic projection (row scales "
                         f"{k.tolist()}); perspective or anisotropic calibs are not ICON's")
    return p


def read_calib(path: str | os.PathLike) -> np.ndarray:
    """:func:`parse_calib` of a calib text file (whitespace- or comma-separated numbers).

    Raises:
        LayoutError: the file is missing. CalibError: it is not a calib matrix.
    """
    path = Path(path)
    if not path.is_file():
        raise LayoutError(f"calib not found: {path} (ICON's layout has calib/<deg:03d>.txt "
                          "beside render/<deg:03d>.png)")
    try:
        rows = [[float(x) for x in re.split(r"[,\s]+", line.strip()) if x]
                for line in path.read_text(errors="replace").splitlines()
                if line.strip() and not line.lstrip().startswith("#")]
    except ValueError as exc:
        raise CalibError(f"{path} holds non-numbers: {exc}") from exc
    if not rows or len({len(r) for r in rows}) != 1:
        raise CalibError(f"{path} is not a matrix (rows of {sorted({len(r) for r in rows})} "
                         "numbers)")
    try:
        return parse_calib(np.array(rows))
    except CalibError as exc:
        raise CalibError(f"{path}: {exc}") from exc


def make_calib(centre, scale: float, angle_degrees: float, ortho_ratio: float = ORTHO_RATIO,
               size: int = 512) -> np.ndarray:
    """ICON's (8, 4) calib of one view (``opengl_util.load_calib``).

    Args:
        centre: (3,) the view's centre, in the loader's units (THuman2.0: cm).
        scale: ICON's ``scan_scale`` (1.8 / the scan's height in metres).
        angle_degrees: the turn of the scan about +Y.
        ortho_ratio: ICON's ``cam.ortho_ratio`` (loader units per pixel, over the scale).
        size: the render's side in pixels.
    """
    from avatar.eval.thuman import rotation_y

    r = rotation_y(angle_degrees)
    ext = np.eye(4)
    ext[:3, :3] = r
    ext[:3, 3] = -r @ np.asarray(centre, np.float64)
    k = scale / ortho_ratio / (size // 2)
    intr = np.diag([k, -k, k, 1.0])
    return np.vstack((ext, intr))


def calib_centre(file_vertices, loader_scale: float = THUMAN2_LOADER_SCALE):
    """ICON's view centre and scale for a scan: ((3,) the bounding-box centre in loader
    units, ``scan_scale`` = 1.8 / the height in file units)."""
    v = np.asarray(file_vertices, np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    return (lo + hi) / 2 * loader_scale, 1.8 / float(hi[1] - lo[1])


def write_calib(path: str | os.PathLike, calib) -> None:
    """Write a calib as ICON does (``np.savetxt``), atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    np.savetxt(tmp, np.asarray(calib, np.float64))
    os.replace(tmp, path)


def to_ndc(points, projection) -> np.ndarray:
    """(N, 3) points in the loader's units -> ICON's evaluation NDC (the projection, then y
    flipped: x right, y up, z toward the camera; a rotation and one scale, so outward faces
    stay outward)."""
    p = np.asarray(projection, np.float64)
    q = np.asarray(points, np.float64) @ p[:3, :3].T + p[:3, 3]
    q[:, 1] *= -1.0
    return q


def from_ndc(points, projection) -> np.ndarray:
    """The inverse of :func:`to_ndc`: (N, 3) NDC (y up) -> the loader's units."""
    p = np.asarray(projection, np.float64)
    q = np.asarray(points, np.float64).copy()
    q[:, 1] *= -1.0
    return np.linalg.solve(p[:3, :3], (q - p[:3, 3]).T).T


def ndc_per_unit(projection) -> float:
    """NDC units per loader unit (the projection's uniform scale)."""
    return float(np.linalg.norm(np.asarray(projection, np.float64)[0, :3]))


def view_files(root: str | os.PathLike, sid: str, degrees: int) -> tuple[Path, Path]:
    """(render PNG, calib) of one view: ``root/<id>/render/<deg:03d>.png`` and
    ``root/<id>/calib/<deg:03d>.txt`` (a file named without zero padding is found too)."""
    base = Path(root) / sid
    out = []
    for sub, ext in (("render", ".png"), ("calib", ".txt")):
        cands = [base / sub / f"{degrees:03d}{ext}", base / sub / f"{degrees}{ext}"]
        out.append(next((c for c in cands if c.is_file()), cands[0]))
    return out[0], out[1]


def view_angles(root: str | os.PathLike, sid: str) -> list[int]:
    """The degrees of the renders of one subject (sorted)."""
    d = Path(root) / sid / "render"
    if not d.is_dir():
        return []
    return sorted({int(p.stem) for p in d.glob("*.png") if p.stem.isdigit()})


def read_render(path: str | os.PathLike) -> tuple[np.ndarray, str]:
    """A render as (H, W, 4) uint8 RGBA and what its alpha is.

    A render without an alpha channel gets one from its plain background
    (:func:`avatar.eval.thuman.matte_from_background`), else a fully opaque one (the build
    then segments the person itself), and says so.

    Raises:
        LayoutError: missing or unreadable.
    """
    from PIL import Image, UnidentifiedImageError

    from avatar.eval.thuman import matte_from_background

    path = Path(path)
    if not path.is_file():
        raise LayoutError(f"render not found: {path}")
    try:
        with Image.open(path) as img:
            has_alpha = img.mode in ("RGBA", "LA") or (img.mode == "P" and
                                                      "transparency" in img.info)
            rgba = np.asarray(img.convert("RGBA"))
    except (OSError, UnidentifiedImageError, ValueError) as exc:
        raise LayoutError(f"cannot read the render {path}: {exc}") from exc
    if has_alpha and (rgba[..., 3] < 128).any():
        return rgba, "the render's alpha"
    alpha, why = matte_from_background(rgba[..., :3])
    if alpha is None:
        return rgba, f"no alpha matte ({why}): the build segments the person"
    return np.dstack((rgba[..., :3], alpha)), why


def write_layout(scan, root: str | os.PathLike, sid: str, angles, size: int = 512,
                 loader_scale: float = THUMAN2_LOADER_SCALE,
                 ortho_ratio: float | None = None) -> list[tuple[Path, Path]]:
    """Render a prepared scan into ICON's layout with ICON's calib convention.

    The calib is :func:`make_calib` with the scan's bounding-box centre and
    ``scale = 1.8 / height``; the render is the scan in that view's NDC (y up), seen
    orthographically over [-1, 1]^2 at ``size`` px, shaded by a headlight with the scan's
    colours, its alpha the silhouette (as :func:`avatar.eval.thuman.render_view`).

    Args:
        scan: an :class:`avatar.eval.scans.Scan` (its ``file_vertices``, ``faces``,
            ``colours``). root: the ``<dataset>_<N>views`` folder. angles: degrees.

    Returns:
        [(render path, calib path)] written (atomically).
    """
    from PIL import Image

    from avatar.render import get_renderer

    ratio = ORTHO_RATIO * 512 / size if ortho_ratio is None else ortho_ratio
    centre, scale = calib_centre(scan.file_vertices, loader_scale)
    out = []
    for deg in angles:
        deg = int(deg)
        calib = make_calib(centre, scale, deg, ratio, size)
        proj = parse_calib(calib)
        ndc = to_ndc(scan.file_vertices * loader_scale, proj)
        view = np.eye(4)
        view[2, 3] = 5.0
        colour, mask, _ = get_renderer().render(ndc, scan.faces, colors=scan.colours, view=view,
                                                xmag=1.0, ymag=1.0, flat=False, size=(size, size))
        rgba = np.dstack((colour, np.where(mask, 255, 0).astype(np.uint8)))
        png, txt = Path(root) / sid / "render" / f"{deg:03d}.png", \
            Path(root) / sid / "calib" / f"{deg:03d}.txt"
        png.parent.mkdir(parents=True, exist_ok=True)
        tmp = png.with_name(png.name + ".part")
        Image.fromarray(rgba).save(tmp, format="PNG")
        os.replace(tmp, png)
        write_calib(txt, calib)
        out.append((png, txt))
    return out

"""NoW's validation layout, read (and written for synthetic heads).

The NoW benchmark (Sanyal et al. 2019; its evaluation code ``now_evaluation``) ships::

    DIR/imagepathsvalidation.txt     one photo a line: <subject>/<challenge>/<name>.jpg
    DIR/NoW_Dataset/final_release_version/iphone_pictures/<subject>/<challenge>/<name>.jpg
    DIR/scans/<subject>/<any>.obj            the subject's scan (millimetres)
    DIR/scans_lmks_onlypp/<subject>/<any>.pp its 7 landmarks, MeshLab picked points (mm)

with ``challenge`` one of ``multiview_neutral``, ``multiview_expressions``,
``multiview_occlusions``, ``selfie``; one scan per subject serves all its photos. The 7
landmarks, in order: right eye outer corner, right eye inner, left eye inner, left eye outer,
nose bottom, right mouth corner, left mouth corner (the order of
:data:`avatar.synth.heads.LANDMARKS`). NoW crops the scan to the sphere of
:func:`avatar.eval.metrics.now_mask`, aligns the prediction by the landmarks (similarity,
with scale), refines rigidly and measures scan-to-mesh (:func:`avatar.eval.metrics.now_face_error`).

Any folder of head scans with landmarks and photos in this layout is read the same way.
Landmark files may also be ``.txt`` (7 lines ``x y z``). Units: ``unit_m`` metres per file
unit (NoW: 0.001); everything returned is in metres, the scan's own frame.
"""

from __future__ import annotations

import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["NowError", "NowItem", "PICTURES", "read_pp", "write_pp", "read_landmarks",
           "now_items", "load_now_scan", "CHALLENGES"]

PICTURES = Path("NoW_Dataset/final_release_version/iphone_pictures")
CHALLENGES = ("multiview_neutral", "multiview_expressions", "multiview_occlusions", "selfie")


class NowError(ValueError):
    """A NoW-layout folder lacks something one photo needs (named, with what to do).

    ``key`` is the photo's ``<subject>/<challenge>/<stem>`` (its list line when it has no
    such form; None when the error is not about one photo), ``file_id`` the same made
    file-name-safe, as :attr:`NowItem.file_id`."""

    def __init__(self, message: str, key: str | None = None):
        super().__init__(message)
        self.key = key

    @property
    def file_id(self) -> str | None:
        return None if self.key is None else _file_id(self.key)


@dataclass(frozen=True)
class NowItem:
    """One photo of a NoW-layout folder.

    Attributes:
        key: ``<subject>/<challenge>/<stem>`` (the list's line without its extension).
        subject, challenge: from the line. image: the photo.
        scan: the subject's scan file. landmarks: its landmark file.
    """

    key: str
    subject: str
    challenge: str
    image: Path
    scan: Path
    landmarks: Path

    @property
    def file_id(self) -> str:
        """A file-name-safe id (``/`` -> ``__``)."""
        return _file_id(self.key)


def _file_id(key: str) -> str:
    """``<subject>/<challenge>/<stem>`` -> ``<subject>__<challenge>__<stem>`` (any character
    other than letters, digits, ``-``, ``_`` and ``.`` becomes ``_``)."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", key.replace("/", "__"))


def read_pp(path: str | os.PathLike) -> np.ndarray:
    """(k, 3) float64 points of a MeshLab ``.pp`` (PickedPoints XML) file, in file order.

    Raises:
        NowError: missing, not XML, or no ``<point x= y= z=>``.
    """
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError as exc:
        raise NowError(f"landmarks not found: {path}") from exc
    except (ET.ParseError, OSError) as exc:
        raise NowError(f"{path} is not a MeshLab picked-points (.pp) XML file: {exc}") from exc
    pts = []
    for p in root.iter("point"):
        if p.get("active", "1") == "0":
            continue
        try:
            pts.append([float(p.get("x")), float(p.get("y")), float(p.get("z"))])
        except (TypeError, ValueError) as exc:
            raise NowError(f"{path}: a <point> without numeric x, y, z ({p.attrib})") from exc
    if not pts:
        raise NowError(f"{path} holds no <point> landmarks")
    return np.array(pts, np.float64)


def write_pp(path: str | os.PathLike, points, mesh_name: str = "") -> None:
    """Write (k, 3) points as a MeshLab ``.pp`` file (names 1..k), atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["<!DOCTYPE PickedPoints>", "<PickedPoints>", " <DocumentData>",
             f'  <DataFileName name="{mesh_name}"/>', '  <templateName name=""/>',
             " </DocumentData>"]
    lines += [f' <point x="{x:.6f}" y="{y:.6f}" z="{z:.6f}" active="1" name="{i + 1}"/>'
              for i, (x, y, z) in enumerate(np.asarray(points, np.float64).tolist())]
    lines.append("</PickedPoints>")
    tmp = path.with_name(path.name + ".part")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)


def read_landmarks(path: str | os.PathLike, unit_m: float = 0.001) -> np.ndarray:
    """(7, 3) float64 metres: NoW's 7 scan landmarks from a ``.pp`` or ``.txt`` file.

    Raises:
        NowError: unreadable, or not 7 points.
    """
    path = Path(path)
    if path.suffix.lower() == ".pp":
        pts = read_pp(path)
    else:
        try:
            pts = np.loadtxt(path, dtype=np.float64, ndmin=2)
        except (OSError, ValueError) as exc:
            raise NowError(f"cannot read landmarks {path}: {exc}") from exc
    if pts.shape != (7, 3) or not np.isfinite(pts).all():
        raise NowError(f"{path}: NoW needs its 7 landmarks (x y z each), got {pts.shape}")
    return pts * unit_m


def _one(folder: Path, patterns: tuple[str, ...], what: str) -> Path:
    found = sorted(p for pat in patterns for p in folder.glob(pat))
    if not found:
        raise NowError(f"no {what} in {folder} (expected {' or '.join(patterns)})")
    return found[0]


def now_items(root: str | os.PathLike, image_list: str | os.PathLike | None = None
              ) -> list[NowItem | NowError]:
    """The photos of a NoW-layout folder, in the list's order: a :class:`NowItem` for each
    line whose photo, scan and landmarks exist, else the :class:`NowError` saying what is
    missing (so that one missing file fails one row, not the run).

    Photos are looked for at ``DIR/<line>``, ``DIR/iphone_pictures/<line>`` and
    ``DIR/NoW_Dataset/final_release_version/iphone_pictures/<line>``.

    Raises:
        NowError: no image list.
    """
    root = Path(root)
    listing = Path(image_list) if image_list else root / "imagepathsvalidation.txt"
    if not listing.is_file():
        raise NowError(f"image list not found: {listing} (NoW's validation list is "
                       "imagepathsvalidation.txt at the dataset's root; or pass --now-list)")
    out: list[NowItem | NowError] = []
    for line in listing.read_text(errors="replace").splitlines():
        line = line.strip().lstrip("/")
        if not line:
            continue
        parts = Path(line).parts
        if len(parts) < 3:
            out.append(NowError(f"{line}: expected <subject>/<challenge>/<photo> in {listing}",
                                key=line))
            continue
        subject, challenge = parts[-3], parts[-2]
        key = f"{subject}/{challenge}/{Path(parts[-1]).stem}"
        cands = [root / line, root / "iphone_pictures" / line, root / PICTURES / line]
        image = next((c for c in cands if c.is_file()), None)
        try:
            if image is None:
                raise NowError(f"photo not found: {line} (looked in {root}, "
                               f"{root / 'iphone_pictures'}, {root / PICTURES})")
            scan = _one(root / "scans" / subject, ("*.obj", "*.ply"), "scan")
            lms = _one(root / "scans_lmks_onlypp" / subject, ("*.pp", "*.txt"),
                       "landmark file")
        except NowError as exc:
            out.append(NowError(f"{key}: {exc}", key=key))
            continue
        out.append(NowItem(key, subject, challenge, image, scan, lms))
    return out


def load_now_scan(path: str | os.PathLike, unit_m: float = 0.001
                  ) -> tuple[np.ndarray, np.ndarray, dict]:
    """A NoW scan as (vertices (V, 3) metres, faces (F, 3), counts of what was dropped):
    read by :func:`avatar.eval.scans.read_scan`, cleaned by
    :func:`avatar.eval.scans.clean_mesh` (NoW measures from the scan's vertices: no
    orientation needed).

    Raises:
        avatar.eval.scans.ScanError: unusable.
    """
    from avatar.eval.scans import EmptyScanError, clean_mesh, read_scan

    raw = read_scan(path)
    v, f, _, counts = clean_mesh(raw.vertices, raw.faces)
    if len(f) == 0:
        raise EmptyScanError(f"the scan {path} has no usable face left: re-export it")
    return v * unit_m, f, counts

"""Scans as researchers have them: read, checked, repaired where that is safe, oriented outwards.

Real THuman2.0 / CAPE scans are open (holes under the feet, in the hair), often wound inwards
(negative volume), sometimes in several pieces, with a texture that may be missing or an MTL
that is not UTF-8. This module turns such a file into a :class:`Scan` the evaluation can use,
or raises a typed :class:`ScanError` that says what was wrong and what to do; everything it
repaired or could not decide is recorded in the scan's :class:`ScanCheck`.

Every function is pure except :func:`read_scan` / :func:`prepare_scan` (which read files).

Frames and units: vertices are in the file's unit and frame until :func:`normalise`, which
scales the scan to ``height_m`` (1.8 m) along +Y and centres its bounding box on the origin
(metres, +Y up, the toolkit's world frame, :mod:`avatar.geometry.frames`). Faces are (F, 3)
int64 vertex indices, counter-clockwise seen from outside once oriented.
"""

from __future__ import annotations

import logging
import os
import re
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from avatar.geometry.mesh import face_areas, face_components, run_positions, signed_volume

log = logging.getLogger(__name__)

__all__ = [
    "ScanError", "ScanNotFoundError", "ScanReadError", "EmptyScanError", "RawScan",
    "ScanCheck", "Scan", "read_scan", "read_obj", "clean_mesh", "consistent_winding",
    "orient_outward", "topology", "normalise", "prepare_scan", "HOLE_SHARE_LIMIT",
]

#: Above this share of the surface area in holes, a winding-number occupancy is not trusted.
HOLE_SHARE_LIMIT = 0.01


# --------------------------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------------------------

class ScanError(ValueError):
    """A scan cannot be evaluated. ``reason`` is a short code for reports
    (``not-found``, ``unreadable``, ``empty``, ``degenerate``)."""

    reason = "scan"


class ScanNotFoundError(ScanError):
    """The scan file does not exist or is not a file."""

    reason = "not-found"


class ScanReadError(ScanError):
    """The scan file exists but cannot be parsed as a mesh."""

    reason = "unreadable"


class EmptyScanError(ScanError):
    """The scan holds no usable triangle (no vertices, no faces, or none left after cleaning)."""

    reason = "empty"


# --------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class RawScan:
    """A mesh as read from its file, before any repair.

    Attributes:
        path: the file.
        vertices: (V, 3) float64 in the file's unit (may hold NaN / Inf).
        faces: (F, 3) int64 0-based (may index out of range; polygons fan-triangulated).
        colours: (V, 3) uint8 per-vertex colour (from the texture at the corners' UVs, or the
            OBJ's ``v x y z r g b``), or None.
        texture: what became of the texture: ``"ok: NAME WxH"``, ``"none"``, or why not.
        notes: what the reader had to work round (encodings, malformed lines); a note starting
            ``info:`` is no problem (polygons triangulated).
    """

    path: Path
    vertices: np.ndarray
    faces: np.ndarray
    colours: np.ndarray | None
    texture: str
    notes: tuple[str, ...] = ()


def _decode(data: bytes, what: str, notes: list) -> str:
    """Text of a file: UTF-8, else the bytes kept as surrogates (file names still resolve)."""
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        notes.append(f"{what} is not valid UTF-8 (read byte for byte)")
        return data.decode("utf-8", errors="surrogateescape")


def read_scan(path: str | os.PathLike) -> RawScan:
    """Read a scan file: OBJ by this module's own tolerant reader (:func:`read_obj`), PLY /
    OFF / STL / GLB through trimesh (geometry and vertex colours only).

    Raises:
        ScanNotFoundError: no such file. ScanReadError: the file cannot be parsed.
        EmptyScanError: it holds no vertex or no face.
    """
    path = Path(path)
    if not path.is_file():
        raise ScanNotFoundError(f"scan not found: {path} (expected the scan's mesh file there; "
                                "check the dataset layout and the subject id)")
    if path.suffix.lower() == ".obj":
        return read_obj(path)
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except (ValueError, KeyError, IndexError, OSError, TypeError) as exc:
        raise ScanReadError(f"cannot read the scan {path}: {type(exc).__name__}: {exc} "
                            "(re-export it as OBJ or PLY)") from exc
    v = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), np.float64)
    f = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), np.int64)
    if len(v) == 0 or len(f) == 0:
        raise EmptyScanError(f"the scan {path} has {len(v)} vertices and {len(f)} faces: "
                             "nothing to evaluate (re-export the scan)")
    colours = None
    vc = getattr(getattr(mesh, "visual", None), "vertex_colors", None)
    if vc is not None and len(vc) == len(v) and getattr(mesh.visual, "kind", None) == "vertex":
        colours = np.asarray(vc)[:, :3].astype(np.uint8)
    return RawScan(path, v, f, colours, "none" if colours is None else "vertex colours")


def _parse(text: str, dtype) -> np.ndarray:
    """Whitespace-separated numbers parsed in C (a malformed token ends the array early)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return np.fromstring(text, dtype=dtype, sep=" ")


def _floats(bodies: list[str], width: int) -> np.ndarray:
    """(N, width) float64 from the bodies of 'v a b c ...' lines (the text after the tag;
    extra tokens ignored, missing or malformed: NaN)."""
    out = np.full((len(bodies), width), np.nan)
    if not bodies:
        return out
    counts = {len(b.split()) for b in bodies[:1000]} | {len(b.split()) for b in bodies[-1000:]}
    if len(counts) == 1:  # fast path: every line alike
        n = counts.pop()
        flat = _parse(" ".join(bodies), np.float64)
        if n and flat.size == n * len(bodies):
            vals = flat.reshape(len(bodies), n)
            k = min(n, width)
            out[:, :k] = vals[:, :k]
            return out
    for i, body in enumerate(bodies):
        for j, tok in enumerate(body.split()[:width]):
            try:
                out[i, j] = float(tok)
            except ValueError:
                pass  # a malformed number stays NaN: the vertex is dropped as non-finite
    return out


def _face_tokens(body: list[str]):
    """Parse OBJ face bodies (the text after 'f '): (corners (C,), texcoords (C,) or None,
    polygon sizes (P,)), 1-based / negative as written; 0 marks a missing texcoord."""
    joined = " ".join(body)
    if "  " in joined or "\t" in joined:
        joined = re.sub(r"[ \t]+", " ", joined)
    joined = joined.strip()
    n_tokens = joined.count(" ") + 1 if joined else 0
    if n_tokens == 3 * len(body) and all(len(b.split()) == 3 for b in body[:1000]):
        sizes = np.full(len(body), 3, np.int64)
    else:
        sizes = np.fromiter((len(b.split()) for b in body), np.int64, len(body))
    first = joined.split(" ", 1)[0] if joined else ""
    slashes = first.count("/")
    if joined.count("/") == slashes * n_tokens:  # every corner written alike
        flat = _parse(joined.replace("//", "/0/").replace("/", " "), np.int64)
        if flat.size == (slashes + 1) * n_tokens:
            if slashes == 0:
                return flat, None, sizes
            arr = flat.reshape(n_tokens, slashes + 1)
            return arr[:, 0], arr[:, 1], sizes
    tokens = joined.split()
    vi = np.zeros(len(tokens), np.int64)
    ti = np.zeros(len(tokens), np.int64)
    for k, tok in enumerate(tokens):
        p = tok.split("/")
        vi[k] = int(p[0])
        ti[k] = int(p[1]) if len(p) > 1 and p[1] else 0
    return vi, ti, sizes


def _fan(values: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """(T, 3) fan triangles of polygons given as a flat corner array and their sizes."""
    start = np.concatenate(([0], np.cumsum(sizes)[:-1]))
    tris = sizes - 2
    keep = tris > 0
    start, tris = start[keep], tris[keep]
    if len(start) == 0:
        return np.zeros((0, 3), values.dtype)
    poly = np.repeat(np.arange(len(start)), tris)
    k = run_positions(tris)
    first = start[poly]
    return np.stack((values[first], values[first + k + 1], values[first + k + 2]), axis=1)


_LINE = {
    "v": re.compile(r"^v[ \t]+([^\r\n]*)", re.M),
    "vt": re.compile(r"^vt[ \t]+([^\r\n]*)", re.M),
    "f": re.compile(r"^f[ \t]+([^\r\n]*)", re.M),
    "mtllib": re.compile(r"^mtllib[ \t]+([^\r\n]*)", re.M),
    "v_or_f": re.compile(r"^(v|f)[ \t]+([^\r\n]*)", re.M),
}


def read_obj(path: str | os.PathLike) -> RawScan:
    """A tolerant Wavefront OBJ reader (vertices, faces, texture coordinates, material).

    Handles polygons (fan-triangulated), ``v/vt/vn`` corner forms, negative (relative)
    indices, ``v x y z r g b`` colours, any text encoding, a missing or broken MTL / texture
    (noted, the scan is then grey). Out-of-range indices and malformed numbers are kept for
    :func:`clean_mesh` to drop and count.

    Raises:
        ScanNotFoundError, ScanReadError, EmptyScanError.
    """
    path = Path(path)
    notes: list[str] = []
    try:
        data = path.read_bytes()
    except FileNotFoundError as exc:
        raise ScanNotFoundError(f"scan not found: {path}") from exc
    except OSError as exc:
        raise ScanReadError(f"cannot read the scan {path}: {exc.strerror or exc} (check the "
                            "file's permissions)") from exc
    if not data.strip():
        raise EmptyScanError(f"the scan {path} is empty ({len(data)} bytes): re-export it")
    text = _decode(data, f"{path.name}", notes)
    # Gathered by regular expressions (C loops: millions of lines in seconds).
    v_lines = _LINE["v"].findall(text)
    vt_lines = _LINE["vt"].findall(text)
    f_body = [b for b in _LINE["f"].findall(text) if b.strip()]
    mtllibs = [m.strip() for m in _LINE["mtllib"].findall(text)]
    if not v_lines or not f_body:
        raise EmptyScanError(f"the scan {path} has {len(v_lines)} vertices and {len(f_body)} "
                             "faces: nothing to evaluate (is it a point cloud? re-export it as "
                             "a triangle mesh)")
    vals = _floats(v_lines, 6)
    v = vals[:, :3]
    colours = None
    if np.isfinite(vals[:, 3:]).all():
        c = vals[:, 3:]
        colours = np.clip(np.round(c * (255.0 if c.max() <= 1.0 else 1.0)), 0, 255).astype(np.uint8)
    try:
        vi, ti, sizes = _face_tokens(f_body)
    except ValueError as exc:
        raise ScanReadError(f"the scan {path} has malformed face lines ({exc}): re-export it") \
            from exc
    if (sizes < 3).any():
        notes.append(f"{int((sizes < 3).sum())} face lines with fewer than 3 corners ignored")
    if (sizes > 3).any():
        notes.append(f"info: {int((sizes > 3).sum())} polygons fan-triangulated")
    # Negative indices count back from the vertices defined before the face line.
    if (vi < 0).any():
        before, seen = [], 0
        for m in _LINE["v_or_f"].finditer(text):
            if m.group(1) == "v":
                seen += 1
            elif m.group(2).strip():
                before.append(seen)
        vi = np.where(vi < 0, vi + np.repeat(np.asarray(before, np.int64), sizes) + 1, vi)
    faces = _fan(vi - 1, sizes)  # index -1 (written 0) is out of range: clean_mesh drops it
    texture = "none"
    if ti is not None and vt_lines and colours is None:
        uv = _floats(vt_lines, 2)
        if (ti < 0).any():
            ti = np.where(ti < 0, ti + len(uv) + 1, ti)
        corner_uv = _fan(ti - 1, sizes)
        image, texture = _texture(path, mtllibs, notes)
        if image is not None:
            colours = _vertex_colours(len(v), faces, corner_uv, uv, image, notes)
    elif colours is not None:
        texture = "vertex colours"
    return RawScan(path, v, faces.astype(np.int64), colours, texture, tuple(notes))


def _texture(obj: Path, mtllibs: list[str], notes: list):
    """The first ``map_Kd`` image of the OBJ's MTL files: ((H, W, 3) uint8 or None, status)."""
    if not mtllibs:
        return None, "none: the OBJ names no material library"
    for lib in mtllibs:
        mtl = obj.parent / lib
        if not mtl.is_file():
            notes.append(f"material library {lib} not found")
            continue
        try:
            text = _decode(mtl.read_bytes(), lib, notes)
        except OSError as exc:
            notes.append(f"material library {lib} unreadable: {exc.strerror or exc}")
            continue
        for line in text.splitlines():
            tokens = line.strip().split()
            if not tokens or tokens[0].lower() != "map_kd" or len(tokens) < 2:
                continue
            name = tokens[-1]  # options (-s, -o, ...) come before the file name
            image_path = obj.parent / name
            if not image_path.is_file():
                return None, (f"missing: {name} (named by {lib}) not found next to the scan: "
                              "rendered grey")
            from PIL import Image, UnidentifiedImageError

            try:
                with Image.open(image_path) as img:
                    rgb = np.asarray(img.convert("RGB"))
            except (OSError, UnidentifiedImageError, ValueError) as exc:
                return None, f"unreadable: {name}: {exc}; rendered grey"
            return rgb, f"ok: {name} {rgb.shape[1]}x{rgb.shape[0]}"
    return None, "none: no map_Kd texture in the material library"


def _vertex_colours(nv: int, faces, corner_uv, uv, image, notes) -> np.ndarray | None:
    """(V, 3) uint8: the texture at each face corner's UV, averaged over a vertex's corners."""
    from avatar.geometry.sampling import bilinear

    ok = ((corner_uv >= 0) & (corner_uv < len(uv))).all(axis=1) & \
        ((faces >= 0) & (faces < nv)).all(axis=1)
    if not ok.any():
        notes.append("texture coordinates out of range: rendered grey")
        return None
    if not ok.all():
        notes.append(f"{int((~ok).sum())} faces with texture coordinates out of range")
    t = uv[corner_uv[ok]].reshape(-1, 2)
    t = np.where(np.isfinite(t), t, 0.0)
    t = np.where((t >= 0.0) & (t <= 1.0), t, t % 1.0)  # outside [0, 1] the texture repeats
    h, w = image.shape[:2]
    # OBJ's v runs up from the image's bottom row.
    samples = bilinear(image, t[:, 0] * w - 0.5, (1.0 - t[:, 1]) * h - 0.5)
    idx = faces[ok].reshape(-1)
    acc = np.zeros((nv, 3))
    cnt = np.zeros(nv)
    np.add.at(acc, idx, samples)
    np.add.at(cnt, idx, 1.0)
    out = np.full((nv, 3), 160.0)
    seen = cnt > 0
    out[seen] = acc[seen] / cnt[seen, None]
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# repair and topology (pure)
# --------------------------------------------------------------------------------------------

def clean_mesh(vertices, faces, colours=None):
    """Drop what no measure can use, and count it.

    Removed: faces indexing a missing vertex, faces touching a non-finite vertex, degenerate
    faces (a repeated corner or zero area), duplicate faces (the same three vertices in any
    order, the first kept), then vertices no face uses.

    Args:
        vertices: (V, 3) float (any unit). faces: (F, 3) int. colours: (V, 3) uint8 or None.

    Returns:
        (vertices (V', 3) float64, faces (F', 3) int64, colours (V', 3) or None, counts dict:
        ``non_finite_vertices``, ``invalid_faces``, ``degenerate_faces``, ``duplicate_faces``,
        ``unreferenced_vertices``).
    """
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    counts = {}
    bad_v = ~np.isfinite(v).all(axis=1)
    counts["non_finite_vertices"] = int(bad_v.sum())
    in_range = ((f >= 0) & (f < len(v))).all(axis=1)
    counts["invalid_faces"] = int((~in_range).sum())
    f = f[in_range]
    f = f[~bad_v[f].any(axis=1)]
    counts["faces_on_non_finite_vertices"] = int(in_range.sum() - len(f))
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    if len(f):
        span = float(np.ptp(v[np.unique(f)], axis=0).max()) or 1.0
        zero = face_areas(v, f) <= (1e-10 * span) ** 2
    else:
        zero = np.zeros(0, bool)
    degenerate = repeated | zero
    counts["degenerate_faces"] = int(degenerate.sum())
    f = f[~degenerate]
    if len(f):
        srt = np.sort(f, axis=1)
        order = np.lexsort((srt[:, 2], srt[:, 1], srt[:, 0]))
        dup = np.zeros(len(f), bool)
        dup[order[1:]] = (srt[order[1:]] == srt[order[:-1]]).all(axis=1)  # a later copy
        counts["duplicate_faces"] = int(dup.sum())
        f = f[~dup]
    else:
        counts["duplicate_faces"] = 0
    used = np.zeros(len(v), bool)
    used[f.reshape(-1)] = True
    counts["unreferenced_vertices"] = int((~used & ~bad_v).sum())
    remap = np.cumsum(used) - 1
    c = None if colours is None else np.asarray(colours)[used]
    return v[used], remap[f].astype(np.int64), c, counts


def _edges(f: np.ndarray, nv: int):
    """Half-edges of (F, 3) faces: (key (3F,) undirected edge id, forward (3F,) bool: the
    half-edge runs from the lower to the higher vertex, face (3F,), a (3F,), b (3F,))."""
    a = np.concatenate((f[:, 0], f[:, 1], f[:, 2]))
    b = np.concatenate((f[:, 1], f[:, 2], f[:, 0]))
    face = np.tile(np.arange(len(f)), 3)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    return lo * np.int64(nv) + hi, a < b, face, a, b


def consistent_winding(faces, n_vertices: int | None = None):
    """Re-wind faces so that neighbours agree (each edge-manifold edge is walked once each way).

    Faces are joined through edges shared by exactly two faces; in each such patch one face
    keeps its winding and the others follow it (breadth-first spanning tree, parities by
    pointer doubling: vectorised, fine for millions of faces).

    Args:
        faces: (F, 3) int. n_vertices: V (default ``faces.max() + 1``).

    Returns:
        (faces (F, 3) int64 re-wound, info: ``patches`` (int), ``patch`` (F,) int64 label,
        ``rewound_faces`` (int), ``inconsistent_edges`` (manifold edges still walked the same
        way twice: a non-orientable surface), ``boundary_edges``, ``non_manifold_edges``).
    """
    import scipy.sparse
    from scipy.sparse.csgraph import breadth_first_order, connected_components

    f = np.asarray(faces, np.int64).copy()
    nv = int(f.max()) + 1 if n_vertices is None else int(n_vertices)
    key, fwd, face, _, _ = _edges(f, nv)
    order = np.argsort(key, kind="stable")
    k_sorted = key[order]
    uniq, start, count = np.unique(k_sorted, return_index=True, return_counts=True)
    info = {"boundary_edges": int((count == 1).sum()), "non_manifold_edges": int((count > 2).sum())}
    two = start[count == 2]
    fa, fb = face[order[two]], face[order[two + 1]]
    same = fwd[order[two]] == fwd[order[two + 1]]  # same direction: one of them must flip
    n = len(f)
    # Face pairs across manifold edges (a pair sharing two edges counted once).
    pair = np.unique(np.stack((np.minimum(fa, fb), np.maximum(fa, fb), same), axis=1), axis=0)
    pair = pair[np.unique(pair[:, :2], axis=0, return_index=True)[1]]
    fa, fb, same = pair[:, 0], pair[:, 1], pair[:, 2].astype(bool)
    adjacency = scipy.sparse.coo_matrix((np.ones(len(fa)), (fa, fb)), shape=(n, n))
    n_patches, patch = connected_components(adjacency, directed=False)
    roots = np.unique(patch, return_index=True)[1]
    # One breadth-first search from a virtual root (node n) joined to one face of every
    # patch. Weight 1: keep the relative winding, 2: flip (0 would vanish from the matrix).
    w = np.concatenate((np.where(same, 2, 1), np.ones(len(roots)))).astype(np.int8)
    src = np.concatenate((fa, np.full(len(roots), n)))
    dst = np.concatenate((fb, roots))
    graph = scipy.sparse.coo_matrix((np.concatenate((w, w)), (np.concatenate((src, dst)),
                                     np.concatenate((dst, src)))), shape=(n + 1, n + 1)).tocsr()
    _, pred = breadth_first_order(graph, n, directed=False, return_predecessors=True)
    pred = pred.astype(np.int64)
    pred[n] = n
    parity = np.zeros(n + 1, np.int8)
    child = np.arange(n)
    parity[:n] = (np.asarray(graph[child, pred[child]]).ravel() == 2).astype(np.int8)
    # Pointer doubling: parity[i] is the XOR of the tree edges from i to jump[i]; a root points
    # to itself with parity 0, so once jump[i] is a root it holds the parity to the root.
    jump = pred.copy()
    while (jump[jump] != jump).any():
        parity = parity ^ parity[jump]
        jump = jump[jump]
    flip = parity[:n].astype(bool)
    f[flip] = f[flip][:, ::-1]
    # A half-edge turns round with its face: an edge still walked the same way twice is one
    # whose faces were walked alike and turned alike (or not and not).
    ea, eb = face[order[two]], face[order[two + 1]]
    still = (fwd[order[two]] == fwd[order[two + 1]]) ^ (flip[ea] != flip[eb])
    info.update(patches=int(n_patches), patch=patch.astype(np.int64),
                rewound_faces=int(flip.sum()), inconsistent_edges=int(still.sum()))
    return f, info


def orient_outward(vertices, faces):
    """Consistent winding (:func:`consistent_winding`), then each patch turned outwards.

    A patch's side is decided by its signed volume seen from the area centroid of the
    vertex-connected piece it belongs to (for a closed patch this is its enclosed volume; for
    an open one, the cone volume from the piece's centre, which keeps its sign while the
    holes are small). A patch whose cone volume is below 1e-3 of the cube of its area's square
    root is a sheet whose side cannot be decided: it is left as read and counted.

    Args:
        vertices: (V, 3) float, finite. faces: (F, 3) int, valid.

    Returns:
        (faces (F, 3) int64 outward, info dict: as :func:`consistent_winding`, plus
        ``flipped_patches``, ``undetermined_patches``, ``rewound_faces`` (total faces whose
        winding changed), ``orientation`` (one line for reports)).
    """
    v = np.asarray(vertices, np.float64)
    f0 = np.asarray(faces, np.int64)
    f, info = consistent_winding(f0, len(v))
    patch = info.pop("patch")
    piece = face_components(f)
    area = face_areas(v, f)
    tri = v[f]
    centroid = tri.mean(axis=1)
    w = np.maximum(area, 1e-300)
    n_piece = int(piece.max()) + 1
    centre = np.zeros((n_piece, 3))
    wsum = np.bincount(piece, w, n_piece)
    for k in range(3):
        centre[:, k] = np.bincount(piece, w * centroid[:, k], n_piece) / wsum
    c = centre[piece]
    vol = np.einsum("ij,ij->i", tri[:, 0] - c, np.cross(tri[:, 1] - c, tri[:, 2] - c)) / 6.0
    n_patch = int(patch.max()) + 1
    pvol = np.bincount(patch, vol, n_patch)
    parea = np.bincount(patch, area, n_patch)
    decided = np.abs(pvol) >= 1e-3 * parea ** 1.5
    flip_patch = decided & (pvol < 0)
    flip = flip_patch[patch]
    f[flip] = f[flip][:, ::-1]
    changed = int((f != f0).any(axis=1).sum())
    undetermined = int((~decided).sum())
    info.update(flipped_patches=int(flip_patch.sum()), undetermined_patches=undetermined,
                rewound_faces=changed)
    if changed == 0:
        line = "outward as read"
    elif flip_patch.sum() and changed == len(f):
        line = "wound inwards: every face re-wound outwards"
    else:
        line = f"{changed} of {len(f)} faces re-wound to wind outwards consistently"
    if undetermined:
        line += f"; {undetermined} open sheet(s) whose side cannot be decided left as read"
    info["orientation"] = line
    return f, info


def topology(vertices, faces) -> dict:
    """Pieces, holes and manifoldness of a cleaned mesh (pure).

    Args:
        vertices: (V, 3) float (any unit). faces: (F, 3) int, consistently wound.

    Returns:
        dict: ``components`` (vertex-connected pieces), ``largest_component_share`` (of the
        area), ``boundary_edges``, ``holes`` (boundary loops), ``hole_area_share`` (the loops'
        spanned area, |sum a x b| / 2 per loop, over the surface area: exact for planar
        holes, a lower bound otherwise), ``non_manifold_edges`` (shared by more than 2 faces),
        ``area`` and ``volume`` (signed; in the unit squared / cubed).
    """
    import scipy.sparse
    from scipy.sparse.csgraph import connected_components

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    area = face_areas(v, f)
    total = float(area.sum())
    piece = face_components(f)
    piece_area = np.bincount(piece, area)
    key, _, _, a, b = _edges(f, len(v))
    uniq, inverse, count = np.unique(key, return_inverse=True, return_counts=True)
    boundary = count[inverse] == 1
    ba, bb = a[boundary], b[boundary]
    holes, hole_area = 0, 0.0
    if len(ba):
        g = scipy.sparse.coo_matrix((np.ones(len(ba)), (ba, bb)), shape=(len(v), len(v)))
        _, label = connected_components(g, directed=False)
        loop = np.unique(label[ba], return_inverse=True)[1]
        holes = int(loop.max()) + 1
        cr = 0.5 * np.cross(v[ba], v[bb])
        vec = np.stack([np.bincount(loop, cr[:, k], holes) for k in range(3)], axis=1)
        hole_area = float(np.linalg.norm(vec, axis=1).sum())
    volume = signed_volume(v, f)
    return {"components": int(len(piece_area)),
            "largest_component_share": float(piece_area.max() / total) if total > 0 else 0.0,
            "boundary_edges": int(boundary.sum()), "holes": holes,
            "hole_area_share": hole_area / total if total > 0 else 0.0,
            "non_manifold_edges": int((count > 2).sum()), "area": total, "volume": volume}


# --------------------------------------------------------------------------------------------
# the prepared scan
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ScanCheck:
    """What the scan was and what was done to it (JSON-able through :meth:`to_dict`).

    Counts are of the file as read; ``area_m2`` / ``volume_m3`` are after normalisation to
    1.8 m (so comparable between scans), the volume signed after orientation.
    """

    vertices: int
    faces: int
    non_finite_vertices: int
    invalid_faces: int
    faces_on_non_finite_vertices: int
    degenerate_faces: int
    duplicate_faces: int
    unreferenced_vertices: int
    components: int
    largest_component_share: float
    boundary_edges: int
    holes: int
    hole_area_share: float
    non_manifold_edges: int
    inconsistent_edges: int
    rewound_faces: int
    orientation: str
    undetermined_patches: int
    area_m2: float
    volume_m3: float
    texture: str
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def closed(self) -> bool:
        """No hole, every edge shared by two faces walked once each way."""
        return (self.boundary_edges == 0 and self.non_manifold_edges == 0
                and self.inconsistent_edges == 0)

    @property
    def occupancy_reliable(self) -> tuple[bool, str]:
        """Whether an inside/outside test (winding number) means something, and why."""
        if self.closed:
            return True, "closed surface"
        if self.inconsistent_edges:
            return False, (f"non-orientable: {self.inconsistent_edges} edges cannot be wound "
                           "consistently")
        if self.hole_area_share > HOLE_SHARE_LIMIT:
            return False, (f"open: {self.holes} holes span {100 * self.hole_area_share:.2f}% of "
                           f"the surface (limit {100 * HOLE_SHARE_LIMIT:.0f}%)")
        return True, (f"open but nearly closed: {self.holes} holes span "
                      f"{100 * self.hole_area_share:.3f}% of the surface; the winding number "
                      "closes them")

    def issues(self) -> list[str]:
        """One line per thing a researcher should know (empty: a clean, closed scan)."""
        out = []
        if self.non_finite_vertices:
            out.append(f"{self.non_finite_vertices} non-finite vertices dropped with their "
                       f"{self.faces_on_non_finite_vertices} faces")
        if self.invalid_faces:
            out.append(f"{self.invalid_faces} faces index missing vertices (dropped)")
        if self.degenerate_faces:
            out.append(f"{self.degenerate_faces} degenerate faces dropped")
        if self.duplicate_faces:
            out.append(f"{self.duplicate_faces} duplicate faces dropped")
        if self.rewound_faces:
            out.append(self.orientation)
        elif self.undetermined_patches:
            out.append(self.orientation)
        if self.components > 1:
            share = 100 * self.largest_component_share
            out.append(f"{self.components} pieces (the largest {share:.1f}% of the area)")
        if self.boundary_edges:
            out.append(f"open: {self.holes} holes ({self.boundary_edges} boundary edges, "
                       f"{100 * self.hole_area_share:.3f}% of the area)")
        if self.non_manifold_edges:
            out.append(f"{self.non_manifold_edges} non-manifold edges")
        if self.inconsistent_edges:
            out.append(f"non-orientable: {self.inconsistent_edges} edges")
        if self.texture.startswith(("missing", "unreadable")):
            out.append(f"texture {self.texture}")
        out += [n for n in self.notes if not n.startswith("info:")]
        return out

    @property
    def status(self) -> str:
        """``"ok"`` (clean and closed) or ``"warning"`` (usable, see :meth:`issues`)."""
        return "ok" if not self.issues() else "warning"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["notes"] = list(self.notes)
        reliable, why = self.occupancy_reliable
        d.update(closed=self.closed, occupancy_reliable=reliable, occupancy=why,
                 status=self.status, issues=self.issues())
        return d


@dataclass(frozen=True, eq=False)
class Scan:
    """A scan ready for evaluation.

    Attributes:
        vertices: (V, 3) float64 metres, ``height_m`` tall along +Y, bounding box centred on the
            origin (the evaluation frame).
        faces: (F, 3) int64, wound outwards (see :attr:`check`).
        colours: (V, 3) uint8 (160 grey where the scan had none).
        scale: metres of the evaluation frame per file unit.
        centre: (3,) float64 the bounding-box centre in file units.
        file_vertices: (V, 3) float64 the same vertices in the file's unit and frame.
        check: the :class:`ScanCheck`.
        path: the file.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colours: np.ndarray
    scale: float
    centre: np.ndarray
    file_vertices: np.ndarray
    check: ScanCheck
    path: Path

    def from_file(self, points) -> np.ndarray:
        """(N, 3) points in file units -> the evaluation frame (metres)."""
        return (np.asarray(points, np.float64) - self.centre) * self.scale

    def to_file(self, points) -> np.ndarray:
        """(N, 3) points in the evaluation frame (metres) -> file units."""
        return np.asarray(points, np.float64) / self.scale + self.centre


def normalise(vertices, height_m: float = 1.8) -> tuple[np.ndarray, float, np.ndarray]:
    """Scale to ``height_m`` along +Y and centre the bounding box: (vertices (V, 3) metres,
    scale (metres per file unit), centre (3,) file units).

    Raises:
        EmptyScanError: the scan has no height.
    """
    v = np.asarray(vertices, np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    if not hi[1] - lo[1] > 0:
        raise EmptyScanError("the scan has no height along +Y (flat or a single point): is "
                             "its up axis +Y? THuman2.0 / CAPE scans are +Y up")
    scale = float(height_m / (hi[1] - lo[1]))
    centre = (lo + hi) / 2
    return (v - centre) * scale, scale, centre


def prepare_scan(path: str | os.PathLike, height_m: float = 1.8) -> Scan:
    """Read, clean (:func:`clean_mesh`), orient (:func:`orient_outward`), check
    (:func:`topology`) and normalise (:func:`normalise`) one scan.

    Raises:
        ScanNotFoundError, ScanReadError, EmptyScanError (with what to do).
    """
    raw = read_scan(path)
    v, f, colours, counts = clean_mesh(raw.vertices, raw.faces, raw.colours)
    if len(f) == 0:
        raise EmptyScanError(
            f"the scan {raw.path} has no usable face left after dropping "
            + ", ".join(f"{n} {k.replace('_', ' ')}" for k, n in counts.items() if n)
            + ": re-export it")
    f, orient = orient_outward(v, f)
    topo = topology(v, f)
    nv, scale, centre = normalise(v, height_m)
    check = ScanCheck(
        vertices=int(len(raw.vertices)), faces=int(len(raw.faces)), **counts,
        components=topo["components"], largest_component_share=topo["largest_component_share"],
        boundary_edges=topo["boundary_edges"], holes=topo["holes"],
        hole_area_share=topo["hole_area_share"], non_manifold_edges=topo["non_manifold_edges"],
        inconsistent_edges=orient["inconsistent_edges"], rewound_faces=orient["rewound_faces"],
        orientation=orient["orientation"], undetermined_patches=orient["undetermined_patches"],
        area_m2=topo["area"] * scale ** 2, volume_m3=topo["volume"] * scale ** 3,
        texture=raw.texture, notes=raw.notes)
    if colours is None:
        colours = np.full((len(nv), 3), 160, np.uint8)
    log.info("%s: %s", raw.path, "; ".join(check.issues()) or "clean, closed")
    return Scan(vertices=nv, faces=f, colours=np.asarray(colours, np.uint8), scale=scale,
                centre=centre, file_vertices=v, check=check, path=raw.path)

"""The face detail stage: a DECA-style UV displacement map over the coarse head.

The coarse head (:mod:`avatar.face.model`, ~4 mm edges) cannot carry wrinkles or pores. This
stage unwraps the photo into a UV map of the face, lets a small image-to-image network
(:mod:`avatar.models.face_detail`) predict a displacement map from it, and applies the map to
the head surface subdivided ``levels`` times (midpoint subdivision, as :mod:`avatar.synth.heads`;
~1 mm edges at 2), along the subdivided coarse surface's normals.

**UV domain** (:class:`DetailDomain`): Anny's texture atlas (``BodyModel.uv``, v up) restricted
to the head's main skin island (the face model's SKIN faces whose atlas UVs are connected: the
face, the scalp and the ears; the small lip-inside island is left out), and on it a
``width`` x ``height`` texel window round the *front* of that island (faces whose centroid on
the mean head lies more than 3 cm in front of the head joint, ``z > 0.03`` m in the head frame:
where the wrinkles are), ~1.2 mm per texel at 256 x 224 on an adult face. Texel ``(x, y)``
(column, row) covers ``[x, x+1) x [y, y+1)``; its centre has atlas coordinates
``u = u0 + (x + 0.5) * texel``, ``v = v1 - (y + 0.5) * texel`` (rows go down, so the face is
upright). Head vertices outside the window, or not on the island, get no displacement (the back
of the head, the ears' backs, the eye and mouth cavities, the eyeballs).

**Displacement**: metres along the outward unit normal of the subdivided coarse surface
(negative inwards), as :attr:`avatar.synth.heads.HeadMesh.displacement`; the maps are in mm.

**Network input** (:func:`network_input`): 8 channels of the map: the photo's RGB sampled at
each texel's point of the coarse head (posed and projected with the face's
:class:`~avatar.face.params.FaceParams`), standardised over the visible texels and 0 elsewhere;
the visibility (cosine between the coarse normal and the direction to the camera, 0 where the
texel faces away, is hidden behind another part of the head by a depth test, or falls off the
photo); the island mask; the texel's atlas position (u, v scaled to [-1, 1]); and the shading
detail: luminance minus its local mean over the visible texels (Gaussian, 2 texels), times
:data:`DETAIL_GAIN`, clipped to ±4.

Entry points: :func:`load_detail_network`, :func:`unwrap`, :func:`detail_surface`.

Known limit of the shipped ``face_detail`` network (``benchmarks/faces/detail.md``): its map
hardly depends on the photo (it learned where wrinkles usually are, in UV); on synthetic heads
it lowers the NoW-style error of heads with fine detail by ~6 % (0.023 -> 0.022 mm) and raises
that of heads without by ~0.002 mm.
"""

from __future__ import annotations

import functools
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from avatar.geometry.raster import covered_pixels
from avatar.geometry.sampling import bilinear
from avatar.geometry.subdivide import descend, subdivide, subdivision_barycentrics


log = logging.getLogger(__name__)

#: The default map size (width, height), texels.
MAP_SIZE = (256, 224)
#: Faces whose mean-head centroid is this far in front of the head joint (m, head frame +Z)
#: set the window of the map.
FRONT_Z_M = 0.03
#: Margin round the front faces' atlas box, atlas units.
WINDOW_MARGIN = 0.01
#: Depth-test tolerance of the visibility, metres.
DEPTH_TOLERANCE_M = 0.004
#: Channels of :func:`network_input`.
INPUT_CHANNELS = 8
#: Scale of the shading-detail channel (luminance minus its local mean, 0..1 units).
DETAIL_GAIN = 10.0
#: The registry kind of detail networks.
REGISTRY_KIND = "face_detail"


# ----------------------------------------------------------------------------------------------
# The UV domain


@dataclass(frozen=True, eq=False)  # arrays inside: compare by identity
class LevelTable:
    """The head surface subdivided ``levels`` times and where it lies in the map.

    Sizes: N vertices (the Vh coarse ones first), F faces (``Fh * 4**levels``), T texels
    covered.

    Attributes:
        levels: subdivisions.
        faces: (F, 3) int64, the face model's head-surface faces subdivided (same order and
            indices as :attr:`avatar.synth.heads.HeadMesh.faces` at the same ``levels``).
        operator: (N, Vh) scipy sparse CSR, ``operator @ coarse`` the subdivided vertices.
        parent: (N, 3) int64 coarse vertex indices of each vertex; weight: (N, 3) float32
            (>= 0, sum 1): ``vertex = sum(weight * coarse[parent])`` (exact for any
            per-vertex attribute interpolated linearly).
        vertex_uv: (N, 2) float32 texel coordinates (x, y; pixel centres at +0.5) of each
            vertex on the island, NaN elsewhere; vertex_in: (N,) bool, on the island and
            inside the window.
        texel: (T,) int64 flat texel index ``y * width + x`` of the covered texels; face: (T,)
            int64 the face covering it; bary: (T, 3) float64 barycentric coordinates in it.
        valid: (height, width) bool, the covered texels.
        fill: (2, height, width) int64 row and column of the nearest valid texel of each texel
            (to extend a map past the island's edge before sampling it bilinearly).
    """

    levels: int
    faces: np.ndarray
    operator: object
    parent: np.ndarray
    weight: np.ndarray
    vertex_uv: np.ndarray
    vertex_in: np.ndarray
    texel: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    valid: np.ndarray
    fill: np.ndarray


@dataclass(frozen=True, eq=False)
class DetailDomain:
    """The face's UV map window (see the module docstring).

    Attributes:
        width, height: map size, texels.
        u0, v1: atlas coordinates of the window's left and top edges; texel_uv: atlas units
            per texel (the same on both axes).
        island_faces: (Fi,) int64 indices (into the first Fh face-model faces) of the main skin
            island's faces.
        corner_uv: (Fh, 3, 2) float64 atlas UVs of the head-surface faces' corners.
        num_head_vertices: Vh; num_head_faces: Fh.
        uv_channels: (2, height, width) float32 the texel centres' atlas position scaled to
            [-1, 1] across the window (network input channels).
    """

    width: int
    height: int
    u0: float
    v1: float
    texel_uv: float
    island_faces: np.ndarray
    corner_uv: np.ndarray
    num_head_vertices: int
    num_head_faces: int
    uv_channels: np.ndarray
    _tables: dict = field(default_factory=dict, init=False, repr=False)

    def to_texels(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) atlas (u, v) -> (..., 2) float64 texel coordinates (x right, y down)."""
        uv = np.asarray(uv, np.float64)
        return np.stack(((uv[..., 0] - self.u0) / self.texel_uv,
                         (self.v1 - uv[..., 1]) / self.texel_uv), axis=-1)

    def table(self, levels: int) -> LevelTable:
        """The :class:`LevelTable` of ``levels`` subdivisions (built once, ~1 s at 2)."""
        levels = int(levels)
        if not 0 <= levels <= 3:
            raise ValueError(f"levels must be in [0, 3], got {levels}")
        if levels not in self._tables:
            self._tables[levels] = _level_table(self, levels)
        return self._tables[levels]


def _level_table(domain: DetailDomain, levels: int) -> LevelTable:
    import scipy.ndimage

    from avatar.face.model import load_face_model

    fm = load_face_model()
    vh, fh = domain.num_head_vertices, domain.num_head_faces
    faces, op = subdivide(fm.faces[:fh], vh, levels)
    op = op.tocsr()
    n = op.shape[0]
    parent = np.zeros((n, 3), np.int64)
    weight = np.zeros((n, 3), np.float32)
    counts = np.diff(op.indptr)
    if counts.max() > 3:
        raise RuntimeError("midpoint subdivision gave a vertex with more than 3 parents")
    for k in range(3):
        has = counts > k
        parent[has, k] = op.indices[op.indptr[:-1][has] + k]
        weight[has, k] = op.data[op.indptr[:-1][has] + k]
    parent[counts == 1, 1:] = parent[counts == 1, :1]
    root, bary = subdivision_barycentrics(fh, levels)
    on_island = np.zeros(fh, bool)
    on_island[domain.island_faces] = True
    island = np.flatnonzero(on_island[root])
    corner_tex = domain.to_texels(np.einsum("fkc,fcd->fkd", bary[island],
                                            domain.corner_uv[root[island]]))
    vertex_uv = np.full((n, 2), np.nan, np.float32)
    vertex_uv[faces[island].ravel()] = corner_tex.reshape(-1, 2)
    w, h = domain.width, domain.height
    inside = ((vertex_uv[:, 0] >= 0) & (vertex_uv[:, 0] <= w)
              & (vertex_uv[:, 1] >= 0) & (vertex_uv[:, 1] <= h))
    # Texels: exactly in the coarse island faces, then down the subdivision.
    coarse = domain.island_faces
    texel, cf, cb = covered_pixels(domain.to_texels(domain.corner_uv[coarse]), w, h)
    face, tb = descend(coarse[cf], cb, fh, levels)
    valid = np.zeros(h * w, bool)
    valid[texel] = True
    valid = valid.reshape(h, w)
    _, fill = scipy.ndimage.distance_transform_edt(~valid, return_indices=True)
    return LevelTable(levels=levels, faces=faces, operator=op, parent=parent, weight=weight,
                      vertex_uv=vertex_uv, vertex_in=inside, texel=texel,
                      face=face, bary=tb, valid=valid, fill=fill)


@functools.lru_cache(maxsize=2)
def detail_domain(width: int = MAP_SIZE[0], height: int = MAP_SIZE[1]) -> DetailDomain:
    """The process-wide :class:`DetailDomain` of a ``width`` x ``height`` map (built on first
    use from the face model and the body model's atlas, ~3 s)."""
    import scipy.sparse
    from scipy.sparse.csgraph import connected_components

    from avatar.body.arrays import load_body_arrays
    from avatar.face.model import SKIN, load_face_model

    if width < 16 or height < 16 or width % 8 or height % 8:
        raise ValueError(f"the map must be at least 16 x 16 and a multiple of 8, got "
                         f"{width} x {height}")
    fm, body = load_face_model(), load_body_arrays()
    fh = len(fm.body_face)
    uv_index = body.face_uv[fm.body_face]  # (Fh, 3)
    corner_uv = body.uv[uv_index].astype(np.float64)
    skin = np.flatnonzero(fm.face_part[:fh] == SKIN)
    e = uv_index[skin]
    m = len(body.uv)
    graph = scipy.sparse.coo_matrix(
        (np.ones(3 * len(skin)), (e.ravel(), e[:, [1, 2, 0]].ravel())), shape=(m, m))
    _, label = connected_components(graph, directed=False)
    comp = label[e[:, 0]]
    ids, counts = np.unique(comp, return_counts=True)
    island = skin[comp == ids[np.argmax(counts)]]
    mean = fm.vertices(np.zeros((1, fm.num_identity), np.float32))[0]
    centroid = mean[fm.faces[island]].mean(axis=1)
    front = island[centroid[:, 2] > FRONT_Z_M]
    pts = corner_uv[front].reshape(-1, 2)
    lo, hi = pts.min(axis=0) - WINDOW_MARGIN, pts.max(axis=0) + WINDOW_MARGIN
    texel_uv = float(max((hi[0] - lo[0]) / width, (hi[1] - lo[1]) / height))
    centre = (lo + hi) / 2.0
    u0 = float(centre[0] - width * texel_uv / 2.0)
    v1 = float(centre[1] + height * texel_uv / 2.0)
    xs = (np.arange(width) + 0.5) / width * 2.0 - 1.0
    ys = 1.0 - (np.arange(height) + 0.5) / height * 2.0  # +1 at the top (v up)
    uv_channels = np.stack(np.broadcast_arrays(xs[None, :], ys[:, None])).astype(np.float32)
    return DetailDomain(width=int(width), height=int(height), u0=u0, v1=v1, texel_uv=texel_uv,
                        island_faces=island, corner_uv=corner_uv,
                        num_head_vertices=fm.num_head_vertices, num_head_faces=fh,
                        uv_channels=uv_channels)


def rasterize_vertex_values(values: np.ndarray, levels: int,
                            domain: DetailDomain | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex values of the subdivided head -> a map (barycentric interpolation).

    Args:
        values: (N,) or (N, C) per vertex of the head surface subdivided ``levels`` times
            (:attr:`LevelTable.faces` / :attr:`avatar.synth.heads.HeadMesh` order).
        levels: subdivisions; domain: default :func:`detail_domain`.

    Returns:
        map (H, W) or (H, W, C) float32 (0 off the island) and valid (H, W) bool.
    """
    domain = domain or detail_domain()
    tab = domain.table(levels)
    vals = np.asarray(values)
    n = tab.operator.shape[0]
    if vals.shape[0] != n or vals.ndim not in (1, 2):
        raise ValueError(f"values must have shape (N,) or (N, C) with N = {n} (the head "
                         f"subdivided {levels} times), got {vals.shape}")
    flat = vals.reshape(n, -1).astype(np.float64)
    out = np.zeros((domain.height * domain.width, flat.shape[1]), np.float32)
    out[tab.texel] = np.einsum("tk,tkc->tc", tab.bary, flat[tab.faces[tab.face]])
    out = out.reshape(domain.height, domain.width, -1)
    return (out[..., 0] if vals.ndim == 1 else out), tab.valid


def extend_map(values: np.ndarray, levels: int, domain: DetailDomain | None = None) -> np.ndarray:
    """(H, W) map -> the same with every texel off the island set to its nearest valid one."""
    domain = domain or detail_domain()
    fill = domain.table(levels).fill
    return np.asarray(values)[fill[0], fill[1]]


def sample_map(values: np.ndarray, levels: int, domain: DetailDomain | None = None) -> np.ndarray:
    """A map -> per-vertex values of the subdivided head (bilinear at the vertices' UVs).

    Args:
        values: (H, W) float map; texels off the island are ignored (the map is first
            extended from its valid texels, :func:`extend_map`).
        levels: subdivisions of the head whose vertices are sampled.

    Returns:
        (N,) float32, 0 for vertices off the island or outside the window.
    """
    domain = domain or detail_domain()
    tab = domain.table(levels)
    m = np.asarray(values, np.float32)
    if m.shape != (domain.height, domain.width):
        raise ValueError(f"the map must be ({domain.height}, {domain.width}), got {m.shape}")
    m = np.ascontiguousarray(extend_map(m, levels, domain))
    out = np.zeros(len(tab.vertex_uv), np.float32)
    idx = np.flatnonzero(tab.vertex_in)
    xy = tab.vertex_uv[idx].astype(np.float64) - 0.5
    out[idx] = bilinear(m, xy[:, 0], xy[:, 1])
    return out


# ----------------------------------------------------------------------------------------------
# Unwrapping the photo


@dataclass(frozen=True, eq=False)
class Unwrapped:
    """The photo unwrapped onto the coarse head's UV map.

    Attributes:
        rgb: (H, W, 3) uint8, the photo at each texel's point (0 where not visible).
        facing: (H, W) float32 in [0, 1], cosine between the coarse normal and the direction
            to the camera where visible, else 0.
        visible: (H, W) bool.
        valid: (H, W) bool, texels on the island.
        px_per_texel: median photo pixels per texel (the photo was low-passed when above 1).
    """

    rgb: np.ndarray
    facing: np.ndarray
    visible: np.ndarray
    valid: np.ndarray
    px_per_texel: float


def unwrap_projected(rgb: np.ndarray, pixels: np.ndarray, facing: np.ndarray, depth: np.ndarray,
                     domain: DetailDomain | None = None) -> Unwrapped:
    """Unwrap a photo given the coarse head's projection (any camera).

    Args:
        rgb: (h, w, 3) uint8 photo.
        pixels: (Vh, 2) float pixels (u right, v down) of the coarse head's vertices.
        facing: (Vh,) cosine between each vertex's outward normal and its direction to the
            camera.
        depth: (Vh,) metres, larger = nearer the camera (for the occlusion test).
        domain: default :func:`detail_domain`.

    Returns:
        :class:`Unwrapped`.
    """
    import cv2

    from avatar.geometry.raster import depth_buffer

    domain = domain or detail_domain()
    tab = domain.table(0)
    img = np.asarray(rgb)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"rgb must be an (h, w, 3) uint8 image, got {img.shape} {img.dtype}")
    vh = domain.num_head_vertices
    px = np.asarray(pixels, np.float64)
    for name, a, shape in (("pixels", px, (vh, 2)), ("facing", facing, (vh,)),
                           ("depth", depth, (vh,))):
        if np.shape(a) != shape or not np.isfinite(a).all():
            raise ValueError(f"{name} must be finite with shape {shape}, got {np.shape(a)}")
    fm_faces = tab.faces  # level 0: the head-surface faces
    h, w = img.shape[:2]
    # Per texel: pixel, facing and depth by barycentric interpolation over the coarse faces.
    tri = fm_faces[tab.face]
    tpx = np.einsum("tk,tkc->tc", tab.bary, px[tri])
    tfacing = np.einsum("tk,tk->t", tab.bary, np.asarray(facing, np.float64)[tri])
    tdepth = np.einsum("tk,tk->t", tab.bary, np.asarray(depth, np.float64)[tri])
    # Occlusion: a depth buffer of the whole coarse head over its bounding box in the photo.
    lo = np.floor(np.clip(px.min(axis=0) - 2, 0, [w, h])).astype(int)
    hi = np.ceil(np.clip(px.max(axis=0) + 2, 0, [w, h])).astype(int)
    bw, bh = max(int(hi[0] - lo[0]), 1), max(int(hi[1] - lo[1]), 1)
    zbuf = depth_buffer(px - lo, np.asarray(depth, np.float64), fm_faces, bw, bh)
    ix = np.floor(tpx[:, 0] - lo[0]).astype(np.int64)
    iy = np.floor(tpx[:, 1] - lo[1]).astype(np.int64)
    on = (ix >= 0) & (iy >= 0) & (ix < bw) & (iy < bh) & (tpx[:, 0] >= 0) & (tpx[:, 1] >= 0) \
        & (tpx[:, 0] < w) & (tpx[:, 1] < h)
    z = np.full(len(tpx), -np.inf)
    z[on] = zbuf[iy[on], ix[on]]
    vis = on & (tfacing > 0.05) & (tdepth >= z - DEPTH_TOLERANCE_M)
    # Low-pass the photo when a texel spans more than a pixel (sizes from the coarse faces).
    cu = domain.to_texels(domain.corner_uv[domain.island_faces])
    cp = px[fm_faces[domain.island_faces]]
    a_tex = np.abs(np.cross(cu[:, 1] - cu[:, 0], cu[:, 2] - cu[:, 0]))
    a_px = np.abs(np.cross(cp[:, 1] - cp[:, 0], cp[:, 2] - cp[:, 0]))
    good = a_tex > 1e-9
    ratio = float(np.sqrt(np.median(a_px[good] / a_tex[good]))) if good.any() else 1.0
    src = img[lo[1]:lo[1] + bh, lo[0]:lo[0] + bw]
    if ratio > 1.0 and src.size:
        src = cv2.GaussianBlur(src, (0, 0), 0.5 * ratio)
    out = np.zeros((domain.height * domain.width, 3), np.uint8)
    if vis.any() and src.size:
        got = bilinear(src, tpx[vis, 0] - lo[0] - 0.5, tpx[vis, 1] - lo[1] - 0.5)
        out[tab.texel[vis]] = np.clip(np.round(got), 0, 255).astype(np.uint8)
    fac = np.zeros(domain.height * domain.width, np.float32)
    fac[tab.texel[vis]] = np.clip(tfacing[vis], 0.0, 1.0)
    visible = np.zeros(domain.height * domain.width, bool)
    visible[tab.texel[vis]] = True
    shape = (domain.height, domain.width)
    return Unwrapped(rgb=out.reshape(*shape, 3), facing=fac.reshape(shape),
                     visible=visible.reshape(shape), valid=tab.valid, px_per_texel=ratio)


def _check_head(head_vertices, domain: DetailDomain) -> np.ndarray:
    v = np.asarray(head_vertices, np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < domain.num_head_vertices:
        raise ValueError(f"head_vertices must be (V, 3) with V >= {domain.num_head_vertices} "
                         f"(the face model's head surface first), got {v.shape}")
    v = v[:domain.num_head_vertices]
    if not np.isfinite(v).all():
        raise ValueError("head_vertices must be finite")
    return v


def unwrap(rgb: np.ndarray, params, head_vertices: np.ndarray,
           domain: DetailDomain | None = None) -> Unwrapped:
    """Unwrap a photo onto the UV map of a fitted head.

    Args:
        rgb: (h, w, 3) uint8 the image ``params`` refers to (the photo or a crop).
        params: :class:`avatar.face.params.FaceParams` of the head in that image's pixels.
        head_vertices: (V, 3) metres, head frame (:meth:`FaceModel.vertices`; the first Vh,
            the head surface, are used; eyeballs ignored).

    Returns:
        :class:`Unwrapped`.
    """
    from avatar.geometry.mesh import vertex_normals

    domain = domain or detail_domain()
    v = _check_head(head_vertices, domain)
    r = np.asarray(params.rotation, np.float64)
    n = vertex_normals(v, domain.table(0).faces).astype(np.float64)
    view_n = n @ r.T
    depth = (v @ r.T)[:, 2]
    return unwrap_projected(rgb, params.project(v), view_n[:, 2], depth, domain)


def network_input(unwrapped: Unwrapped, domain: DetailDomain | None = None) -> np.ndarray:
    """(8, H, W) float32 network input (see the module docstring for the channels)."""
    import cv2

    domain = domain or detail_domain()
    rgb = unwrapped.rgb.astype(np.float32) / 255.0
    vis = unwrapped.visible
    x = np.zeros((INPUT_CHANNELS, domain.height, domain.width), np.float32)
    if vis.sum() > 16:
        sel = rgb[vis]
        mean, std = sel.mean(axis=0), sel.std(axis=0).mean() + 1e-3
        x[:3] = np.where(vis[None], np.clip((rgb - mean) / std, -4, 4).transpose(2, 0, 1), 0)
        x[3] = unwrapped.facing
    x[4] = unwrapped.valid
    x[5:7] = domain.uv_channels
    if vis.any():
        lum = rgb.mean(axis=2)
        wv = vis.astype(np.float32)
        local = cv2.GaussianBlur(lum * wv, (0, 0), 2.0) / np.maximum(
            cv2.GaussianBlur(wv, (0, 0), 2.0), 1e-3)
        x[7] = np.where(vis, np.clip(DETAIL_GAIN * (lum - local), -4, 4), 0)
    return x


# ----------------------------------------------------------------------------------------------
# Networks


class OnnxDetailNetwork:
    """The detail network's ONNX graph in onnxruntime.

    Args:
        path: the ``.onnx`` file; config: its registry ``config`` (map size, ``max_mm``).
        threads: onnxruntime intra-op threads.
    """

    def __init__(self, path, config: dict, threads: int = 2):
        from avatar.registry import onnx_session

        self.session = onnx_session(path, threads)
        self.config = dict(config)

    def predict(self, x: np.ndarray) -> np.ndarray:
        """(8, H, W) float32 input -> (H, W) float32 displacement, mm."""
        return self.session.run(None, {"image": x[None].astype(np.float32)})[0][0, 0]


class TorchDetailNetwork:
    """The same interface over a torch :class:`avatar.models.face_detail.DetailUNet`."""

    def __init__(self, net):
        self.net = net.eval()
        self.config = net.config.to_dict()

    def predict(self, x: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            return self.net(torch.from_numpy(np.ascontiguousarray(x[None], np.float32)))[0, 0] \
                .numpy()


def checked_weight(name: str, role: str) -> tuple[Path, dict]:
    """A registry entry's file, checked against its sha256: (path, entry).

    Raises:
        DependencyError: ``name`` not in the registry, the file missing, or a checksum
            mismatch.
    """
    from avatar.registry import checked_file

    return checked_file(name, REGISTRY_KIND, role)


@functools.lru_cache(maxsize=4)
def load_detail_network(name: str = "face_detail", threads: int = 2) -> OnnxDetailNetwork:
    """The shipped detail network ``name`` from the registry (sha256-checked, cached).

    Raises:
        DependencyError: not in the registry, its file missing or damaged.
    """
    path, entry = checked_weight(name, "onnx")
    return OnnxDetailNetwork(path, entry["config"], threads)


# ----------------------------------------------------------------------------------------------
# The detailed surface


@dataclass(frozen=True, eq=False)
class DetailedFace:
    """The head surface with its fine detail (head frame, metres).

    Sizes: N = vertices of the head surface (the face model's first Vh) subdivided ``levels``
    times, the Vh coarse ones first; F = Fh * 4**levels. The eyeballs are not included (keep
    the face model's own: they carry no detail).

    Attributes:
        vertices: (N, 3) float32 the subdivided coarse surface displaced along its normals.
        faces: (F, 3) int64 (outward-facing; :attr:`avatar.synth.heads.HeadMesh.faces` order).
        displacement: (N,) float32 metres along ``normals`` (0 off the map).
        normals: (N, 3) float32 unit outward normals of the subdivided *coarse* surface.
        parent: (N, 3) int64 coarse vertex indices; weight: (N, 3) float32 (sum 1):
            ``attribute = sum(weight[..., None] * coarse_attribute[parent], axis=1)``.
        displacement_map: (H, W) float32 mm, the map that was applied.
        levels: subdivisions; seconds: wall time per step.
    """

    vertices: np.ndarray
    faces: np.ndarray
    displacement: np.ndarray
    normals: np.ndarray
    parent: np.ndarray
    weight: np.ndarray
    displacement_map: np.ndarray
    levels: int
    seconds: dict = field(default_factory=dict)


def predict_map(network, rgb: np.ndarray, params, head_vertices: np.ndarray,
                domain: DetailDomain | None = None) -> np.ndarray:
    """(H, W) float32 displacement map, mm, predicted from a photo (see :func:`unwrap`)."""
    domain = domain or detail_domain()
    return np.asarray(network.predict(network_input(unwrap(rgb, params, head_vertices, domain),
                                                    domain)), np.float32)


def apply_map(head_vertices: np.ndarray, displacement_map: np.ndarray | None, levels: int = 2,
              domain: DetailDomain | None = None) -> DetailedFace:
    """Subdivide the coarse head surface and displace it by a map.

    Args:
        head_vertices: (V, 3) metres, any frame (the first Vh are used).
        displacement_map: (H, W) mm, or None: no displacement (the subdivided coarse head).
        levels: subdivisions (0..3).

    Returns:
        :class:`DetailedFace` (in the frame of ``head_vertices``).
    """
    from avatar.geometry.mesh import vertex_normals

    domain = domain or detail_domain()
    t0 = time.perf_counter()
    v = _check_head(head_vertices, domain)
    tab = domain.table(levels)
    sub = np.asarray(tab.operator @ v)
    normals = vertex_normals(sub, tab.faces).astype(np.float64)
    if displacement_map is None:
        dmap = np.zeros((domain.height, domain.width), np.float32)
        disp = np.zeros(len(sub), np.float32)
    else:
        dmap = np.asarray(displacement_map, np.float32)
        if not np.isfinite(dmap).all():
            raise ValueError("the displacement map must be finite")
        disp = sample_map(dmap, levels, domain) * 1e-3
    out = sub + disp[:, None].astype(np.float64) * normals
    return DetailedFace(vertices=out.astype(np.float32), faces=tab.faces,
                        displacement=disp.astype(np.float32),
                        normals=normals.astype(np.float32), parent=tab.parent,
                        weight=tab.weight, displacement_map=dmap, levels=int(levels),
                        seconds={"apply": time.perf_counter() - t0})


def detail_surface(network, rgb: np.ndarray, params, head_vertices: np.ndarray,
                   levels: int = 2, domain: DetailDomain | None = None) -> DetailedFace:
    """The fitted head with the detail the network sees in the photo.

    Args:
        network: from :func:`load_detail_network` (or a :class:`TorchDetailNetwork`); None:
            no detail (the subdivided coarse head: the analytic path).
        rgb: (h, w, 3) uint8 the image ``params`` refers to (photo pixels).
        params: :class:`avatar.face.params.FaceParams` of the fitted head in ``rgb``.
        head_vertices: (V, 3) float metres, head frame, the fitted head
            (:meth:`FaceModel.vertices`, eyeballs optional and ignored).
        levels: subdivisions of the result (2: ~1 mm edges, 67k vertices).

    Returns:
        :class:`DetailedFace`, head frame.

    Raises:
        ValueError: inputs of the wrong shape or not finite.
    """
    domain = domain or detail_domain()
    t0 = time.perf_counter()
    dmap = None if network is None else predict_map(network, rgb, params, head_vertices, domain)
    t1 = time.perf_counter()
    face = apply_map(head_vertices, dmap, levels, domain)
    face.seconds.update(predict=t1 - t0, total=time.perf_counter() - t0)
    return face

"""The body-network stage: network inputs, body-relative features, and the clothed surface.

Frames:
* **world**: metres, +Y up, the orthographic photo camera looks down -Z
  (:class:`avatar.fitting.body.Camera`: ``u = scale * x + cx``, ``v = -scale * y + cy``).
* **crop** (the network's): a square window of the photo around the person, ``S`` x ``S``
  pixels (:class:`CropFrame`). A world point maps to ``x_n = (u - cx) / half``,
  ``y_n = (v - cy) / half`` (``grid_sample`` order and convention, [-1, 1] across the crop) and
  ``z_n = scale * (z - z_ref) / half`` with ``z_ref`` the depth of the fitted body's centre;
  so one unit is ``half / scale`` metres on every axis.

The same functions make the training samples (``scripts/train_body.py``, with the true camera
and a perturbed true body standing in for the fit) and the inputs of ``avatar build`` (with the
fitted camera and body), so the network sees one distribution of inputs.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from avatar.errors import BodyNetworkError, MeshError
from avatar.records import Surface
from avatar.registry import available, checked_file, entry, onnx_session

#: Signed distances are clipped to this many metres and divided by it (so in [-1, 1]).
SDF_RANGE_M = 0.15
#: Body-SDF grid spacing, metres.
SDF_SPACING_M = 0.015
#: Nodes a side of the blocks in which :class:`BodyField` computes its grid on demand.
BLOCK_NODES = 4
#: Margin of the extraction volume (and of training's uniform points) around the body's depth,
#: metres.
DEPTH_MARGIN_M = 0.3


@dataclass(frozen=True)
class CropFrame:
    """The network's square window on the photo.

    Attributes:
        cx, cy: window centre, photo pixels (continuous; pixel (x, y) covers [x, x+1)).
        half: half the window side, photo pixels.
        size: the crop's side in network pixels (S).
    """

    cx: float
    cy: float
    half: float
    size: int

    def affine(self) -> np.ndarray:
        """(2, 3) map from crop pixel centres to photo pixel centres (cv2 convention)."""
        k = 2.0 * self.half / self.size
        return np.array([[k, 0.0, self.cx - self.half + 0.5 * k - 0.5],
                         [0.0, k, self.cy - self.half + 0.5 * k - 0.5]])

    def to_dict(self) -> dict:
        return {"cx": self.cx, "cy": self.cy, "half": self.half, "size": self.size}


def crop_frame(mask: np.ndarray, size: int = 256, margin: float = 1.12) -> CropFrame:
    """The window around a person's mask: centred on its bounding box, ``margin`` times its
    longer side. ``mask``: (H, W) bool. Raises BodyNetworkError for an empty mask."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        raise BodyNetworkError("the person mask is empty: the body network has nothing to read")
    x0, x1, y0, y1 = xs.min(), xs.max() + 1.0, ys.min(), ys.max() + 1.0
    half = 0.5 * margin * max(x1 - x0, y1 - y0, 8.0)
    return CropFrame(float(0.5 * (x0 + x1)), float(0.5 * (y0 + y1)), float(half), int(size))


def crop_image(image: np.ndarray, frame: CropFrame, nearest: bool = False) -> np.ndarray:
    """Resample (H, W[, C]) into the (S, S[, C]) window (zeros outside the photo)."""
    flags = (cv2.INTER_NEAREST if nearest else cv2.INTER_AREA if frame.half * 2 > frame.size
             else cv2.INTER_LINEAR) | cv2.WARP_INVERSE_MAP
    if flags & ~cv2.WARP_INVERSE_MAP == cv2.INTER_AREA:  # warpAffine has no area filter
        scale = frame.size / (2.0 * frame.half)
        small = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        sub = CropFrame(frame.cx * scale, frame.cy * scale, frame.half * scale, frame.size)
        return cv2.warpAffine(small, sub.affine(), (frame.size, frame.size),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return cv2.warpAffine(image, frame.affine(), (frame.size, frame.size), flags=flags,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


@dataclass(frozen=True)
class Normaliser:
    """World <-> crop-normalised coordinates (see the module docstring)."""

    scale: float
    cam_cx: float
    cam_cy: float
    frame: CropFrame
    z_ref: float

    def to_crop(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world metres -> (N, 3) float32 crop units."""
        p = np.asarray(points, np.float64)
        f = self.frame
        x = (self.scale * p[:, 0] + self.cam_cx - f.cx) / f.half
        y = (-self.scale * p[:, 1] + self.cam_cy - f.cy) / f.half
        z = self.scale * (p[:, 2] - self.z_ref) / f.half
        return np.stack((x, y, z), axis=1).astype(np.float32)

    def to_world(self, q: np.ndarray) -> np.ndarray:
        """(N, 3) crop units -> (N, 3) float64 world metres."""
        q = np.asarray(q, np.float64)
        f = self.frame
        x = (q[:, 0] * f.half + f.cx - self.cam_cx) / self.scale
        y = -(q[:, 1] * f.half + f.cy - self.cam_cy) / self.scale
        z = q[:, 2] * f.half / self.scale + self.z_ref
        return np.stack((x, y, z), axis=1)

    @property
    def metres_per_unit(self) -> float:
        return self.frame.half / self.scale


class BodyField:
    """Signed distance and outward normal of the fitted body, from a grid.

    The distance (exact, signed by winding numbers: inside also where the posed body
    overlaps itself) is sampled on a regular grid of ``spacing`` metres around the body and
    read back trilinearly; the normal is the normalised gradient of that grid. Outside the
    grid the distance grows with the distance to the grid's box. A query ~0.3 us; the grid's
    nodes ~2-6 us each, so they are computed on demand: in blocks of :data:`BLOCK_NODES`
    nodes a side, each the first time a query reads it (the query's cell corners and their
    neighbours, the gradient's differences). Every
    read is what a grid computed everywhere holds, and the nodes no query comes near (the
    air round the body beyond the octree's band, and beyond the silhouette) are never
    computed.

    Args:
        vertices: (V, 3) world metres; faces: (F, 3) int (a closed surface).
        spacing: grid spacing, metres; margin: grid padding around the body, metres.
        eager: compute every node now (training, which queries everywhere).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, spacing: float = SDF_SPACING_M,
                 margin: float = 0.1, eager: bool = False):
        self.vertices = np.ascontiguousarray(vertices, np.float64)
        self.faces = np.ascontiguousarray(faces, np.int64)
        self.lo = self.vertices.min(axis=0) - margin
        hi = self.vertices.max(axis=0) + margin
        self.spacing = float(spacing)
        self.shape = tuple(int(np.ceil((hi[i] - self.lo[i]) / spacing)) + 1 for i in range(3))
        self.sdf = np.full(self.shape, np.nan, np.float32)  #: NaN where not yet computed
        self._grad = None
        self._tree = self._inside = None  # made at the first nodes computed
        self._done = np.zeros(tuple(-(-n // BLOCK_NODES) for n in self.shape), bool)
        if eager:
            self._compute(np.argwhere(~self._done))

    @property
    def computed(self) -> float:
        """The share of the grid's nodes computed so far."""
        return float(np.isfinite(self.sdf).mean())

    @property
    def grad(self) -> np.ndarray:
        """(X, Y, Z, 3) float32 the distance's gradient on the grid (NaN beside uncomputed
        nodes)."""
        if self._grad is None:
            self._grad = np.stack(np.gradient(self.sdf, self.spacing), axis=-1).astype(
                np.float32)
        return self._grad

    def _compute(self, blocks: np.ndarray) -> None:
        """Compute the nodes of ``blocks`` (M, 3) block indices: the exact distance (libigl's
        AABB tree, one call), signed by the grid's winding numbers (by rays, for the whole
        grid at the first call: :func:`~avatar.geometry.winding.grid_winding`, the sign
        libigl's winding-number test gives, in ~0.02 s for the grid)."""
        from avatar.geometry.closest import MeshTree
        from avatar.geometry.winding import grid_winding

        if self._tree is None:
            self._tree = MeshTree(self.vertices, self.faces)
            self._inside = grid_winding(self.vertices, self.faces, self.lo, self.spacing,
                                        self.shape) > 0
        b = BLOCK_NODES
        inner = np.stack(np.meshgrid(*[np.arange(b)] * 3, indexing="ij"), -1).reshape(-1, 3)
        nodes = (blocks[:, None, :] * b + inner[None]).reshape(-1, 3)
        nodes = nodes[(nodes < np.array(self.shape)).all(axis=1)]
        points = self.lo + self.spacing * nodes
        distance = self._tree.closest(points)[0]
        inside = self._inside[nodes[:, 0], nodes[:, 1], nodes[:, 2]]
        self.sdf[nodes[:, 0], nodes[:, 1], nodes[:, 2]] = np.where(inside, -distance,
                                                                   distance).astype(np.float32)
        self._done[blocks[:, 0], blocks[:, 1], blocks[:, 2]] = True
        self._grad = None

    def _ensure(self, corner: np.ndarray) -> None:
        """Compute the blocks that trilinear reads of cells ``corner`` (N, 3) node indices
        need: the nodes ``corner - 1 .. corner + 2`` on each axis."""
        upper = np.array(self.shape) - 1
        lo = np.clip(corner - 1, 0, upper) // BLOCK_NODES
        hi = np.clip(corner + 2, 0, upper) // BLOCK_NODES
        need = np.zeros_like(self._done)
        for pick in range(8):  # a read spans at most two blocks on each axis
            c = np.where([(pick >> k) & 1 for k in range(3)], hi, lo)
            need[c[:, 0], c[:, 1], c[:, 2]] = True
        new = np.argwhere(need & ~self._done)
        if len(new):
            self._compute(new)

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world metres -> signed distance (N,) metres (> 0 outside), normal (N, 3)."""
        p = (np.asarray(points, np.float64) - self.lo) / self.spacing
        upper = np.array(self.shape) - 1
        c = np.clip(p, 0, upper)
        outside = np.linalg.norm((p - c) * self.spacing, axis=1)
        i0 = np.minimum(np.floor(c).astype(np.int64), upper - 1)
        self._ensure(i0)
        t = (c - i0).astype(np.float32)
        sdf = np.zeros(len(p), np.float32)
        grad = np.zeros((len(p), 3), np.float32)
        _, sy, sz = self.shape
        base = (i0[:, 0] * sy + i0[:, 1]) * sz + i0[:, 2]  # flat index of the cell's corner 0
        flat_sdf, flat_grad = self.sdf.reshape(-1), self.grad.reshape(-1, 3)
        for dx in (0, 1):
            wx = t[:, 0] if dx else 1 - t[:, 0]
            for dy in (0, 1):
                wy = t[:, 1] if dy else 1 - t[:, 1]
                for dz in (0, 1):
                    wz = t[:, 2] if dz else 1 - t[:, 2]
                    w = wx * wy * wz
                    corner = base + ((dx * sy + dy) * sz + dz)
                    sdf += w * flat_sdf[corner]
                    grad += w[:, None] * flat_grad[corner]
        normal = grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-6)
        return sdf + outside.astype(np.float32), normal


#: How far (metres) clothing, hair and shoes may reach out from each limb group of the naked
#: body (:data:`avatar.body.model.LIMB_GROUPS` order: head, torso, arm.L, arm.R, leg.L, leg.R):
#: hair and hoods, coats, sleeves, skirts and dresses. Anything the network puts farther out
#: is outside: the fins and slabs a single photo cannot support.
GARMENT_REACH_M = (0.16, 0.16, 0.08, 0.08, 0.30, 0.30)


class GarmentReach:
    """(N, 3) world points -> (N,) metres: how far out clothing may reach there, that of the
    limb group of the nearest naked-body vertex (:data:`GARMENT_REACH_M`)."""

    def __init__(self, vertices: np.ndarray, groups: np.ndarray):
        from scipy.spatial import cKDTree

        self.tree = cKDTree(np.asarray(vertices, np.float64))
        self.limit = np.asarray(GARMENT_REACH_M, np.float32)[np.asarray(groups, np.int64)]

    def __call__(self, points: np.ndarray) -> np.ndarray:
        return self.limit[self.tree.query(np.asarray(points, np.float64), workers=-1)[1]]


def body_point_features(field: BodyField, points_world: np.ndarray) -> np.ndarray:
    """(N, 4) float32: clipped signed distance / :data:`SDF_RANGE_M`, then the body normal."""
    return body_features(*field.query(points_world))


def body_features(sdf: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """(N,) signed distance (metres), (N, 3) normal -> the network's (N, 4) float32 body
    features (:func:`body_point_features` of points already queried)."""
    return np.concatenate((np.clip(sdf / SDF_RANGE_M, -1, 1)[:, None], normal),
                          axis=1).astype(np.float32)


def body_normal_image(vertices: np.ndarray, faces: np.ndarray, norm: Normaliser,
                      side: str = "front") -> np.ndarray:
    """(S, S, 3) float32 world normals of a mesh as the crop sees it (0 elsewhere).

    ``side="front"``: the surface nearest the camera at each pixel (what the photo shows);
    ``"back"``: the farthest one (the person's back, its normals pointing away from the camera).
    """
    from avatar.geometry.mesh import vertex_normals
    from avatar.geometry.raster import rasterize

    if side not in ("front", "back"):
        raise ValueError(f"side must be 'front' or 'back', got {side!r}")
    s = norm.frame.size
    q = norm.to_crop(vertices)
    px = (q[:, :2] + 1.0) * (0.5 * s)
    depth = q[faces, 2].mean(axis=1)  # z_n grows towards the camera
    order = np.argsort(depth if side == "front" else -depth)  # the kept side drawn last
    pixel, face, bary = rasterize(px[faces], s, s, order)
    vn = vertex_normals(vertices, faces)
    n = np.einsum("ij,ijk->ik", bary, vn[faces[face]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
    out = np.zeros((s * s, 3), np.float32)
    out[pixel] = n
    return out.reshape(s, s, 3)


def repeat2(a: np.ndarray, axes: tuple = (0, 1)) -> np.ndarray:
    """Each pixel of a map repeated 2x2 along two axes (the predicted normal maps, at half
    the crop's resolution, brought to it; the same in training and at run time)."""
    return np.repeat(np.repeat(a, 2, axis=axes[0]), 2, axis=axes[1])


def network_image(rgb: np.ndarray, mask: np.ndarray, norm: Normaliser,
                  body_vertices: np.ndarray | None, body_faces: np.ndarray | None,
                  normals=None) -> np.ndarray:
    """(C, S, S) float32 network input: RGB and mask in [0, 1] (+ body normals in [-1, 1]).

    ``body_vertices`` None: the 4-channel input of the network without body features.
    ``normals`` (an :class:`OnnxNormalNetwork`, needs the body): 9 more channels, the body's
    back normal map and the predicted front and back normal maps of the clothed person.
    """
    crop_rgb = crop_image(rgb, norm.frame).astype(np.float32) / 255.0
    crop_mask = crop_image(mask.astype(np.uint8) * 255, norm.frame).astype(np.float32) / 255.0
    channels = [crop_rgb.transpose(2, 0, 1), crop_mask[None]]
    if body_vertices is not None:
        channels.append(body_normal_image(body_vertices, body_faces, norm).transpose(2, 0, 1))
        if normals is not None:
            back = body_normal_image(body_vertices, body_faces, norm, "back").transpose(2, 0, 1)
            # As stored for training: int8 at 1/127 (the maps' own precision there).
            quant = [np.round(c * 127) / 127 for c in channels[2:] + [back]]
            base = np.concatenate([channels[0], channels[1]] + quant, axis=0)
            pred = np.round(normals.predict(np.ascontiguousarray(base, np.float32)) * 127) / 127
            channels += [back, repeat2(pred, axes=(1, 2))]
    elif normals is not None:
        raise ValueError("the normal maps need the fitted body (body_vertices)")
    return np.ascontiguousarray(np.concatenate(channels, axis=0), np.float32)


def make_normaliser(mask: np.ndarray, camera, body_vertices: np.ndarray,
                    size: int = 256) -> Normaliser:
    """The crop of ``mask`` and the world<->crop map for an orthographic ``camera`` (``scale``,
    ``cx``, ``cy``), with the depth origin at the centre of the body's depth range."""
    z = np.asarray(body_vertices)[:, 2]
    return Normaliser(float(camera.scale), float(camera.cx), float(camera.cy),
                      crop_frame(mask, size), float(0.5 * (z.min() + z.max())))


# ----------------------------------------------------------------------------------------------
# Runtime: the shipped network through onnxruntime


class OnnxBodyNetwork:
    """The body network's two ONNX graphs (encoder, query head) in onnxruntime.

    Args:
        encoder_path, query_path: the ONNX files.
        config: the :class:`avatar.models.pifu.PifuConfig` they were exported with (as a dict).
        threads: onnxruntime intra-op threads.
        normals: the normal network whose maps the encoder reads (the config's
            ``normal_maps``), or None when it reads none.
    """

    def __init__(self, encoder_path, query_path, config: dict, threads: int = 2,
                 normals: "OnnxNormalNetwork | None" = None):
        if bool(config.get("normal_maps")) != (normals is not None):
            raise ValueError(f"the body network's config asks for normal maps "
                             f"{config.get('normal_maps')!r}; pass the normal network that "
                             "makes them (and only then)")
        self.normals = normals
        self.encoder = onnx_session(encoder_path, threads)
        self.head = onnx_session(query_path, threads)
        self.head_inputs = {i.name for i in self.head.get_inputs()}
        self.config = dict(config)
        self.body_features = bool(config.get("body_features", True))
        self.input_size = int(config.get("input_size", 256))

    def warm(self, chunk: int = 65536) -> None:
        """Run each graph once on zeros (the normal network's too): onnxruntime plans a
        session's memory on its first run of a shape, ~0.2 s here that a build's first
        :meth:`encode` and :meth:`query` would otherwise spend. Outputs are unaffected."""
        channels = int(self.encoder.get_inputs()[0].shape[1])
        size = self.input_size
        if self.normals is not None:
            self.normals.predict(np.zeros((10, size, size), np.float32))
        feats = self.encode(np.zeros((channels, size, size), np.float32))
        self.query(feats, np.zeros((chunk, 3), np.float32), np.zeros((chunk, 4), np.float32),
                   chunk=chunk)

    def encode(self, image: np.ndarray):
        """(C, S, S) float32 -> the two feature maps (batch 1)."""
        f_half, f_quarter = self.encoder.run(None, {"image": image[None].astype(np.float32)})
        return f_half, f_quarter

    def query(self, feats, points: np.ndarray, body: np.ndarray | None,
              chunk: int = 65536) -> np.ndarray:
        """(N, 3) crop-normalised points (+ (N, 4) body features) -> (N,) float32 logits."""
        out = np.empty(len(points), np.float32)
        for s in range(0, len(points), chunk):
            feed = {"f_half": feats[0], "f_quarter": feats[1],
                    "points": points[None, s:s + chunk].astype(np.float32)}
            if "body" in self.head_inputs:
                b = body[s:s + chunk] if body is not None else np.zeros((len(feed["points"][0]), 1))
                feed["body"] = b[None].astype(np.float32)
            out[s:s + chunk] = self.head.run(None, feed)[0][0]
        return out


class TorchBodyNetwork:
    """The same interface as :class:`OnnxBodyNetwork` over a torch
    :class:`avatar.models.pifu.PixelAlignedOccupancy` (training checks, parity tests)."""

    def __init__(self, net, normals: "TorchNormalNetwork | None" = None):
        if bool(net.config.normal_maps) != (normals is not None):
            raise ValueError("pass the normal network exactly when the body network's config "
                             "names one (normal_maps)")
        self.normals = normals
        self.net = net.eval()
        self.config = net.config.to_dict()
        self.body_features = bool(net.config.body_features)
        self.input_size = int(net.config.input_size)

    def encode(self, image: np.ndarray):
        import torch

        with torch.no_grad():
            return tuple(t.numpy() for t in self.net.encode(torch.from_numpy(image[None])))

    def query(self, feats, points: np.ndarray, body: np.ndarray | None,
              chunk: int = 65536) -> np.ndarray:
        import torch

        out = np.empty(len(points), np.float32)
        fh, fq = (torch.from_numpy(np.asarray(f)) for f in feats)
        with torch.no_grad():
            for s in range(0, len(points), chunk):
                p = torch.from_numpy(np.ascontiguousarray(points[s:s + chunk], np.float32))[None]
                b = (torch.from_numpy(np.ascontiguousarray(body[s:s + chunk], np.float32))[None]
                     if body is not None else p[..., :0])
                out[s:s + chunk] = self.net.query(fh, fq, p, b)[0].numpy()
        return out


class OnnxNormalNetwork:
    """The normal network's ONNX graph (:mod:`avatar.models.normals`) in onnxruntime."""

    def __init__(self, path, threads: int = 2):
        self.session = onnx_session(path, threads)

    def predict(self, image: np.ndarray) -> np.ndarray:
        """(10, S, S) float32 input -> (6, S/2, S/2) front and back unit normals."""
        return self.session.run(None, {"image": image[None]})[0][0]


class TorchNormalNetwork:
    """The same interface over a torch :class:`avatar.models.normals.NormalNet`."""

    def __init__(self, net):
        self.net = net.eval()

    def predict(self, image: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            return self.net(torch.from_numpy(image[None]))[0].numpy()


@functools.lru_cache(maxsize=4)
def load_normal_network(name: str, threads: int = 2) -> OnnxNormalNetwork:
    """The shipped normal network ``name``, checked against its sha256.

    Raises:
        DependencyError: not in the registry, the file missing, or a checksum mismatch.
    """
    return OnnxNormalNetwork(checked_file(name, "normals", "onnx")[0], threads)


@functools.lru_cache(maxsize=4)
def load_body_network(name: str = "body_pifu", threads: int = 2) -> OnnxBodyNetwork:
    """The shipped body network ``name`` from the registry, checked against its sha256 (and
    the normal network its config names, ``normal_maps``).

    Raises:
        DependencyError: not in the registry, a file missing, or a checksum mismatch.
    """
    paths = {role: checked_file(name, "body", role)[0] for role in ("encoder", "query")}
    config = entry(name, "body")["config"]
    normals = load_normal_network(config["normal_maps"], threads) \
        if config.get("normal_maps") else None
    return OnnxBodyNetwork(paths["encoder"], paths["query"], config, threads, normals)


def available_networks() -> frozenset[str]:
    """Names of the body networks installed (those whose files exist)."""
    return available("body")


# ----------------------------------------------------------------------------------------------
# The stage: photo + fitted body -> clothed surface


@dataclass(frozen=True)
class BodySurface:
    """The body network's surface.

    Attributes:
        vertices: (V, 3) float64 world metres; faces: (F, 3) int64 (one watertight,
            edge-manifold component, outward normals).
        queries: network evaluations; grid_points: points of the equivalent dense grid;
        beyond_reach: queried points set outside because no garment reaches that far;
        levels: evaluations per octree level.
        resolution: grid cells across the crop of the grid meshed (half the configured one
            when decimation could not keep the full-resolution surface clean); voxel_m: its
            spacing, metres.
        simplified: whether the surface was decimated to the face budget.
        seconds: wall time per step (encode, body_field, grid, surface, simplify); the body
            field's nodes are computed as the grid's queries reach them, in ``grid``.
        body_field_computed: the share of the body field's grid nodes that were computed.
        pinches: :func:`~avatar.geometry.topology.vertex_manifold`'s report (vertices split,
            faces of loose pieces dropped).
        normal_maps: (6, S/2, S/2) float32, the predicted front (0-2) and back (3-5) world
            normals of the clothed person in the crop, when the network reads them; else None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    queries: int
    grid_points: int
    beyond_reach: int
    levels: tuple
    resolution: int
    voxel_m: float
    simplified: bool
    seconds: dict = field(default_factory=dict)
    normal_maps: np.ndarray | None = None
    pinches: dict = field(default_factory=dict)
    body_field_computed: float = 1.0

    def report(self) -> dict:
        return {"queries": self.queries, "pinches": self.pinches,
                "body_field_computed": round(self.body_field_computed, 4),
                "beyond_reach": self.beyond_reach, "grid_points": self.grid_points,
                "query_fraction": self.queries / max(self.grid_points, 1),
                "levels": list(self.levels), "resolution": self.resolution,
                "voxel_mm": 1000 * self.voxel_m, "faces": int(len(self.faces)),
                "simplified": self.simplified,
                "seconds": {k: round(v, 4) for k, v in self.seconds.items()}}


#: Logit given to points that are never queried (outside the silhouette): surely outside.
OUTSIDE_LOGIT = -8.0


def reconstruct_body(network, rgb: np.ndarray, mask: np.ndarray, camera,
                     body_vertices: np.ndarray, body_faces: np.ndarray, config,
                     blend=None, limb_groups: np.ndarray | None = None,
                     clothing_offsets: np.ndarray | None = None) -> BodySurface:
    """The clothed surface of the person from the photo and the fitted body.

    Args:
        network: :class:`OnnxBodyNetwork` (or anything with its ``encode``/``query``,
            ``body_features`` and ``input_size``).
        rgb: (H, W, 3) uint8 photo; mask: (H, W) bool person mask.
        camera: the fit's orthographic camera (``scale``, ``cx``, ``cy``), world frame.
        body_vertices: (V, 3) world metres, the fitted (naked) body; body_faces: (F, 3).
        config: :class:`avatar.config.BodyNetConfig`.
        blend: None, or a field blended into the network's occupancy: called with (N, 3)
            world points, returns (weight (N,) in [0, 1], logit (N,)); the grid takes
            ``(1 - weight) * network + weight * logit`` (e.g. :class:`avatar.stages.fuse.FaceField`).
        limb_groups: (V,) the fitted body's limb per vertex, or None: with it, no surface
            reaches farther from the body than clothing can (:class:`GarmentReach`,
            ``config.garment_reach``).
        clothing_offsets: (V,) metres, the fit's clothing offsets (each body vertex's
            displacement along its normal, ``BodyFit.offsets``), or None: with
            ``config.offsets_pull_per_m``, the occupancy is pulled towards the body so dressed.

    Returns:
        :class:`BodySurface`.

    Raises:
        BodyNetworkError: no surface, or not one clean component.
    """
    from avatar.geometry.grid import dense_grid, is_clean, octree_grid
    from avatar.geometry.mesh import signed_volume

    seconds = {}
    t = time.perf_counter()
    norm = make_normaliser(mask, camera, body_vertices, network.input_size)
    use_body = network.body_features
    image = network_image(rgb, mask, norm, body_vertices if use_body else None, body_faces,
                          getattr(network, "normals", None))
    feats = network.encode(image)
    seconds["encode"] = time.perf_counter() - t  # with the normal maps, when the network reads them
    t = time.perf_counter()
    s = norm.frame.size
    f = norm.frame
    photo_h, photo_w = mask.shape
    crop_mask = crop_image(mask.astype(np.uint8) * 255, f) > 64
    grow = 2 * int(config.mask_margin_px) + 1
    crop_mask = cv2.dilate(crop_mask.astype(np.uint8), np.ones((grow, grow), np.uint8)) > 0

    def in_photo(q: np.ndarray, pad: float = 0.0) -> np.ndarray:
        """(N, 3) crop points -> (N,) bool: inside the photo, ``pad`` pixels from its edges."""
        u, v = f.cx + q[:, 0] * f.half, f.cy + q[:, 1] * f.half
        return (u >= pad) & (u < photo_w - pad) & (v >= pad) & (v < photo_h - pad)

    def who_asks(q: np.ndarray, region: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) crop points -> (in the photo, asked of the network) (N,) bool each: the
        points of the photo, and of those (config.skip_outside_mask) only the crop's points
        in ``region``, the dilated silhouette."""
        inside = in_photo(q)
        ask = inside
        if config.skip_outside_mask:
            px = np.clip(((q[:, :2] + 1.0) * 0.5 * s).astype(np.int64), 0, s - 1)
            in_crop = (np.abs(q[:, 0]) < 1) & (np.abs(q[:, 1]) < 1)
            ask = ask & in_crop & region[px[:, 1], px[:, 0]]
        return inside, ask

    field_ = BodyField(body_vertices, body_faces)
    reach = None
    if limb_groups is not None and config.garment_reach:
        reach = GarmentReach(body_vertices, limb_groups)
    offsets = None
    if clothing_offsets is not None and config.offsets_pull_per_m > 0:
        from scipy.spatial import cKDTree

        clothing_offsets = np.asarray(clothing_offsets, np.float32)
        if clothing_offsets.shape != (len(body_vertices),):
            raise ValueError(f"clothing_offsets has shape {clothing_offsets.shape}; one offset "
                             f"per body vertex, ({len(body_vertices)},), was expected")
        tree = reach.tree if reach is not None else cKDTree(np.asarray(body_vertices,
                                                                        np.float64))
        offsets = (tree, clothing_offsets)
        offsets_hi, offsets_lo = clothing_offsets.max(), clothing_offsets.min()
    seconds["body_field"] = time.perf_counter() - t

    t = time.perf_counter()
    # Crop units per cell: ``resolution`` cells across the crop, none finer than min_voxel_m.
    h = max(2.0 / int(config.resolution), float(config.min_voxel_m) / norm.metres_per_unit)
    res = 2.0 / h
    bq = norm.to_crop(body_vertices)
    margin = DEPTH_MARGIN_M / norm.metres_per_unit
    # The crop, grown to hold the whole fitted body where the photo cuts the person off.
    lo = np.minimum([-1.0, -1.0, bq[:, 2].min() - margin], bq.min(axis=0) - 0.05)
    hi = np.maximum([1.0, 1.0, bq[:, 2].max() + margin], bq.max(axis=0) + 0.05)
    coarse = max(2, int(config.coarse))
    # No coarser first level than ``coarse`` cells across the crop (a floored cell size gives a
    # resolution between powers of two: its first level has fewer cells, of about the size a
    # full-size crop's has).
    levels = max(0, int(math.ceil(math.log2(max(res / coarse, 1.0)) - 1e-9)))
    coarse_h = h * 2 ** levels
    cells = tuple(int(math.ceil((hi[i] - lo[i]) / coarse_h)) for i in range(3))
    # Beyond the photo's edges the image says nothing: the fitted body stands in there.
    body_logit_per_m = 40.0

    def evaluate(idx: np.ndarray) -> np.ndarray:
        q = lo + idx * h
        out = np.full(len(q), OUTSIDE_LOGIT, np.float32)
        inside, ask = who_asks(q, crop_mask)
        if (~inside).any():
            sdf, _ = field_.query(norm.to_world(q[~inside]))
            out[~inside] = np.clip(-body_logit_per_m * sdf, -8, 8)
        if ask.any():
            qa = q[ask].astype(np.float32)
            wa = norm.to_world(qa)
            sdf, normal = field_.query(wa)
            body = body_features(sdf, normal) if use_body else None
            logits = network.query(feats, qa, body)
            free_m = float(config.body_prior_free_m)
            # The points whose limb's reach matters: those that may lie beyond it, and those
            # the body prior holds in by a share of it (none nearer than free_m).
            near = min(GARMENT_REACH_M)
            if config.body_prior_per_m > 0 and config.body_prior_reach_share > 0:
                near = min(near, free_m)
            ask_reach = np.flatnonzero(sdf > near) if reach is not None else np.zeros(0, int)
            # Each point's nearest body vertex, asked once for the pull and the reach (the
            # pull's tree is the reach's when both are on), and only of the points whose pull
            # or reach it decides: the pull of a point farther out (in) than every offset by
            # ``within`` is +within (-within) whichever vertex is nearest.
            nearest = None
            if offsets is not None:
                within = np.float32(config.offsets_pull_within_m)
                beyond = sdf - offsets_hi >= within
                decides = ~(beyond | (sdf - offsets_lo <= -within))
                decides[ask_reach] = True
                nearest = np.full(len(qa), -1, np.int64)
                nearest[decides] = offsets[0].query(wa[decides], workers=-1)[1]
            if not len(ask_reach):
                limit = np.zeros(0, np.float32)
            elif nearest is not None:
                limit = reach.limit[nearest[ask_reach]]
            else:
                limit = reach(wa[ask_reach])
            if config.body_prior_per_m > 0:
                free = np.full(len(qa), free_m, np.float32)
                if config.body_prior_reach_share > 0 and len(ask_reach):
                    free[ask_reach] = np.maximum(free_m, config.body_prior_reach_share * limit)
                logits = logits - np.float32(config.body_prior_per_m) * np.maximum(
                    sdf - free, 0).astype(np.float32)
            if offsets is not None:
                # The signed distance to the body with its offsets, through the nearest body
                # vertex's offset; the pull is 0 on that surface, positive inside it.
                d_off = np.where(beyond, within, -within).astype(np.float32)
                d_off[decides] = np.clip(sdf[decides] - offsets[1][nearest[decides]],
                                         -within, within)
                logits = logits - np.float32(config.offsets_pull_per_m) * d_off
            if reach is not None:
                far = np.zeros(len(qa), bool)
                far[ask_reach] = sdf[ask_reach] > limit
                logits = np.where(far, np.minimum(logits, OUTSIDE_LOGIT), logits)
                counter[1] += int(far.sum())
            out[ask] = logits
        counter[0] += int(ask.sum())
        if blend is not None:
            w, other = blend(norm.to_world(q))
            out = (1.0 - w) * out + w * other
        return out

    counter = [0, 0]
    if config.octree:
        grid = octree_grid(evaluate, cells, levels, band=int(config.band))
    else:
        grid = dense_grid(evaluate, tuple(c * 2 ** levels for c in cells))
    seconds["grid"] = time.perf_counter() - t
    if not np.isfinite(grid.values).all():
        raise BodyNetworkError("the body network returned non-finite occupancy: the input "
                               "photo or fit is degenerate")
    values = grid.values
    if config.smooth_cells > 0:
        t = time.perf_counter()
        # The filter's width is in cells of the configured resolution (a share of the crop,
        # as the network sees it), whatever cell size min_voxel_m gave the grid.
        values = smooth_occupancy(values, float(config.smooth_cells) * res / int(
            config.resolution),
                                  keep_volume=bool(config.smooth_keep_volume),
                                  sideways=float(config.smooth_sideways))
        seconds["smooth"] = time.perf_counter() - t
    v, faces, simplified, step = _surface(values, lo, h, norm, int(config.max_faces), seconds)
    from avatar.geometry.topology import vertex_manifold

    v, faces, pinches = vertex_manifold(v, faces)  # a vertex where two sheets touch, one each
    if config.surface_smooth_iterations > 0:
        from avatar.geometry.mesh import taubin_smooth

        t = time.perf_counter()
        smoothed = taubin_smooth(v, faces, int(config.surface_smooth_iterations))
        # The blended field's region (the fused face) keeps its shape.
        keep = blend(v)[0][:, None] if blend is not None else 0.0
        v = v + (1.0 - keep) * (smoothed - v)
        seconds["surface_smooth"] = time.perf_counter() - t
    if not (is_clean(v, faces) and signed_volume(v, faces) > 0):
        raise BodyNetworkError("the body network's surface is not one watertight, edge-manifold "
                               "component; nothing was written")
    voxel = step * norm.metres_per_unit
    # Queries of the final grid count once: the octree asks each point at most once.
    return BodySurface(vertices=v, faces=faces, queries=counter[0], beyond_reach=counter[1],
                       grid_points=grid.points,
                       levels=grid.levels, resolution=int(round(2.0 / step)),
                       voxel_m=float(voxel),
                       simplified=simplified, seconds=seconds, pinches=pinches,
                       body_field_computed=field_.computed,
                       normal_maps=image[10:16, ::2, ::2] if len(image) == 16 else None)


def smooth_occupancy(values: np.ndarray, sigma: float, keep_volume: bool = False,
                     sideways: float = 1.0) -> np.ndarray:
    """The occupancy grid filtered by a Gaussian of ``sigma`` cells along the photo's vertical
    (crop y) and ``sideways * sigma`` across (crop x and depth), as logits again.

    The filter runs on the occupancy ``tanh(logit / 2)`` (twice the probability less one, so
    the surface stays at 0 and saturated logits far out weigh no more than +-1), over the
    box of cells that can change sign (the surface's cells grown by the filter's reach).

    With ``keep_volume``, the surface is then the level of the filtered occupancy that holds
    as many inside cells as before (bounded to +-0.5 in occupancy), not its zero.

    The body network's artefacts are rows: terraces and fins a few cells high that stick out
    in depth. Filtered as widely across, the silhouette's thin edges (an arm's side, a hand)
    go too (ryota's silhouette IoU 0.942 -> 0.894 at 1.5 cells; 0.920 with a third across).

    Args:
        values: (X, Y, Z) float32 logits (> 0 inside), crop axes. sigma: grid cells.

    Returns:
        (X, Y, Z) float32 logits; unchanged beyond the box.
    """
    from scipy.ndimage import gaussian_filter

    inside = values > 0
    if not inside.any() or inside.all():
        return values
    reach = int(math.ceil(3.0 * sigma * max(1.0, float(sideways)))) + 1
    box = []
    for axis in range(3):
        hit = np.flatnonzero(inside.any(axis=tuple(a for a in range(3) if a != axis)))
        box.append(slice(max(int(hit[0]) - 2 * reach, 0), int(hit[-1]) + 2 * reach + 1))
    box = tuple(box)
    occupancy = np.tanh(np.float32(0.5) * values[box].astype(np.float32))
    across = sigma * float(sideways)
    smoothed = gaussian_filter(occupancy, (across, sigma, across), mode="nearest", truncate=3.0)
    if keep_volume:
        # The network is less sure just inside its surface than just outside (logits of
        # about +0.2 against -0.2 to -3 within two cells), so the filter alone moves the
        # surface inwards (ryota: 2.8 mm median at 1.5 cells). The level that keeps the
        # inside's volume puts it back; what thin fins held spreads over the whole surface.
        n_inside = int((occupancy > 0).sum())
        flat = smoothed.ravel()
        level = np.partition(flat, flat.size - n_inside)[flat.size - n_inside]
        smoothed = smoothed - min(max(level, -0.5), 0.5)
    out = values.copy()
    np.clip(smoothed, -0.9993, 0.9993, out=smoothed)
    out[box] = np.log((1.0 + smoothed) / (1.0 - smoothed))  # 2 artanh, the logit again
    return out


def _surface(values: np.ndarray, lo: np.ndarray, h: float, norm: Normaliser, max_faces: int,
             seconds: dict):
    """Occupancy grid -> (world vertices, outward faces, simplified?, grid step used).

    Marching cubes runs over the occupied box (+1 cell), padded with one layer of outside so
    the surface is closed even where the person leaves the crop; the surface is simplified to
    ``max_faces``. Should decimation break the surface at every try (it can pinch two close
    sheets), the surface is extracted again from the grid at half the resolution, and so on.
    """
    from avatar.geometry.grid import grid_surface, simplify

    inside = values > 0
    if not inside.any():
        raise BodyNetworkError("the body network found no surface: is the person visible in "
                               "the photo?")
    where = np.argwhere(inside)
    box_lo = np.maximum(where.min(axis=0) - 1, 0)
    box_hi = np.minimum(where.max(axis=0) + 2, inside.shape)
    sub = values[tuple(slice(a, b) for a, b in zip(box_lo, box_hi))]
    origin = lo + box_lo * h
    step = h
    for attempt in range(3):
        t = time.perf_counter()
        padded = np.pad(sub, 1, constant_values=OUTSIDE_LOGIT)
        try:
            vq, faces = grid_surface(padded, origin - step, step)
        except MeshError as exc:
            raise BodyNetworkError(f"the body network found no surface ({exc}): is the person "
                                   "visible in the photo?") from exc
        v = norm.to_world(vq)
        faces = faces[:, ::-1].copy()  # the crop frame's y runs down: a reflection of the world
        seconds["surface"] = seconds.get("surface", 0.0) + time.perf_counter() - t
        if len(faces) <= 1.2 * max_faces:
            return v, faces, False, step
        t = time.perf_counter()
        out = simplify(v, faces, max_faces)
        seconds["simplify"] = seconds.get("simplify", 0.0) + time.perf_counter() - t
        if out is not None:
            return out[0], out[1], True, step
        sub, step = sub[::2, ::2, ::2], 2 * step
    raise BodyNetworkError(f"the body network's surface could not be simplified to about "
                           f"{max_faces} faces without breaking it; raise max_faces")


@dataclass(frozen=True, eq=False)
class ClothedSurface:
    """What the body-network stage made.

    Attributes:
        vertices: (V, 3) float32 world metres, standing on y = 0; faces: (F, 3) int64 (one
            watertight, edge-manifold component, outward normals).
        lift: (3,) metres the surface was moved to stand on the ground (shoes and hems move the
            lowest point): the fit and the face move with it.
        info: the network's :class:`BodySurface` (queries, resolution, timings; its vertices
            are in the frame before the lift).
    """

    vertices: np.ndarray
    faces: np.ndarray
    lift: np.ndarray
    info: BodySurface

    def report(self) -> dict:
        return self.info.report()


def clothed_surface(network, rgb: np.ndarray, mask: np.ndarray, fit, faces: np.ndarray, config,
                    blend=None, limb_groups: np.ndarray | None = None) -> ClothedSurface:
    """The body-network stage: the clothed surface from the photo and the fit, grounded.

    Args:
        network: from :func:`load_body_network`. rgb: (H, W, 3) uint8 photo; mask: (H, W) bool.
        fit: the :class:`~avatar.fitting.body.BodyFit` (world frame, grounded).
        faces: (F, 3) the body model's faces (of ``fit.body_vertices``).
        config: :class:`~avatar.config.BodyNetConfig`.
        blend: a field blended into the grid (:func:`avatar.stages.fuse.face_field`), or None.
        limb_groups: (V,) the body model's limb per vertex (:class:`GarmentReach`), or None.

    Raises:
        BodyNetworkError: no surface, or not one clean component.
    """
    info = reconstruct_body(network, rgb, mask, fit.camera, fit.body_vertices, faces, config,
                            blend=blend, limb_groups=limb_groups,
                            clothing_offsets=fit.offsets)
    lift = np.array([0.0, -float(info.vertices[:, 1].min()), 0.0])
    return ClothedSurface(vertices=(info.vertices + lift).astype(np.float32), faces=info.faces,
                          lift=lift, info=info)


def rigged_surface(vertices: np.ndarray, faces: np.ndarray, fit, model,
                   config=None) -> tuple[Surface, dict]:
    """The rig stage of a new surface: parted where two body parts touch
    (:func:`avatar.geometry.contact.part_at_contacts`), then skin weights, UVs and body parts
    carried over from the fitted body (:func:`transfer_skin_weights`,
    :func:`transfer_surface_attributes`).

    Args:
        vertices: (V, 3) float32 world metres, faces: (F, 3) int64: the surface, in the same
            pose and frame as ``fit.vertices`` (closed, edge-manifold).
        fit: the :class:`~avatar.fitting.body.BodyFit`; model: its
            :class:`~avatar.body.arrays.BodyArrays`.
        config: :class:`~avatar.config.BodyNetConfig` (its ``part_contacts``,
            ``contact_near_m`` and ``contact_span_m``), or None for the defaults.

    Returns:
        the :class:`~avatar.records.Surface` (closed, edge-manifold, one component) and a report
        of the parting (``{"enabled": False}`` when off).
    """
    from avatar.config import BodyNetConfig

    config = BodyNetConfig() if config is None else config
    body = np.asarray(fit.vertices, np.float64)
    vertices, faces, closest, caps, report = parted_surface(
        vertices, faces, body, model.faces, model.limb_groups, config)
    joints, weights = transfer_skin_weights(vertices, faces, body, model.faces,
                                            model.skin_indices, model.skin_weights,
                                            model.num_bones, closest=closest)
    joints, weights = cap_weights(joints, weights, caps, model.num_bones)
    uv, face_uv, face_part = transfer_surface_attributes(
        vertices, faces, body, model.faces, model.uv, model.face_uv,
        model.vertex_bone[model.faces[:, 0]])
    return Surface(vertices=vertices, faces=faces, uv=uv, face_uv=face_uv, face_part=face_part,
                   joints=joints, weights=weights), report


def parted_surface(vertices: np.ndarray, faces: np.ndarray, body_vertices: np.ndarray,
                   body_faces: np.ndarray, limb_groups: np.ndarray, config):
    """The surface parted where two body parts touch and its handles cut, ready for
    :func:`transfer_skin_weights` (:func:`avatar.geometry.contact.part_at_contacts`; surface
    vertices more than ``config.contact_near_m`` from the body take part in no contact; edges
    spanning more than ``config.contact_span_m`` of body, or ``config.contact_across_m``
    between two limbs, are contacts; then :func:`avatar.geometry.topology.remove_handles` with
    ``config.handle_max_m``, its report under ``handles``).

    Args:
        vertices: (V, 3) float32 world metres, faces: (F, 3) int64: a closed surface.
        body_vertices: (B, 3), body_faces: (G, 3): the fitted body, same frame and pose.
        limb_groups: (B,) the body's limb per vertex (``BodyModel.limb_groups``).
        config: :class:`~avatar.config.BodyNetConfig`.

    Returns:
        (vertices (V', 3) float32, faces (F', 3) int64, closest: the new surface's closest body
        points as ``_closest(..., with_distance=True)`` gives them, caps: list of (loop (L,)
        int64, centre int) per cap (empty when nothing was parted; :func:`cap_weights`),
        report dict).
        Unparted, the surface comes back as it was.
    """
    from avatar.geometry.contact import part_at_contacts

    closest = _closest(vertices, body_vertices, body_faces, with_distance=True)
    report = {"enabled": bool(config.part_contacts)}
    caps: list = []
    if config.part_contacts:
        face, bary, distance = closest
        nearest = np.asarray(body_faces)[face, bary.argmax(axis=1)]
        parting, found = part_at_contacts(
            vertices, faces, np.where(distance < config.contact_near_m, nearest, -1),
            body_vertices, body_faces, groups=np.asarray(limb_groups)[nearest],
            bound=config.contact_span_m, across=config.contact_across_m)
        report.update(found)
        if parting is not None:
            vertices, faces, closest, caps = _parted(parting, closest, caps)
    if config.handle_max_m is not None:
        from avatar.geometry.topology import remove_handles

        parting, report["handles"] = remove_handles(vertices, faces, config.handle_max_m)
        if parting is not None:
            vertices, faces, closest, caps = _parted(parting, closest, caps)
    return vertices, faces, closest, caps, report


def _parted(parting, closest, caps):
    """A :class:`~avatar.geometry.contact.Parting`'s (vertices float32, faces, closest body
    points carried to its vertices, caps as (loop, centre)): its own caps after the earlier
    ``caps`` it kept whole (their loops and centres renumbered)."""
    kept = len(parting.kept)
    where = np.full(len(closest[0]), -1, np.int64)
    where[parting.kept] = np.arange(kept)
    earlier = [(where[loop], int(where[centre])) for loop, centre in caps
               if (where[loop] >= 0).all() and where[centre] >= 0]
    # A cap's centre takes its loop's weights (cap_weights): its closest body point is its
    # loop's first vertex's, a placeholder.
    source = np.concatenate((parting.kept, parting.kept[[loop[0] for loop in parting.caps]]))
    closest = tuple(c[source] for c in closest)
    caps = earlier + [(loop, kept + i) for i, loop in enumerate(parting.caps)]
    return parting.vertices.astype(np.float32), parting.faces, closest, caps


def cap_weights(joints: np.ndarray, weights: np.ndarray, caps: list, n_joints: int,
                k: int = 4):
    """Skin weights with each cap's centre given the mean weights of its loop, so a cap moves
    with the side it closes (its centre lies between the two sides, where the closest body
    point may be the other's).

    Args:
        joints (V, k) int, weights (V, k) float: the surface's skinning.
        caps: (loop, centre) per cap (:func:`parted_surface`).
        n_joints: number of joints.

    Returns:
        joints (V, k) uint16, weights (V, k) float32 summing to 1 (unchanged without caps).
    """
    if not caps:
        return joints, weights
    from avatar.body.rig import top_k_weights

    joints = np.array(joints)
    weights = np.array(weights, np.float32)
    for loop, centre in caps:
        dense = np.zeros(n_joints, np.float32)
        np.add.at(dense, joints[loop].ravel().astype(np.int64), weights[loop].ravel())
        order = np.argsort(-dense)[None, :k]
        j, w = top_k_weights(order, dense[order], k)
        joints[centre], weights[centre] = j[0], w[0]
    return joints, weights


# ----------------------------------------------------------------------------------------------
# Carrying the fitted body's skin weights, UVs and parts to the new surface


def _closest(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
             with_distance: bool = False):
    """The closest body point of each surface point: (face index (N,), barycentric (N, 3)
    clipped to the face), and with ``with_distance`` its distance (N,) too."""
    from avatar.geometry.barycentric import barycentric
    from avatar.geometry.closest import closest_points

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    distance, face, closest = closest_points(points, v, f)
    bary = barycentric(closest, v[f[face]])
    return (face, bary, distance) if with_distance else (face, bary)


#: Skin weights of surface points nearer the fitted body than the first distance (metres) are
#: the body's own; from there to the second they are progressively smoothed over the surface.
SKIN_PINNED_M = (0.05, 0.12)


def transfer_skin_weights(vertices: np.ndarray, faces: np.ndarray, body_vertices: np.ndarray,
                          body_faces: np.ndarray, skin_indices: np.ndarray,
                          skin_weights: np.ndarray, n_joints: int, smooth_iterations: int = 10,
                          k: int = 4, loose: np.ndarray | None = None, closest=None):
    """Skin weights of a new surface from the fitted body's.

    Each vertex takes the barycentric blend of the weights at its closest body point; the
    weights of vertices farther from the body than :data:`SKIN_PINNED_M` are then smoothed
    over the new surface (uniform Laplacian, ``smooth_iterations`` Jacobi steps at 0.5) so
    garments far from the body (skirts, hair) bend smoothly, and cut to the ``k`` largest,
    renormalised. Vertices near the body keep the body's weights: smoothed there, an arm's
    weights spread onto the torso beside it and re-posing the arm pulls a web from the torso
    (ryota, arm raised 90 degrees: 1.8% of edges stretched over 2x smoothed, 0.56% pinned).

    Args:
        vertices: (V, 3) world metres, faces: (F, 3): the new surface.
        body_vertices: (B, 3), body_faces: (G, 3): the fitted body (same pose and frame).
        skin_indices, skin_weights: (B, m) the body's joint indices and weights.
        n_joints: number of joints.
        loose: (V,) float in [0, 1], or None: vertices also smoothed this much wherever they
            lie (the ends of edges whose closest body points jump across the body, caps).
        closest: the surface's closest body points, ``(face, bary, distance)`` of
            ``_closest(vertices, body_vertices, body_faces, with_distance=True)``, if made.

    Returns:
        joints (V, k) uint16 indices, weights (V, k) float32 summing to 1.
    """
    from avatar.body.rig import dense_weights, top_k_weights
    from avatar.geometry.mesh import neighbour_average

    dense = dense_weights(skin_indices, skin_weights, n_joints)
    face, bary, distance = (_closest(vertices, body_vertices, body_faces, with_distance=True)
                            if closest is None else closest)
    corners = np.asarray(body_faces)[face]
    w = np.einsum("nc,ncj->nj", bary.astype(np.float32), dense[corners])
    if smooth_iterations > 0:
        near, far = SKIN_PINNED_M
        free = np.clip((distance - near) / (far - near), 0.0, 1.0).astype(np.float32)
        if loose is not None:
            free = np.maximum(free, np.asarray(loose, np.float32))
        free = free[:, None]
        pinned = (1.0 - free) * w
        avg = neighbour_average(faces, len(vertices), np.float32)
        for _ in range(smooth_iterations):
            w = pinned + free * (0.5 * w + 0.5 * (avg @ w))
    order = np.argsort(-w, axis=1)[:, :k]
    top = np.take_along_axis(w, order, axis=1)
    return top_k_weights(order, top, k)


def transfer_surface_attributes(vertices: np.ndarray, faces: np.ndarray,
                                body_vertices: np.ndarray, body_faces: np.ndarray,
                                body_uv: np.ndarray, body_face_uv: np.ndarray,
                                body_face_part: np.ndarray):
    """UVs and body-part labels of a new surface, from the fitted body's layout.

    Each new face is charted on the body face nearest its centre: its corners take that face's
    UVs at their (plane-projected, mildly extrapolated) barycentric coordinates. Corners are
    per face, so the body's UV seams stay seams.

    Returns:
        uv (3F, 2) float32 (the body's convention), face_uv (F, 3) int64, face_part (F,) int.
    """
    from avatar.geometry.barycentric import barycentric

    tri = np.asarray(vertices, np.float64)[faces]
    face, _ = _closest(tri.mean(axis=1), body_vertices, body_faces)
    bt = np.asarray(body_vertices, np.float64)[np.asarray(body_faces)[face]]
    uv_tri = np.asarray(body_uv, np.float64)[np.asarray(body_face_uv)[face]]  # (F, 3, 2)
    uv = np.empty((len(faces), 3, 2))
    for c in range(3):
        b = barycentric(tri[:, c], bt, clip=(-0.5, 1.5))
        uv[:, c] = np.einsum("nk,nkd->nd", b, uv_tri)
    uv = np.clip(uv, 0.0, 1.0).reshape(-1, 2).astype(np.float32)
    return uv, np.arange(3 * len(faces), dtype=np.int64).reshape(-1, 3), \
        np.asarray(body_face_part)[face]

"""Fusing the fitted (and detailed) face into the body: one watertight, rigged surface.

The avatar's surface (the fitted body's own mesh, or the body network's) keeps its topology
round the face; only its face region moves, so the result stays one closed, edge-manifold
component by construction:

1. **Placement**: the face model's head, with the fitted identity, facial actions and gaze, goes
   into the world through the build's orthographic camera (:func:`place_face`): the view
   frame's axes are the world's, the face's landmarks fix x and y, the body's head joint the
   depth.
2. **Coarse blend**: each avatar vertex of the face region moves onto the placed head,
   weighted by a region weight that is 1 over the face (within ``core`` of MediaPipe's
   landmarks on the head) and falls smoothly to 0 over ``blend_width`` beyond (scalp, ears,
   neck keep the body's surface, hair included). Vertices of the fitted body's mesh *are* face
   model vertices (by index, :attr:`FaceModel.body_vertex`); any other surface (the body
   network's) is matched by closest points (libigl), and also fades out with the distance to
   the head.
3. **Refinement**: the face region is subdivided (red-green: 1-to-4 inside, edge bisection on
   the rim, no T-junction), so the surface can carry the face's shape and detail finer than the
   body's grid.
4. **Snap**: every region vertex moves onto the detailed face surface (or the coarse one),
   weighted as in 2; the moves are millimetres.
5. **Attributes**: new vertices inherit UVs, the body part, skin weights (renormalised top 4) by
   midpoint; the facial actions become morph targets (the face model's expression offsets at
   each vertex's closest head point, times its region weight), world frame, metres.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field

import numpy as np

from avatar.config import FaceConfig
from avatar.errors import MeshError
from avatar.geometry.mesh import face_normals
from avatar.geometry.sampling import smoothstep
from avatar.geometry.subdivide import refine
from avatar.records import Surface
from avatar.face.model import EYE_CAVITY, MOUTH_CAVITY, SKIN, FaceModel
from avatar.face.params import FaceParams

#: Region weight is 1 within this distance (metres, on the mean head) of a face landmark.
REGION_CORE = 0.025
#: Avatar vertices this far (metres) from the placed head or nearer blend fully; the weight
#: falls to 0 at twice the distance (a hand or hat in front of the face is not pulled onto it).
SNAP_DISTANCE = 0.02
#: Margin (metres) round the head box of the closed surface that :class:`FaceField` keeps.
HEAD_MARGIN = 0.12


@dataclass(frozen=True, eq=False)  # arrays inside: compare by identity
class PlacedFace:
    """The fitted head in the world frame (metres, +Y up).

    Attributes:
        vertices: (Vh, 3) float64 head-surface vertices (the face model's first Vh).
        faces: (Fh, 3) int64 head-surface faces (skin and cavities, no eyeballs);
        pocket: (Fh,) bool, the faces of the mouth and eye pockets.
        region: (Vh,) float64 in [0, 1], the face-region weight of each vertex.
        detail_vertices, detail_faces: the detailed face surface in the world (or None).
        morph_names: the facial actions carried as morph targets; morph_basis: (T, Vh, 3)
            float64 their world-frame offsets per unit weight.
        transform: (4, 4) head frame -> world (a similarity: rotation times ``scale``).
    """

    vertices: np.ndarray
    faces: np.ndarray
    pocket: np.ndarray
    region: np.ndarray
    morph_names: tuple
    morph_basis: np.ndarray
    transform: np.ndarray
    detail_vertices: np.ndarray | None = None
    detail_faces: np.ndarray | None = None

    def translated(self, offset: np.ndarray) -> "PlacedFace":
        """The same face moved by ``offset`` (3,) metres."""
        from dataclasses import replace

        m = self.transform.copy()
        m[:3, 3] += offset
        dv = None if self.detail_vertices is None else self.detail_vertices + offset
        return replace(self, vertices=self.vertices + offset, transform=m, detail_vertices=dv)


@dataclass(frozen=True, eq=False)
class Fusion:
    """The avatar surface with the face fused in, and what the fusion did.

    Attributes:
        surface: the fused :class:`~avatar.records.Surface` (world metres; joints uint16; the
            facial actions of the :class:`PlacedFace` as morph targets).
        stats: moved vertices, distances in mm, refined faces, seconds.
    """

    surface: Surface
    stats: dict = field(default_factory=dict)


@functools.lru_cache(maxsize=4)
def region_weights(model: FaceModel, blend_width: float = 0.025) -> np.ndarray:
    """(Vh,) float64 face-region weight of the head-surface vertices, on the mean head: 1
    within :data:`REGION_CORE` of a valid landmark, 0 beyond ``blend_width`` more."""
    from scipy.spatial import cKDTree

    vh = model.num_head_vertices
    mean = model.mean[:vh].astype(np.float64)
    lm = model.landmarks(model.mean[None, :model.num_vertices])[0].astype(np.float64)
    d = cKDTree(lm[model.landmark_valid]).query(mean)[0]
    return 1.0 - smoothstep((d - REGION_CORE) / max(blend_width, 1e-6))


def _near_weight(face: "PlacedFace", d, tri, bary, distance: float) -> np.ndarray:
    """Blend weight of points whose closest head points are at ``d`` (N,) metres on the
    triangles ``tri`` (N, 3) with ``bary`` (N, 3): the region weight there, faded out from
    ``distance`` to twice that."""
    return (face.region[tri] * bary).sum(axis=1) * (1.0 - smoothstep((d - distance) / distance))


def place_face(model: FaceModel, params: FaceParams, camera, head_origin: np.ndarray,
               config: FaceConfig = FaceConfig(), detail=None) -> PlacedFace:
    """The fitted head in the world.

    Args:
        model: the face model; params: the fitted :class:`FaceParams` in photo pixels.
        camera: the build's :class:`avatar.fitting.body.Camera` (orthographic, down -Z).
        head_origin: (3,) metres, world: the body's head joint (sets the depth).
        config: :class:`~avatar.config.FaceConfig` (morph targets, blend width).
        detail: an object with ``vertices`` (N, 3) head frame and ``faces`` (the detailed face
            surface), or None.

    Returns:
        :class:`PlacedFace`.
    """
    vh = model.num_head_vertices
    head = model.vertices(params.identity[None], params.expression[None], params.jaw[None],
                          params.eyes[None])[0, :vh].astype(np.float64)
    k = float(params.scale) / float(camera.scale)
    m = np.eye(4)
    m[:3, :3] = k * np.asarray(params.rotation, np.float64)
    m[0, 3] = (float(params.translation[0]) - camera.cx) / camera.scale
    m[1, 3] = -(float(params.translation[1]) - camera.cy) / camera.scale
    m[2, 3] = float(head_origin[2])
    to_world = lambda p: p @ m[:3, :3].T + m[:3, 3]  # noqa: E731
    names = tuple(n for n in config.morph_targets if n in model.expression_labels)
    idx = [model.expression_labels.index(n) for n in names]
    basis = model.expression_basis[idx, :vh].astype(np.float64) @ m[:3, :3].T
    part = model.face_part[:len(model.body_face)]
    keep = np.isin(part, (SKIN, EYE_CAVITY, MOUTH_CAVITY))
    faces = model.faces[:len(model.body_face)][keep]
    dv = df = None
    if detail is not None:
        dv, df = to_world(np.asarray(detail.vertices, np.float64)), np.asarray(detail.faces)
    return PlacedFace(vertices=to_world(head), faces=faces, pocket=part[keep] != SKIN,
                      region=region_weights(model, config.blend_width), morph_names=names,
                      morph_basis=basis, transform=m, detail_vertices=dv, detail_faces=df)


#: Occupancy logit per metre of signed distance that the face field gives the body network's
#: grid (1 per 5 mm; clipped to +-8 like the network's own).
FACE_LOGIT_PER_M = 200.0


class FaceField:
    """The fitted face as an occupancy field, blended into the body network's grid.

    Where :meth:`__call__`'s weight is 1 the grid takes the face's occupancy (from the signed
    distance to a closed surface that carries the face: the fitted body with the face fused in
    by index), where it is 0 the network's; the weight is the region weight at the closest
    point of the placed head's skin, faded out from :data:`SNAP_DISTANCE` to twice that. The
    surface marching cubes then extracts is one closed component that follows the face.

    The mouth and eye pockets of that surface count as inside (``filled``): the body network's
    surface has no eyeballs or mouth interior, and a pocket marched at the grid's resolution
    would leave holes for eyes and mouth.

    Args:
        face: the :class:`PlacedFace`.
        closed_vertices: (V, 3) world metres, closed_faces: (F, 3) int64: a watertight
            surface with the face (e.g. :func:`fuse_face` of the fitted body, ``levels=0``).
        filled: (F,) bool, the faces of pockets to fill (points nearest to them are inside).
    """

    def __init__(self, face: PlacedFace, closed_vertices: np.ndarray, closed_faces: np.ndarray,
                 filled: np.ndarray | None = None):
        self.face = face
        self.filled = np.zeros(len(closed_faces), bool) if filled is None else \
            np.asarray(filled, bool)
        self.vertices = np.ascontiguousarray(closed_vertices, np.float64)
        self.faces = np.ascontiguousarray(closed_faces, np.int64)
        self.lo = face.vertices.min(axis=0) - 2 * SNAP_DISTANCE
        self.hi = face.vertices.max(axis=0) + 2 * SNAP_DISTANCE
        # Only the surface round the head: the rest of the body is far from every point asked
        # (the winding-number sign of points by the face does not need it: the opening this
        # leaves, at the shoulders, subtends a small solid angle from there).
        near = np.all((self.vertices >= self.lo - HEAD_MARGIN)
                      & (self.vertices <= self.hi + HEAD_MARGIN), axis=1)
        keep = near[self.faces].all(axis=1)
        self.faces, self.filled = self.faces[keep], self.filled[keep]
        # A point whose nearest skin vertex is farther than the fade's end (twice the snap
        # distance) plus the longest skin edge is farther than that from the skin: weight 0,
        # without its exact closest point.
        from scipy.spatial import cKDTree

        used = np.unique(face.faces)
        corners = face.vertices[face.faces]
        self._skin_tree = cKDTree(face.vertices[used])
        from avatar.geometry.closest import MeshTree
        from avatar.geometry.mesh import as_mesh

        self._head_tree = MeshTree(*as_mesh(face.vertices, face.faces))  # asked once per level
        self._fade_end = 2 * SNAP_DISTANCE + float(np.linalg.norm(
            corners - np.roll(corners, 1, axis=1), axis=2).max())
        self.points = 0  #: points whose signed distance was asked
        self.seconds = 0.0  #: time spent in calls

    def __call__(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world metres -> (weight (N,) in [0, 1], occupancy logit (N,)) float32."""
        import igl

        t0 = time.perf_counter()
        p = np.asarray(points, np.float64)
        w = np.zeros(len(p))
        logit = np.zeros(len(p))
        near = np.flatnonzero(np.all((p >= self.lo) & (p <= self.hi), axis=1))
        if len(near):
            near = near[self._skin_tree.query(p[near], workers=-1)[0] < self._fade_end]
        if len(near):
            d, _, tri, bary, _ = _on_head(p[near], self.face, self._head_tree)
            wn = _near_weight(self.face, d, tri, bary, SNAP_DISTANCE)
            ask = near[wn > 1e-6]
            w[near] = wn
            if len(ask):
                sd, nearest = igl.signed_distance(
                    np.ascontiguousarray(p[ask]), self.vertices, self.faces,
                    igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER)[:2]
                sd = np.where(self.filled[nearest], -np.abs(sd), sd)
                logit[ask] = np.clip(-FACE_LOGIT_PER_M * sd, -8.0, 8.0)
            self.points += len(ask)
        self.seconds += time.perf_counter() - t0
        return w.astype(np.float32), logit.astype(np.float32)


def midpoint_skin(joints: np.ndarray, weights: np.ndarray, edges: np.ndarray):
    """Skin weights of edge midpoints: the mean of the ends' influences, top 4, renormalised."""
    from avatar.body.rig import top_k_weights

    j = np.concatenate((joints[edges[:, 0]], joints[edges[:, 1]]), axis=1)
    w = np.concatenate((weights[edges[:, 0]], weights[edges[:, 1]]), axis=1) * 0.5
    # Merge duplicate joints within a row before choosing the top 4.
    order = np.argsort(j, axis=1, kind="stable")
    j = np.take_along_axis(j, order, axis=1)
    w = np.take_along_axis(w, order, axis=1)
    same = np.zeros_like(j, bool)
    same[:, 1:] = j[:, 1:] == j[:, :-1]
    for col in range(j.shape[1] - 1, 0, -1):  # fold each duplicate into its left neighbour
        dup = same[:, col]
        w[dup, col - 1] += w[dup, col]
        w[dup, col] = 0.0
    return top_k_weights(j, w, 4)


# -- closest points --------------------------------------------------------------------------

def _on_head(points: np.ndarray, face: PlacedFace, tree=None):
    """Closest points of ``points`` (N, 3) on the placed head: (distance (N,), closest (N, 3),
    vertex index (N, 3), barycentric (N, 3), in a pocket (N,) bool: the closest face is of the
    mouth or an eye pocket, where a closed surface must not be pulled in). ``tree``: the
    head's :class:`~avatar.geometry.closest.MeshTree` when the caller asks repeatedly."""
    from avatar.geometry.barycentric import barycentric
    from avatar.geometry.closest import closest_points

    if tree is None:
        dist, fi, cp = closest_points(points, face.vertices, face.faces)
    else:
        dist, fi, cp = tree.closest(np.ascontiguousarray(points, np.float64))
    tri_idx = face.faces[fi]
    bary = barycentric(cp, face.vertices[tri_idx])
    return dist, cp, tri_idx, bary, face.pocket[fi]


def fuse_into_body(body: Surface, face: PlacedFace, head_vertex: np.ndarray) -> Fusion:
    """Fuse the face into the fitted body's own mesh (a face close-up, an upper-body photo).

    The body's vertices *are* face-model vertices (``head_vertex``, by index): the face region
    takes the placed head's shape; with a detailed face the region is refined twice and
    snapped onto it.
    """
    detail = face.detail_vertices is not None
    return fuse_face(body, face, head_vertex=head_vertex, levels=2 * detail,
                     snap_distance=SNAP_DISTANCE, coarse=True, snap=detail)


def fuse_into_network(surface: Surface, face: PlacedFace, voxel_m: float) -> Fusion:
    """Fuse the face into the body network's surface, which already follows it
    (:class:`FaceField`): the attributes (morph targets) are made, and with a detailed face
    the region is refined twice and snapped within one grid cell (``voxel_m`` metres)."""
    detail = face.detail_vertices is not None
    return fuse_face(surface, face, head_vertex=None, levels=2 * detail,
                     snap_distance=voxel_m, coarse=False, snap=detail)


def face_field(body: Surface, face: PlacedFace, model: FaceModel) -> "FaceField":
    """The face as an occupancy field for the body network's grid (:class:`FaceField`).

    Args:
        body: the fitted naked body's surface (its vertices are face-model vertices by index).
        face: the placed face. model: the face model (its correspondence to the body).
    """
    closed = fuse_face(body, face, head_vertex=model.body_vertex, levels=0).surface
    pockets = np.zeros(len(body.faces), bool)
    head_part = model.face_part[:len(model.body_face)]
    pockets[model.body_face[np.isin(head_part, (EYE_CAVITY, MOUTH_CAVITY))]] = True
    return FaceField(face, closed.vertices, closed.faces, filled=pockets)


def fuse_face(surface: Surface, face: PlacedFace, head_vertex: np.ndarray | None = None,
              levels: int = 1, snap_distance: float = SNAP_DISTANCE, coarse: bool = True,
              snap: bool = True) -> Fusion:
    """Fuse a placed face into an avatar surface (see the module docstring); the pipeline
    calls it through :func:`fuse_into_body`, :func:`fuse_into_network` and :func:`face_field`.

    Args:
        surface: the avatar's :class:`~avatar.records.Surface` (closed, edge-manifold).
        face: from :func:`place_face`.
        head_vertex: (Vh,) int64 avatar vertex of each face-model head vertex when the surface
            is the fitted body's own mesh (:attr:`FaceModel.body_vertex`), else None (closest
            points).
        levels: red-green refinement levels of the face region (0: none).
        snap_distance: vertices this far (metres) from the head or nearer blend fully, the
            weight falls to 0 at twice that (for a surface already made to follow the face,
            :class:`FaceField`, a grid cell: anything farther is not the face).
        coarse: the coarse blend (step 2) of a surface matched by closest points (False for
            one that already follows the face).
        snap: step 4 (False: the surface keeps its shape; only the attributes are made).

    Returns:
        :class:`Fusion`.

    Raises:
        MeshError: the fused surface is not finite (nothing is returned half-made).
    """
    t0 = time.perf_counter()
    v = np.array(surface.vertices, np.float64)
    f = np.asarray(surface.faces, np.int64)
    uv = np.asarray(surface.uv, np.float32)
    face_uv = np.asarray(surface.face_uv, np.int64)
    face_part = np.asarray(surface.face_part)
    joints, weights = np.asarray(surface.joints), np.asarray(surface.weights, np.float32)
    lo = face.vertices.min(axis=0) - 2 * SNAP_DISTANCE
    hi = face.vertices.max(axis=0) + 2 * SNAP_DISTANCE

    def region_of(points):
        """(snap weight (N,), morph weight (N,), closest (N, 3), tri (N, 3), bary (N, 3)) of
        points near the head; the snap weight is 0 where the closest point is in a pocket."""
        w = np.zeros(len(points))
        snap_w = np.zeros(len(points))
        cp = points.copy()
        tri = np.zeros((len(points), 3), np.int64)
        bary = np.zeros((len(points), 3))
        near = np.all((points >= lo) & (points <= hi), axis=1)
        if near.any():
            d, c, t, bc, pocket = _on_head(points[near], face)
            w[near] = _near_weight(face, d, t, bc, snap_distance)
            snap_w[near] = np.where(pocket, 0.0, w[near])
            cp[near], tri[near], bary[near] = c, t, bc
        return snap_w, w, cp, tri, bary

    # 2. Coarse blend.
    if head_vertex is not None:
        hv = np.asarray(head_vertex, np.int64)
        w0 = np.zeros(len(v))
        w0[hv] = face.region
        target = v.copy()
        target[hv] = face.vertices
    elif not coarse:
        w0, _, target, _, _ = region_of(v)
        target = v.copy()
    else:
        w0, _, target, _, _ = region_of(v)
    coarse_move = np.linalg.norm(target - v, axis=1)
    v = v + w0[:, None] * (target - v)
    moved = w0 > 1e-6

    # 3. Refinement of the face region.
    n_before = len(f)
    for _ in range(levels):
        in_region = np.zeros(len(v), bool)
        in_region[: len(w0)] = w0 > 1e-6
        marked = in_region[f].any(axis=1)
        if not marked.any():
            break
        nf, edges, parent, corner = refine(f, len(v), marked)
        v = np.concatenate((v, 0.5 * (v[edges[:, 0]] + v[edges[:, 1]])))
        j_new, w_new = midpoint_skin(joints, weights, edges)
        joints = np.concatenate((joints, j_new))
        weights = np.concatenate((weights, w_new))
        # Per-face UVs: corner (i, j) of a new face is the midpoint of its parent's slots i, j.
        puv = uv[face_uv[parent]]  # (F', 3, 2)
        new_uv = 0.5 * (np.take_along_axis(puv, corner[:, :, 0:1].repeat(2, 2), axis=1)
                        + np.take_along_axis(puv, corner[:, :, 1:2].repeat(2, 2), axis=1))
        same = corner[:, :, 0] == corner[:, :, 1]
        old_idx = np.take_along_axis(face_uv[parent], corner[:, :, 0], axis=1)
        extra = new_uv[~same]
        ext_idx = np.full(same.shape, -1, np.int64)
        if len(extra):
            uq, inv = np.unique(extra.reshape(-1, 2), axis=0, return_inverse=True)
            ext_idx[~same] = len(uv) + inv.ravel()
            uv = np.concatenate((uv, uq.astype(np.float32)))
        face_uv = np.where(same, old_idx, ext_idx)
        face_part = face_part[parent]
        f = nf
        w0 = np.concatenate((w0, 0.5 * (w0[edges[:, 0]] + w0[edges[:, 1]])))
    # 4. Snap onto the detailed (or coarse) surface.
    w, w_morph, cp, tri, bary = region_of(v)
    if head_vertex is not None:  # the body's own mesh: its pockets are the face's, kept
        w_morph = np.maximum(w_morph, w0)
    if face.detail_vertices is not None:
        from avatar.geometry.closest import closest_points

        sel = w > 1e-6
        if sel.any():
            _, _, dcp = closest_points(v[sel], face.detail_vertices, face.detail_faces)
            cp[sel] = dcp
    snap_d = np.linalg.norm(cp - v, axis=1)
    if not snap:
        w = np.zeros_like(w)
    v, reverted = _snap_without_folds(v, f, cp, w)
    if not np.isfinite(v).all():
        raise MeshError("fusing the face produced non-finite vertices; rebuild with the face "
                        "stage switched off (--no-face) and report the photo")
    # 5. Morph targets.
    deltas = np.zeros((len(face.morph_names), len(v), 3), np.float32)
    sel = w_morph > 1e-6
    if sel.any() and len(face.morph_names):
        basis = (face.morph_basis[:, tri[sel]] * bary[sel][None, :, :, None]).sum(axis=2)
        deltas[:, sel] = (basis * w_morph[sel][None, :, None]).astype(np.float32)
    stats = {"region_vertices": int(sel.sum()), "snapped_vertices": int((w > 1e-6).sum()),
             "faces_before": int(n_before), "faces_after": int(len(f)),
             "refine_levels": int(levels), "coarse_move_mm": _mm_stats(coarse_move[moved]),
             "snap_mm": _mm_stats(snap_d[w > 1e-6]), "snap_reverted": reverted,
             "detail": face.detail_vertices is not None,
             "seconds": round(time.perf_counter() - t0, 4)}
    fused = Surface(vertices=v.astype(np.float32), faces=f, uv=uv.astype(np.float32),
                    face_uv=face_uv, face_part=face_part, joints=joints.astype(np.uint16),
                    weights=weights.astype(np.float32), morph_names=face.morph_names,
                    morph_deltas=deltas)
    return Fusion(surface=fused, stats=stats)


def _snap_without_folds(v: np.ndarray, f: np.ndarray, target: np.ndarray, w: np.ndarray,
                        rounds: int = 4, min_cos: float = 0.3):
    """Move each vertex ``w`` of the way to its target, except where that would fold the
    surface: the vertices of every face the move turns by more than ~70 degrees stay where
    they were (and so, repeatedly, until no face folds). Returns (vertices, reverted count)."""
    w = w.copy()
    before = face_normals(v, f)
    moving = w > 1e-6
    reverted = 0
    for _ in range(rounds):
        out = v + w[:, None] * (target - v)
        touched = moving[f].any(axis=1)
        after = face_normals(out, f[touched])
        bad = f[touched][(after * before[touched]).sum(axis=1) < min_cos]
        if not len(bad):
            return out, reverted
        ids = np.unique(bad)
        reverted += int((w[ids] > 0).sum())
        w[ids] = 0.0
    return v + w[:, None] * (target - v), reverted


def _mm_stats(d: np.ndarray) -> dict:
    if len(d) == 0:
        return {"median": 0.0, "p95": 0.0, "max": 0.0}
    return {"median": round(float(np.median(d)) * 1000, 2),
            "p95": round(float(np.percentile(d, 95)) * 1000, 2),
            "max": round(float(d.max()) * 1000, 2)}

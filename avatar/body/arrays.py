"""The body model as numpy arrays: everything a build needs of Anny, without torch.

:class:`~avatar.body.model.BodyModel` wraps the ``anny`` package, which is torch; importing
torch costs ~1.5 s of every fresh build on 2 cores, where the build itself needs a few
arrays and two functions of them: the rest body for some phenotypes and that body posed.
:class:`BodyArrays` holds those arrays (taken from ``BodyModel`` once and kept in a cache
file, :func:`arrays_path`, :func:`ensure_arrays_cache`) and evaluates both in float64 numpy, with the derivatives the body
fit needs (:meth:`SampledArrays.posed_backward`). Its numpy attributes are ``BodyModel``'s
(faces, UVs, skin weights, bones, keypoint labels), so a build's stages take either.

Frames: the rest state and the pose deltas are in anny's frame (metres, +Z up, facing -Y);
what :meth:`SampledArrays.posed` returns is in the world frame (metres, +Y up, facing +Z) of
:mod:`avatar.geometry.frames`, as ``BodyModel.forward``.
"""

from __future__ import annotations

import functools
import logging
import os
import threading
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from avatar.errors import DependencyError
from avatar.geometry.frames import ANNY_TO_WORLD

log = logging.getLogger(__name__)

#: The cache file's layout; a change of the arrays kept makes a new file.
FORMAT = 1
#: MediaPipe pose landmark index for each of Anny's regressed keypoints (None: not detected).
MEDIAPIPE_FOR_KEYPOINT: dict[str, int | None] = {
    "nose": 0, "left_eye": 2, "right_eye": 5, "left_ear": 7, "right_ear": 8,
    "left_shoulder": 11, "right_shoulder": 12, "left_elbow": 13, "right_elbow": 14,
    "left_wrist": 15, "right_wrist": 16, "left_hip": 23, "right_hip": 24,
    "left_knee": 25, "right_knee": 26, "left_ankle": 27, "right_ankle": 28,
    "left_big_toe": 31, "right_big_toe": 32, "left_small_toe": None, "right_small_toe": None,
    "left_heel": 29, "right_heel": 30,
}

#: Anny's phenotypes the toolkit sets, in its order.
PHENOTYPES = ("gender", "age", "muscle", "weight", "height", "proportions")
#: Names of :attr:`BodyArrays.limb_groups` values.
LIMB_GROUPS = ("head", "torso", "arm.L", "arm.R", "leg.L", "leg.R")
#: Anny's phenotype variations, in its order (``anny``'s ``PHENOTYPE_VARIATIONS``); the
#: interpolated features among them and their anchors are in the cache.
_FEATURES = ("race", "gender", "age", "muscle", "weight", "height", "proportions", "cupsize",
             "firmness")
_INTERPOLATED = ("age", "gender", "muscle", "weight", "height", "proportions", "cupsize",
                 "firmness")
_C = np.eye(4)
_C[:3, :3] = ANNY_TO_WORLD
#: The arrays a cache file holds (:func:`export_arrays`); a file without one of them is stale.
KEYS = frozenset(
    ("format", "template", "blendshapes", "weights", "heads_template", "heads_blend",
     "orient_template", "orient_blend", "reference", "chain_parent", "chain_level", "mask",
     "projection", "kp_template", "kp_blend", "kp_mass", "faces", "uv", "face_uv",
     "skin_indices", "skin_weights", "bone_parents", "bone_labels", "keypoint_labels")
    + tuple(f"anchors_{f}" for f in _INTERPOLATED))


def arrays_path() -> Path:
    """The cache file of the body arrays: ``$AVATAR_CACHE_DIR`` (default ``~/.cache/avatar``)
    / ``body_arrays_f<FORMAT>_anny<version>.npz``; another anny version makes another file."""
    from importlib import metadata  # ~0.08 s of imports: only where the cache is looked up

    try:
        version = metadata.version("anny")
    except metadata.PackageNotFoundError as exc:
        raise DependencyError("the body model package 'anny' is not installed: run "
                              "`make setup`") from exc
    return cache_root() / f"body_arrays_f{FORMAT}_anny{version}.npz"


def cache_root() -> Path:
    """The toolkit's cache folder: ``$AVATAR_CACHE_DIR``, default ``~/.cache/avatar`` (not
    made here)."""
    return Path(os.environ.get("AVATAR_CACHE_DIR") or Path.home() / ".cache" / "avatar")


def export_arrays(model) -> dict[str, np.ndarray]:
    """The arrays of :class:`BodyArrays` taken from a loaded
    :class:`~avatar.body.model.BodyModel` (imports torch; used to make the cache)."""
    import sys

    import torch

    a = model.anny
    variations = getattr(sys.modules[type(a).__module__], "PHENOTYPE_VARIATIONS", None)
    if variations is None or tuple(variations) != _FEATURES:
        raise DependencyError(f"this anny's phenotype variations ({variations}) are not the ones "
                              f"the toolkit was written for {_FEATURES}: pin the anny version "
                              "of pyproject.toml")
    if a.rest_orientation_refiner is not None or a.root_identity_orientation \
            or a.bone_orientation != "cached" or a.extrapolate_phenotypes \
            or a.local_change_labels or a.facial_action_labels \
            or a.pose_parameterization != "local-ref" or a.reference_bone_orientations is None:
        raise DependencyError("this anny's rest model is not the one the toolkit's numpy body "
                              "reproduces (cached bone orientations, reference orientations, "
                              "'local-ref' poses, no refiner, local changes or facial actions): "
                              "pin the anny version of pyproject.toml")
    index = model.vertex_index.numpy()

    def f64(t) -> np.ndarray:
        return t.detach().to(torch.float64).numpy()

    kp_template, kp_blend, kp_mass = model.keypoint_tables
    levels, (_, order, _, parent) = a.kinematic_chain_levels, a.kinematic_chain_indices
    order = order.numpy()
    level_of = np.zeros(len(order), np.int64)
    for n, (first, last) in enumerate(levels):
        level_of[order[first:last]] = n
    out = {
        "format": np.array(FORMAT),
        "template": f64(a.template_vertices)[index],
        "blendshapes": f64(a.blendshapes)[:, index].astype(np.float32),
        "weights": f64(a.dense_vertex_bone_weights)[index].astype(np.float32),
        "heads_template": f64(a.template_bone_heads),
        "heads_blend": f64(a.bone_heads_blendshapes),
        "orient_template": f64(a.bone_template_orientation_matrices),
        "orient_blend": f64(a.bone_orientation_blendshapes),
        "reference": f64(a.reference_bone_orientations),
        "chain_parent": parent.numpy().astype(np.int64),
        "chain_level": level_of,
        "mask": f64(a.stacked_phenotype_blend_shapes_mask),
        "projection": f64(a.phenotype_blendshape_projection),
        "kp_template": f64(kp_template), "kp_blend": f64(kp_blend), "kp_mass": f64(kp_mass),
        "faces": model.faces, "uv": model.uv, "face_uv": model.face_uv,
        "skin_indices": model.skin_indices, "skin_weights": model.skin_weights,
        "bone_parents": model.bone_parents,
        "bone_labels": np.array(model.bone_labels),
        "keypoint_labels": np.array(model.keypoint_labels),
    }
    for feature in _INTERPOLATED:
        out[f"anchors_{feature}"] = f64(a.anchors[feature])
    return out


def _special_procrustes(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> the rotations nearest to ``m`` (Frobenius), as roma's."""
    u, _, vt = np.linalg.svd(m)
    det = np.linalg.det(u @ vt)
    u = u.copy()
    u[..., :, 2] *= det[..., None]
    return u @ vt


def _interpolation(value: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """(B,) values -> (B, n) linear interpolation weights on the anchors (clamped to their
    range, as anny's without extrapolation)."""
    value = np.clip(value, anchors[0], anchors[-1])
    idx = np.clip(np.searchsorted(anchors, value, side="left"), 1, len(anchors) - 1)
    lo, hi = anchors[idx - 1], anchors[idx]
    alpha = (value - lo) / (hi - lo)
    out = np.zeros((len(value), len(anchors)))
    rows = np.arange(len(value))
    out[rows, idx - 1] = 1.0 - alpha
    out[rows, idx] = alpha
    return out


@dataclass(frozen=True)
class RestState:
    """The body's rest state for some phenotypes (anny frame, batch B; float64), or the
    gradients with respect to one (:meth:`SampledArrays.posed_backward`).

    Attributes:
        vertices: (B, S, 3) rest positions of the evaluated vertices, metres.
        bone_poses: (B, J, 4, 4) bone-local -> anny frames of the rest bones.
        keypoint_rows: (B, K, J, 3) each keypoint's per-bone blend of the rest vertices
            (:attr:`~avatar.body.model.BodyModel.keypoint_tables`).
    """

    vertices: np.ndarray
    bone_poses: np.ndarray
    keypoint_rows: np.ndarray

    def fields(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The three arrays, in attribute order."""
        return (self.vertices, self.bone_poses, self.keypoint_rows)


@dataclass(frozen=True)
class PosedArrays:
    """One posed body (world frame, float64): ``vertices`` (S, 3), ``keypoints`` (K, 3),
    ``bone_transforms`` (J, 4, 4) bone-local -> world of the posed bones and
    ``rest_bone_transforms`` (J, 4, 4) of the rest bones."""

    vertices: np.ndarray
    keypoints: np.ndarray
    bone_transforms: np.ndarray
    rest_bone_transforms: np.ndarray


class BodyParts:
    """What :class:`BodyArrays` and :class:`~avatar.body.model.BodyModel` share: bones by
    name and the limb of each vertex, from ``bone_labels`` (J names) and ``vertex_bone``
    (V,) the bone of highest weight per vertex."""

    bone_labels: tuple[str, ...]
    vertex_bone: np.ndarray

    @functools.cached_property
    def limb_groups(self) -> np.ndarray:
        """(V,) int8 the limb each vertex belongs to, by its main bone: :data:`LIMB_GROUPS`
        index (0: head and neck, which no gap separates)."""
        return limb_groups_of(self.bone_labels, self.vertex_bone)

    @property
    def num_bones(self) -> int:
        return len(self.bone_labels)

    def bone(self, name: str) -> int:
        """Index of a bone by name (``KeyError`` names the known bones when unknown)."""
        try:
            return self.bone_labels.index(name)
        except ValueError:
            raise KeyError(f"unknown bone {name!r}; known: {', '.join(self.bone_labels)}") from None


class BodyArrays(BodyParts):
    """Anny's body as numpy arrays (see the module docstring).

    Attributes (as :class:`~avatar.body.model.BodyModel`'s):
        faces (F, 3) int64; uv (T, 2) float32; face_uv (F, 3) int64; skin_indices,
        skin_weights (V, 9); bone_labels (J names); bone_parents (J,); keypoint_labels (K);
        vertex_bone (V,); made_cache (whether this load made the cache file).
    """

    def __init__(self, data: dict, made_cache: bool = False) -> None:
        #: the arrays as loaded (:func:`export_arrays`'s keys)
        self.data = data
        self.faces = np.asarray(data["faces"], np.int64)
        self.uv = np.asarray(data["uv"], np.float32)
        self.face_uv = np.asarray(data["face_uv"], np.int64)
        self.skin_indices = np.asarray(data["skin_indices"], np.int64)
        self.skin_weights = np.asarray(data["skin_weights"], np.float64)
        self.bone_labels: tuple[str, ...] = tuple(str(s) for s in data["bone_labels"])
        self.bone_parents = np.asarray(data["bone_parents"], np.int64)
        self.keypoint_labels: tuple[str, ...] = tuple(str(s) for s in data["keypoint_labels"])
        rows = np.arange(len(self.skin_indices))
        self.vertex_bone = self.skin_indices[rows, self.skin_weights.argmax(axis=1)]
        self.made_cache = made_cache
        self.parent = np.asarray(data["chain_parent"], np.int64)
        level = np.asarray(data["chain_level"], np.int64)
        #: bone indices per depth of the kinematic chain, the root's first
        self.levels = [np.flatnonzero(level == n) for n in range(int(level.max()) + 1)]
        self.reference = np.asarray(data["reference"], np.float64)
        self.anchors = {f: np.asarray(data[f"anchors_{f}"], np.float64) for f in _INTERPOLATED}
        self.mask = np.asarray(data["mask"], np.float64)
        self.projection = np.asarray(data["projection"], np.float64)

    @property
    def num_vertices(self) -> int:
        return int(self.data["template"].shape[0])

    def coefficients(self, phenotypes: np.ndarray) -> np.ndarray:
        """(B, 6) phenotypes in [0, 1] (:data:`PHENOTYPES` order) -> (B, C) blend-shape
        coefficients (anny's phenotype weights, projected on its compact basis)."""
        p = np.atleast_2d(np.asarray(phenotypes, np.float64))
        value = {name: p[:, i] for i, name in enumerate(PHENOTYPES)}
        columns = [np.full((len(p), 3), 1.0 / 3.0)]  # race: anny's default, equal shares
        for feature in _FEATURES[1:]:
            v = value.get(feature, np.full(len(p), 0.5))
            columns.append(_interpolation(v, self.anchors[feature]))
        phens = np.concatenate(columns, axis=1)  # (B, 26) in anny's variation order
        weights = np.prod(phens[:, None, :] * self.mask[None] + (1.0 - self.mask[None]), axis=2)
        return weights @ self.projection

    def sampled(self, vertices: np.ndarray | None = None) -> "SampledArrays":
        """The body at ``vertices`` (S,) (indices into its vertices; None: all) and at its
        keypoints: :class:`SampledArrays` (the last few are kept)."""
        key = None if vertices is None else np.asarray(vertices, np.int64).tobytes()
        cache = self.__dict__.setdefault("_sampled", {})
        if key not in cache:
            if len(cache) >= 4:
                cache.pop(next(iter(cache)))
            cache[key] = SampledArrays(self, vertices)
        return cache[key]


def limb_groups_of(bone_labels, vertex_bone: np.ndarray) -> np.ndarray:
    """(V,) int8 the limb each vertex belongs to, by its main bone ``vertex_bone`` (V,):
    :data:`LIMB_GROUPS` index (0: head and neck, which no gap
    separates; 1 torso; 2, 3 the left and right arm; 4, 5 the legs)."""
    def group(name: str) -> int:
        side = 1 if name.endswith(".L") else 2 if name.endswith(".R") else 0
        if name.startswith(("upperarm", "lowerarm", "wrist", "finger", "metacarpal")):
            return 1 + side
        if name.startswith(("upperleg", "lowerleg", "foot", "toe")):
            return 3 + side
        if name.startswith(("spine", "pelvis", "clavicle", "shoulder", "root")):
            return 1
        return 0
    return np.array([group(n) for n in bone_labels], np.int8)[vertex_bone]


class SampledArrays:
    """The body at some of its vertices and at its keypoints, in numpy: the body fit's forward
    pass and its derivatives. Each keypoint is a fixed blend of the posed vertices, and
    skinning is linear in the rest vertices, so a keypoint is kept per bone
    (``kp_template``/``kp_blend``/``kp_mass``, :attr:`~avatar.body.model.BodyModel.keypoint_tables`)
    and a step skins only those rows and the sampled vertices.

    Args:
        body: the :class:`BodyArrays`. vertices: (S,) indices into its vertices, or None.
    """

    def __init__(self, body: BodyArrays, vertices: np.ndarray | None):
        d = body.data
        self.body = body
        pick = slice(None) if vertices is None else np.asarray(vertices, np.int64)
        self.template = np.asarray(d["template"], np.float64)[pick]  # (S, 3)
        blend = np.asarray(d["blendshapes"])[:, pick]
        # (C, S * 3): float64 for a sample (a product per fit step), float32 for the whole body
        self.blend = blend.reshape(len(blend), -1).astype(
            np.float32 if vertices is None else np.float64)
        self.weights = np.asarray(d["weights"], np.float64)[pick]  # (S, J)
        self.heads_template = np.asarray(d["heads_template"], np.float64)
        heads_blend = np.asarray(d["heads_blend"], np.float64)
        self.heads_blend = heads_blend.reshape(len(heads_blend), -1)
        self.orient_template = np.asarray(d["orient_template"], np.float64)
        orient_blend = np.asarray(d["orient_blend"], np.float64)
        self.orient_blend = orient_blend.reshape(len(orient_blend), -1)
        self.kp_template = np.asarray(d["kp_template"], np.float64)  # (K, J, 3)
        kp_blend = np.asarray(d["kp_blend"], np.float64)
        self.kp_blend = kp_blend.reshape(len(kp_blend), -1)
        self.kp_mass = np.asarray(d["kp_mass"], np.float64)  # (K, J)

    def rest(self, phenotypes: np.ndarray) -> RestState:
        """(B, 6) phenotypes in [0, 1] -> the rest state (anny frame, float64)."""
        c = self.body.coefficients(phenotypes)
        b, j = len(c), len(self.heads_template)
        vertices = self.template[None] + (c @ self.blend).reshape(b, *self.template.shape)
        heads = self.heads_template[None] + (c @ self.heads_blend).reshape(b, j, 3)
        m = self.orient_template[None] + (c @ self.orient_blend).reshape(b, j, 3, 3)
        poses = np.zeros((b, j, 4, 4))
        poses[:, :, :3, :3] = _special_procrustes(m)
        poses[:, :, :3, 3] = heads
        poses[:, :, 3, 3] = 1.0
        rows = self.kp_template[None] + (c @ self.kp_blend).reshape(b, *self.kp_template.shape)
        return RestState(vertices, poses, rows)

    def linearised(self, phenotypes: np.ndarray, step: float = 1e-3) -> "LinearRestState":
        """The rest state as an affine function of the phenotypes about ``phenotypes`` (6,),
        from forward differences stepping towards the middle of [0, 1] (no row leaves the
        phenotype range). Away from its origin the error is second order in the change, except
        across anny's anchor phenotypes, where the blend-shape weights bend."""
        p0 = np.asarray(phenotypes, np.float64).reshape(len(PHENOTYPES))
        h = np.where(p0 < 0.5, step, -step)
        r = self.rest(np.concatenate((p0[None], p0[None] + np.diag(h))))
        jac = tuple((x[1:] - x[:1]).reshape(len(h), -1) / h[:, None] for x in r.fields())
        return LinearRestState(p0, RestState(*(x[0] for x in r.fields())), jac)

    def posed(self, rest: RestState, deltas: np.ndarray) -> tuple[PosedArrays, dict]:
        """One rest state (unbatched: vertices (S, 3), bone poses (J, 4, 4), rows (K, J, 3))
        posed by ``deltas`` (J, 3, 3), anny's 'local-ref' rotations (about anny axes;
        identities give anny's reference pose, ``BodyModel.identity_pose()``). Returns the
        world-frame :class:`PosedArrays` and the values :meth:`posed_backward` needs."""
        body = self.body
        p_rest, v_rest, rows = rest.bone_poses, rest.vertices, rest.keypoint_rows
        r, h = p_rest[:, :3, :3], p_rest[:, :3, 3]
        u, par = body.reference, body.parent
        h_off = h - h[par]
        a = u @ r.transpose(0, 2, 1)
        a[0] = np.eye(3)
        q = (a[par] @ h_off[:, :, None])[:, :, 0]
        m = deltas @ u
        u_pt = u[par].transpose(0, 2, 1)
        k = np.zeros((len(h), 4, 4))
        k[:, :3, :3] = u_pt @ m
        k[:, :3, 3] = (u_pt @ q[:, :, None])[:, :, 0]
        k[:, 3, 3] = 1.0
        w = np.zeros_like(k)
        w[0, :3, :3] = u[0].T @ m[0]
        w[0, 3, 3] = 1.0
        for bones in body.levels[1:]:
            w[bones] = w[par[bones]] @ k[bones]
        t_rot = w[:, :3, :3] @ r.transpose(0, 2, 1)
        t_t = w[:, :3, 3] - (t_rot @ h[:, :, None])[:, :, 0]
        blend_rot = (self.weights @ t_rot.reshape(len(h), 9)).reshape(-1, 3, 3)
        vertices = (blend_rot @ v_rest[:, :, None])[:, :, 0] + self.weights @ t_t
        # keypoint k: sum over bones j of t_rot[j] rows[k, j], one product over (j, b)
        keypoints = rows.reshape(len(rows), -1) @ t_rot.transpose(0, 2, 1).reshape(-1, 3) \
            + self.kp_mass @ t_t
        out = PosedArrays(vertices @ ANNY_TO_WORLD.T, keypoints @ ANNY_TO_WORLD.T,
                          _C @ w, _C @ p_rest)
        saved = dict(rest=rest, r=r, h=h, a=a, h_off=h_off, k=k, w=w, t_rot=t_rot,
                     blend_rot=blend_rot)
        return out, saved

    def posed_backward(self, saved: dict, g_vertices=None, g_keypoints=None,
                       g_bones=None, g_rest_bones=None) -> tuple[np.ndarray, RestState]:
        """The gradients of a scalar through :meth:`posed`: given its gradients with respect
        to the outputs (world frame: vertices (S, 3), keypoints (K, 3), posed and rest bone
        transforms (J, 4, 4); None: zero), returns those with respect to the deltas (J, 3, 3)
        and to the rest state (a :class:`RestState` of gradients, anny frame)."""
        body = self.body
        rest, r, h, a, h_off = saved["rest"], saved["r"], saved["h"], saved["a"], saved["h_off"]
        k, w, t_rot, blend_rot = (saved[n] for n in ("k", "w", "t_rot", "blend_rot"))
        u, par = body.reference, body.parent
        n_bones = len(h)
        g_t_rot = np.zeros((n_bones, 3, 3))
        g_t_t = np.zeros((n_bones, 3))
        g_v_rest = np.zeros_like(rest.vertices)
        g_rows = np.zeros_like(rest.keypoint_rows)
        if g_vertices is not None:
            gv = np.asarray(g_vertices, np.float64) @ ANNY_TO_WORLD  # world -> anny
            outer = gv[:, :, None] * rest.vertices[:, None, :]
            g_t_rot += (self.weights.T @ outer.reshape(len(gv), 9)).reshape(n_bones, 3, 3)
            g_t_t += self.weights.T @ gv
            g_v_rest = (gv[:, None, :] @ blend_rot)[:, 0, :]
        if g_keypoints is not None:
            gk = np.asarray(g_keypoints, np.float64) @ ANNY_TO_WORLD
            rows = rest.keypoint_rows
            g_t_rot += (gk.T @ rows.reshape(len(rows), -1)).reshape(3, n_bones, 3) \
                .transpose(1, 0, 2)
            g_t_t += self.kp_mass.T @ gk
            g_rows = (gk @ t_rot.transpose(1, 0, 2).reshape(3, -1)).reshape(rows.shape)
        # t_t = w_t - t_rot h;  t_rot = w_rot r^T
        g_t_rot -= g_t_t[:, :, None] * h[:, None, :]
        g_h = -(g_t_t[:, None, :] @ t_rot)[:, 0, :]
        g_w = np.zeros((n_bones, 4, 4)) if g_bones is None else _C.T @ np.asarray(g_bones)
        g_w[:, :3, :3] += g_t_rot @ r
        g_w[:, :3, 3] += g_t_t
        g_r = g_t_rot.transpose(0, 2, 1) @ w[:, :3, :3]
        g_k = np.zeros_like(k)
        for bones in reversed(body.levels[1:]):
            parents = par[bones]
            g_k[bones] = w[parents].transpose(0, 2, 1) @ g_w[bones]
            np.add.at(g_w, parents, g_w[bones] @ k[bones].transpose(0, 2, 1))
        u_p = u[par]
        g_m = u_p @ g_k[:, :3, :3]  # k_rot = u_p^T m
        g_q = (u_p @ g_k[:, :3, 3, None])[:, :, 0]  # k_t = u_p^T q
        g_m[0] = u[0] @ g_w[0, :3, :3]  # w_0 = u_0^T m_0 (the root's k is unused)
        g_q[0] = 0.0
        g_deltas = g_m @ u.transpose(0, 2, 1)  # m = deltas u
        g_a = np.zeros_like(a)
        np.add.at(g_a, par, g_q[:, :, None] * h_off[:, None, :])  # q = a[par] h_off
        g_h_off = (g_q[:, None, :] @ a[par])[:, 0, :]
        g_a[0] = 0.0  # a_0 is the identity
        g_r += g_a.transpose(0, 2, 1) @ u  # a = u r^T
        g_h += g_h_off
        np.add.at(g_h, par, -g_h_off)
        g_poses = np.zeros((n_bones, 4, 4))
        g_poses[:, :3, :3] = g_r
        g_poses[:, :3, 3] = g_h
        if g_rest_bones is not None:
            g_poses += _C.T @ np.asarray(g_rest_bones)
        return g_deltas, RestState(g_v_rest, g_poses, g_rows)


@dataclass(frozen=True)
class LinearRestState:
    """:meth:`SampledArrays.linearised`: the rest state at ``origin`` (6,) and its
    derivatives ``jacobians`` (6, n) per field of :class:`RestState` (flattened)."""

    origin: np.ndarray
    value: RestState
    jacobians: tuple[np.ndarray, np.ndarray, np.ndarray]

    def __call__(self, phenotypes: np.ndarray) -> RestState:
        """(6,) phenotypes -> the first-order rest state there (unbatched)."""
        d = np.asarray(phenotypes, np.float64).reshape(-1) - self.origin
        return RestState(*(x + (d @ j).reshape(x.shape)
                            for x, j in zip(self.value.fields(), self.jacobians)))

    def backward(self, grads: RestState) -> np.ndarray:
        """Gradients with respect to the rest state -> (6,) with respect to the phenotypes."""
        return sum(j @ g.reshape(-1) for j, g in zip(self.jacobians, grads.fields()))


def as_arrays(model) -> BodyArrays:
    """``model`` as :class:`BodyArrays`: itself, or for a torch
    :class:`~avatar.body.model.BodyModel` its arrays (taken once and kept on it)."""
    if isinstance(model, BodyArrays):
        return model
    arrays = model.__dict__.get("_arrays")
    if arrays is None:
        arrays = model.__dict__["_arrays"] = BodyArrays(export_arrays(model))
    return arrays


def write_npz_atomically(path: Path, arrays: dict, what: str = "the body model's array "
                        "cache") -> None:
    """``arrays`` as an .npz at ``path``: written to a temporary file of its folder, flushed
    to disk and renamed, so a reader sees the whole file or none.

    Raises:
        DependencyError: the folder cannot be written (the message names ``what``).
    """
    import tempfile

    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise DependencyError(f"{what} cannot be written in {path.parent} ({exc}): set "
                              "AVATAR_CACHE_DIR to a writable folder, or run `make setup` as "
                              "the user who builds") from exc
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would keep the cache from other users
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


_MAKING = threading.Lock()


def ensure_arrays_cache() -> bool:
    """Make the cache file of the body arrays from the Anny body model (imports torch and
    anny; anny's own one-time cache is made first when missing) unless it exists. Threads
    and processes that find it missing at once make it once: an exclusive lock on a file
    beside it, then a second look. Returns whether this call made it.

    Raises:
        DependencyError: its folder cannot be written.
    """
    import fcntl

    path = arrays_path()
    if path.is_file():
        return False
    with _MAKING:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            lock = open(path.with_name(path.name + ".lock"), "a")
        except OSError as exc:
            raise DependencyError(f"the body model's array cache cannot be made in "
                                  f"{path.parent} ({exc}): set AVATAR_CACHE_DIR to a writable "
                                  "folder, or run `make setup`") from exc
        with lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file is closed
            if path.is_file():
                return False
            from avatar.body.model import load_body_model  # torch: only to make the file

            write_npz_atomically(path, export_arrays(load_body_model()))
            return True


@functools.lru_cache(maxsize=1)
def load_body_arrays() -> BodyArrays:
    """The process-wide :class:`BodyArrays`, from its cache file (made, with a warning, from
    the Anny body model when missing: ~2 s, or about a minute more when anny's own cache is
    missing too; `make setup` makes both). Threads and processes that find it missing at
    once make it once.

    Raises:
        DependencyError: the file cannot be read, is of another layout, or cannot be made.
    """
    path = arrays_path()
    if not path.is_file():
        log.warning("making the body model's array cache %s (once; `make setup` makes it "
                    "ahead)", path)
    made = ensure_arrays_cache()
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise DependencyError(f"the body model's array cache {path} cannot be read ({exc}): "
                              "delete it and run the build again to make it anew") from exc
    missing = sorted(KEYS - set(data))
    if missing or int(data["format"]) != FORMAT:
        raise DependencyError(f"the body model's array cache {path} is not of layout {FORMAT} "
                              f"(missing: {', '.join(missing) or 'none'}): delete it and run "
                              "the build again to make it anew")
    return BodyArrays(data, made_cache=made)

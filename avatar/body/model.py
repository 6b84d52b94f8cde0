"""The Anny body model, wrapped for the toolkit: world frame, one closed body surface.

Anny's full mesh has four closed components (the body, two eyeballs and the mouth interior).
The avatar uses the body component alone, re-indexed compactly, so every exported mesh is one
watertight, edge-manifold component. Everything returned here is in the **world** frame
(metres, +Y up, facing +Z; see :mod:`avatar.geometry.frames`).
"""

from __future__ import annotations

import copy
import functools
import logging
import time
from dataclasses import dataclass

import numpy as np
import torch

from avatar.errors import DependencyError
from avatar.geometry.frames import anny_to_world_points, anny_to_world_transforms
from avatar.geometry.mesh import largest_component

log = logging.getLogger(__name__)

from avatar.body.arrays import LIMB_GROUPS, MEDIAPIPE_FOR_KEYPOINT, PHENOTYPES  # noqa: F401


@dataclass(frozen=True)
class BodyOutput:
    """One forward pass of the body model (batch size B).

    Attributes:
        vertices: (B, V, 3) metres, world frame; V is the body component's vertex count.
        bone_transforms: (B, J, 4, 4) bone-local -> world frames of the posed bones.
        rest_bone_transforms: (B, J, 4, 4) the same frames in the rest pose.
        keypoints: (B, K, 3) metres, world frame, in :attr:`BodyModel.keypoint_labels` order.
    """

    vertices: torch.Tensor
    bone_transforms: torch.Tensor
    rest_bone_transforms: torch.Tensor
    keypoints: torch.Tensor


class BodyModel:
    """Anny (default 104-bone rig, triangulated topology) restricted to its body surface.

    Attributes:
        faces: (F, 3) int64, indices into the compact body vertices.
        uv: (T, 2) float32 texture coordinates in [0, 1], v up (OpenGL).
        face_uv: (F, 3) int64, indices into ``uv`` per face corner.
        skin_indices, skin_weights: (V, 9) bone indices and weights per vertex (sum 1).
        bone_labels: J bone names; bone_parents: (J,) parent index, -1 for the root.
        keypoint_labels: K names of the regressed keypoints (COCO 17 + 6 foot points).
        vertex_bone: (V,) the bone of highest weight per vertex (a body-part label).
        anny: the underlying ``anny.Anny`` model (float32, all vertices, anny frame);
            keypoint_regressor: anny's COCO keypoint regressor on it.
    """

    def __init__(self) -> None:
        try:
            import anny
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise DependencyError(f"the body model package 'anny' cannot be imported ({exc}): "
                                  "run `make setup`") from exc
        start = time.perf_counter()
        #: True when this load made anny's one-time cache (:func:`cache_ready` was False).
        self.made_cache = not cache_ready()
        if self.made_cache:
            log.warning("making the body model's one-time cache (~1.2 GB in %s; about a "
                        "minute on 2 cores; `make setup` makes it ahead)", cache_dir())
        else:
            log.info("loading the Anny body model from its cache in %s", cache_dir())
        # Plain torch skinning: as fast as warp's on a CPU, and no native start-up output.
        model = anny.Anny(skinning_method="lbs").to(dtype=torch.float32)
        self.anny = model
        self.keypoint_regressor = anny.KeypointsRegressor.coco(model)
        self.keypoint_labels: tuple[str, ...] = tuple(self.keypoint_regressor.labels)
        self.bone_labels: tuple[str, ...] = tuple(model.bone_labels)
        self.bone_parents = np.asarray(model.bone_parents, dtype=np.int64)
        faces_all = model.faces.numpy().astype(np.int64)
        body_faces = largest_component(faces_all)
        used = np.unique(faces_all[body_faces])
        remap = np.full(len(model.template_vertices), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        self.vertex_index = torch.from_numpy(used)  # compact -> full Anny vertex index
        self.faces = remap[faces_all[body_faces]]
        self.uv = model.texture_coordinates.numpy().astype(np.float32)
        self.face_uv = model.face_texture_coordinate_indices.numpy().astype(np.int64)[body_faces]
        self.skin_indices = model.vertex_bone_indices.numpy()[used].astype(np.int64)
        weights = model.vertex_bone_weights.numpy()[used].astype(np.float64)
        self.skin_weights = weights / weights.sum(axis=1, keepdims=True)
        self.vertex_bone = self.skin_indices[np.arange(len(used)), weights.argmax(axis=1)]
        self.load_seconds = time.perf_counter() - start
        log.info("body model ready in %.1f s", self.load_seconds)

    @functools.cached_property
    def limb_groups(self) -> np.ndarray:
        """(V,) int8 the limb each vertex belongs to, by its main bone: :data:`LIMB_GROUPS`
        index (0: head and neck, which no gap separates)."""
        from avatar.body.arrays import limb_groups_of

        return limb_groups_of(self.bone_labels, self.vertex_bone)

    @property
    def num_bones(self) -> int:
        return len(self.bone_labels)

    @property
    def num_vertices(self) -> int:
        return len(self.vertex_index)

    def bone(self, name: str) -> int:
        """Index of a bone by name (``KeyError`` names the known bones when unknown)."""
        try:
            return self.bone_labels.index(name)
        except ValueError:
            raise KeyError(f"unknown bone {name!r}; known: {', '.join(self.bone_labels)}") from None

    def identity_pose(self, batch: int = 1) -> torch.Tensor:
        """(B, J, 4, 4) float32 identity local transforms (the rest pose, Anny 'local-ref')."""
        return torch.eye(4).expand(batch, self.num_bones, 4, 4).clone()

    def pose_from_rotvecs(self, rotvecs) -> torch.Tensor:
        """(1, J, 4, 4) float32 'local-ref' pose from bone name -> rotation vector (3,) radians
        about anny axes; bones not named stay at rest. ``rotvecs``: a dict or (name, rv) pairs."""
        from scipy.spatial.transform import Rotation

        pose = self.identity_pose()
        for bone, rv in dict(rotvecs).items():
            pose[0, self.bone(bone), :3, :3] = torch.from_numpy(
                Rotation.from_rotvec(np.asarray(rv, np.float64)).as_matrix().astype(np.float32))
        return pose

    def forward(self, phenotypes: torch.Tensor, pose: torch.Tensor) -> BodyOutput:
        """Pose and shape the body.

        Args:
            phenotypes: (B, 6) in [0, 1], in :data:`PHENOTYPES` order.
            pose: (B, J, 4, 4) local transforms in Anny's 'local-ref' parameterisation, whose
                rotations are about anny-frame axes (x: body's left, y: back, z: up).

        Returns:
            :class:`BodyOutput` in the world frame.
        """
        out = self.anny(
            pose_parameters=pose,
            phenotype_kwargs={name: phenotypes[:, i] for i, name in enumerate(PHENOTYPES)},
        )
        keypoints = self.keypoint_regressor(out)
        return BodyOutput(
            vertices=anny_to_world_points(out["vertices"][:, self.vertex_index]),
            bone_transforms=anny_to_world_transforms(out["bone_poses"]),
            rest_bone_transforms=anny_to_world_transforms(out["rest_bone_poses"]),
            keypoints=anny_to_world_points(keypoints),
        )

    __call__ = forward

    @functools.cached_property
    def keypoint_tables(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Each keypoint k per bone j, before skinning: ``sum_v r_kv w_vj rest_v`` split into
        its template (K, J, 3) and blend-shape (C, K, J, 3) parts, and ``sum_v r_kv w_vj``
        (K, J); ``r`` the keypoint regressor, ``w`` the skin weights (anny frame, float32).
        Made once (~0.2 s), as sparse products."""
        import scipy.sparse

        a = self.anny
        r = self.keypoint_regressor.regression_weights.double().numpy()  # (K, V)
        w = a.dense_vertex_bone_weights.double().numpy()  # (V, J)
        k_count, j_count = r.shape[0], w.shape[1]
        kk, vv = np.nonzero(r)
        rows, cols, vals = [], [], []
        for j in range(j_count):
            on = w[vv, j] != 0
            rows.append(kk[on] * j_count + j)
            cols.append(vv[on])
            vals.append(r[kk[on], vv[on]] * w[vv[on], j])
        mix = scipy.sparse.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(k_count * j_count, r.shape[1]))
        template = a.template_vertices.double().numpy()  # (V, 3)
        blend = a.blendshapes.double().numpy()  # (C, V, 3)
        c_count = blend.shape[0]
        kp_template = (mix @ template).reshape(k_count, j_count, 3)
        kp_blend = np.stack([(mix @ blend[:, :, d].T).T for d in range(3)], axis=-1)
        kp_mass = np.asarray(mix.sum(axis=1)).reshape(k_count, j_count)
        return (torch.from_numpy(kp_template.astype(np.float32)),
                torch.from_numpy(kp_blend.reshape(c_count, k_count, j_count, 3).astype(np.float32)),
                torch.from_numpy(kp_mass.astype(np.float32)))

    def sampled(self, vertices: np.ndarray) -> "SampledBody":
        """The body evaluated at ``vertices`` (S,) (indices of :attr:`num_vertices`) and at its
        keypoints only: :class:`SampledBody`, for the fit's steps (the last few are kept:
        every fit of one configuration samples the same vertices)."""
        key = np.asarray(vertices, np.int64).tobytes()
        cache = self.__dict__.setdefault("_sampled", {})
        if key not in cache:
            if len(cache) >= 4:
                cache.pop(next(iter(cache)))
            cache[key] = SampledBody(self, vertices)
        return cache[key]


class SampledBody:
    """The body model at a few of its vertices and at its keypoints: the fit's forward pass.

    A fit step needs the keypoints and a few thousand vertices, not all ~14k skinned. The
    keypoints are a fixed linear blend of the posed vertices, and linear blend skinning is
    linear in the rest vertices, which are linear in the blend-shape coefficients; so each
    keypoint is precomputed, per bone, as ``sum_v r_kv w_vj [rest_v; 1]`` (template and
    blend shapes, once), and a step skins only those K x J rows and the S sampled vertices.
    The result equals :meth:`BodyModel.forward` up to float rounding (tested); a step of the
    fit (forward and backward, one thread, 2,500 vertices) takes ~22 ms instead of ~30.

    Args:
        model: the :class:`BodyModel`. vertices: (S,) int, indices into its vertices.
    """

    def __init__(self, model: BodyModel, vertices: np.ndarray):
        a = model.anny
        self.model = model
        full = model.vertex_index[torch.as_tensor(np.asarray(vertices, np.int64))]
        self.template = a.template_vertices[full].contiguous()  # (S, 3) anny frame
        self.blendshapes = a.blendshapes[:, full].contiguous()  # (C, S, 3)
        self.weights = a.dense_vertex_bone_weights[full].contiguous()  # (S, J)
        # Anny computes the rest vertices through get_rest_vertices: a shallow copy of the
        # model (its tensors shared) whose rest vertices are the sampled ones.
        self.anny = copy.copy(a)
        self.anny.get_rest_vertices = self._rest_vertices
        self.kp_template, kp_blend, self.kp_mass = model.keypoint_tables
        self.kp_blend = kp_blend.reshape(len(kp_blend), -1)  # (C, K * J * 3)

    def _rest_vertices(self, coeffs: torch.Tensor) -> torch.Tensor:
        """(B, C) blend-shape coefficients -> (B, S, 3) rest vertices (anny frame)."""
        from anny.skinning.skinning import apply_linear_blendshape

        return apply_linear_blendshape(self.template, self.blendshapes, coeffs)

    def rest(self, phenotypes: torch.Tensor) -> RestState:
        """(B, 6) phenotypes in [0, 1] (:data:`PHENOTYPES` order) -> the rest state of the
        sampled vertices, the bones and the keypoints' per-bone rows (anny frame)."""
        a = self.anny
        phen = a._parse_parameter_kwargs(
            {name: phenotypes[:, i] for i, name in enumerate(PHENOTYPES)},
            a.phenotype_labels, 0.5, "phenotype_kwargs")
        local = a._parse_parameter_kwargs(None, a.local_change_labels, 0.0, "local_changes_kwargs")
        facial = a._parse_parameter_kwargs(None, a.facial_action_labels, 0.0, "facial_actions")
        coeffs = a._get_phenotype_blendshape_coefficients(phen, local, facial)
        rest = a.get_rest_model(coeffs)  # its rest_vertices: the sampled ones (see __init__)
        points = self.kp_template[None] + (coeffs @ self.kp_blend).reshape(
            -1, *self.kp_template.shape)  # a plain product: einsum would copy the table
        return RestState(rest["rest_vertices"], rest["rest_bone_poses"], points)

    def linearised(self, phenotypes: torch.Tensor, step: float = 1e-3) -> "LinearRest":
        """The rest state as an affine function of the phenotypes about ``phenotypes`` (1, 6):
        :class:`LinearRest`, from forward differences of one batched :meth:`rest` (7 rows).

        Its value at ``phenotypes`` is the rest state there (to float rounding); away from it
        the error is second order in the change (rotations of the rest bones are not exactly
        orthonormal), except across anny's anchor phenotypes, where its piecewise-linear
        blend-shape weights bend and the error is first order in the distance past the
        anchor. The fit's steps use it between re-linearisations
        (``FitConfig.shape_linear_tolerance``); every returned body is evaluated exactly."""
        with torch.no_grad():
            p0 = phenotypes.detach().reshape(1, len(PHENOTYPES))
            # Step towards the middle of [0, 1], so that no row leaves the phenotype range.
            h = torch.where(p0[0] < 0.5, step, -step)
            batch = torch.cat((p0, p0 + torch.diag(h)))
            r = self.rest(batch)

        def jac(x: torch.Tensor) -> torch.Tensor:  # (7, ...) -> (6, prod(...)) per unit change
            return ((x[1:] - x[:1]).reshape(len(h), -1) / h[:, None]).contiguous()

        return LinearRest(p0, RestState(*(x[:1] for x in r.fields())),
                          tuple(jac(x) for x in r.fields()))

    def posed(self, rest: RestState, pose: torch.Tensor) -> BodyOutput:
        """A rest state (batch B) posed by ``pose`` ((B, J, 4, 4) local deltas, anny's): the
        sampled vertices (B, S, 3), bones and keypoints in the world frame."""
        from anny.skinning.skinning import dense_linear_blend_skinning

        transforms, bone_poses = self.anny.get_bone_transforms(pose, rest.bone_poses)
        vertices = dense_linear_blend_skinning(rest.vertices, self.weights, transforms)
        points = rest.keypoint_rows
        keypoints = (torch.einsum("bjde,bkje->bkd", transforms[:, :, :3, :3], points)
                     + torch.einsum("kj,bjd->bkd", self.kp_mass, transforms[:, :, :3, 3]))
        return BodyOutput(
            vertices=anny_to_world_points(vertices),
            bone_transforms=anny_to_world_transforms(bone_poses),
            rest_bone_transforms=anny_to_world_transforms(rest.bone_poses),
            keypoints=anny_to_world_points(keypoints),
        )

    def __call__(self, phenotypes: torch.Tensor, pose: torch.Tensor) -> BodyOutput:
        """Like :meth:`BodyModel.forward`, ``vertices`` (B, S, 3) being the sampled ones."""
        return self.posed(self.rest(phenotypes), pose)


@dataclass(frozen=True)
class RestState:
    """The body in its rest pose for some phenotypes (anny frame, batch B).

    Attributes:
        vertices: (B, S, 3) rest positions of the sampled vertices, metres.
        bone_poses: (B, J, 4, 4) bone-local -> model frames of the rest bones.
        keypoint_rows: (B, K, J, 3) each keypoint's per-bone blend of the rest vertices
            (:attr:`BodyModel.keypoint_tables`).
    """

    vertices: torch.Tensor
    bone_poses: torch.Tensor
    keypoint_rows: torch.Tensor

    def fields(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The three tensors, in attribute order."""
        return (self.vertices, self.bone_poses, self.keypoint_rows)


@dataclass(frozen=True)
class LinearRest:
    """:meth:`SampledBody.linearised`: the rest state at ``origin`` (1, 6) and its derivatives,
    ``jacobians`` (6, n) per field of :class:`RestState` (flattened)."""

    origin: torch.Tensor
    value: RestState
    jacobians: tuple[torch.Tensor, torch.Tensor, torch.Tensor]

    def __call__(self, phenotypes: torch.Tensor) -> RestState:
        """(1, 6) phenotypes -> the first-order rest state there (differentiable)."""
        d = phenotypes - self.origin  # (1, 6)
        return RestState(*(x + (d @ j).reshape(x.shape)
                           for x, j in zip(self.value.fields(), self.jacobians)))


def cache_dir():
    """The folder of anny's cache (``$ANNY_CACHE_DIR``, default ``~/.cache/anny``)."""
    from anny.paths import get_anny_cache_path

    return get_anny_cache_path()


def cache_ready() -> bool:
    """Whether anny's one-time cache of this anny version's model data exists (a load then
    takes ~0.3 s instead of about a minute)."""
    from anny.models.model_data import CURRENT_DATA_VERSION

    folder = cache_dir() / f"v{CURRENT_DATA_VERSION}"
    return folder.is_dir() and any(folder.glob("build_model_data_*.safetensors"))


@functools.lru_cache(maxsize=1)
def load_body_model() -> BodyModel:
    """The process-wide body model, loaded on first use (not at import)."""
    return BodyModel()

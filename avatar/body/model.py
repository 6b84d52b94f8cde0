"""The Anny body model, wrapped for the toolkit: world frame, one closed body surface.

Anny's full mesh has four closed components (the body, two eyeballs and the mouth interior).
The avatar uses the body component alone, re-indexed compactly, so every exported mesh is one
watertight, edge-manifold component. Everything returned here is in the **world** frame
(metres, +Y up, facing +Z; see :mod:`avatar.geometry.frames`).
"""

from __future__ import annotations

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
from avatar.body.arrays import BodyParts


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


class BodyModel(BodyParts):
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

    @property
    def num_vertices(self) -> int:
        return len(self.vertex_index)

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

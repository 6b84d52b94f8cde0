"""The Anny body model, wrapped for the toolkit: world frame, one closed body surface.

Anny's full mesh has four closed components (the body, two eyeballs and the mouth interior).
The avatar uses the body component alone, re-indexed compactly, so every exported mesh is one
watertight, edge-manifold component. Everything returned here is in the **world** frame
(metres, +Y up, facing +Z; see :mod:`avatar.geometry.frames`).
"""

from __future__ import annotations

import functools
import logging
import os
import time
from dataclasses import dataclass

import numpy as np
import torch

from avatar.errors import DependencyError
from avatar.geometry.frames import anny_to_world_points, anny_to_world_transforms
from avatar.geometry.mesh import largest_component

log = logging.getLogger(__name__)

#: MediaPipe pose landmark index for each of Anny's regressed keypoints (None: not detected).
MEDIAPIPE_FOR_KEYPOINT: dict[str, int | None] = {
    "nose": 0, "left_eye": 2, "right_eye": 5, "left_ear": 7, "right_ear": 8,
    "left_shoulder": 11, "right_shoulder": 12, "left_elbow": 13, "right_elbow": 14,
    "left_wrist": 15, "right_wrist": 16, "left_hip": 23, "right_hip": 24,
    "left_knee": 25, "right_knee": 26, "left_ankle": 27, "right_ankle": 28,
    "left_big_toe": 31, "right_big_toe": 32, "left_small_toe": None, "right_small_toe": None,
    "left_heel": 29, "right_heel": 30,
}

PHENOTYPES = ("gender", "age", "muscle", "weight", "height", "proportions")
#: Names of :attr:`BodyModel.limb_groups` values.
LIMB_GROUPS = ("head", "torso", "arm.L", "arm.R", "leg.L", "leg.R")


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
        cache = os.environ.get("ANNY_CACHE_DIR", "~/.cache/anny")
        log.info("loading the Anny body model (first start builds a ~1.2 GB cache in %s, ~1 min)",
                 cache)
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
        def group(name: str) -> int:
            side = 1 if name.endswith(".L") else 2 if name.endswith(".R") else 0
            if name.startswith(("upperarm", "lowerarm", "wrist", "finger", "metacarpal")):
                return 1 + side  # arm.L 2, arm.R 3
            if name.startswith(("upperleg", "lowerleg", "foot", "toe")):
                return 3 + side  # leg.L 4, leg.R 5
            if name.startswith(("spine", "pelvis", "clavicle", "shoulder", "root")):
                return 1
            return 0
        table = np.array([group(n) for n in self.bone_labels], np.int8)
        return table[self.vertex_bone]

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


@functools.lru_cache(maxsize=1)
def load_body_model() -> BodyModel:
    """The process-wide body model, loaded on first use (not at import)."""
    return BodyModel()

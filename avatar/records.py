"""Records passed between stages: the avatar's surface while it is built, and the mesh as
exported. Frames and units as :mod:`avatar.geometry.frames` fixes them (world metres, +Y up,
facing +Z)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from avatar.body.rig import Skeleton


@dataclass(frozen=True, eq=False)  # arrays inside: compare by identity
class Surface:
    """The avatar's surface between the stages: geometry, UV layout, body parts and skinning.

    Attributes:
        vertices: (V, 3) float32 world metres, in the bind pose (the fitted pose).
        faces: (F, 3) int64, counter-clockwise seen from outside; closed and edge-manifold.
        uv: (T, 2) float32 texture coordinates, v up (OpenGL, as the body model ships them).
        face_uv: (F, 3) int64 into ``uv`` per face corner.
        face_part: (F,) int body-part label (a bone index of the body model) per face.
        joints: (V, 4) int joint indices per vertex; weights: (V, 4) float32, rows summing to 1.
        morph_names: names of the morph targets (facial actions), T of them (may be empty).
        morph_deltas: (T, V, 3) float32 metres, each target's vertex offsets at weight 1, or
            None when T = 0.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    face_uv: np.ndarray
    face_part: np.ndarray
    joints: np.ndarray
    weights: np.ndarray
    morph_names: tuple = field(default_factory=tuple)
    morph_deltas: np.ndarray | None = None

    def translated(self, offset: np.ndarray) -> "Surface":
        """The same surface moved by ``offset`` (3,) metres."""
        return replace(self, vertices=(self.vertices + np.asarray(offset)).astype(np.float32))


@dataclass(frozen=True)
class AvatarMesh:
    """The avatar as exported: one closed surface, textured and skinned.

    Attributes:
        vertices: (V, 3) float32 metres, world frame (+Y up, facing +Z), in the bind pose.
        faces: (F, 3) int64, counter-clockwise seen from outside.
        uv: (T, 2) float32 texture coordinates, glTF convention (origin top-left).
        face_uv: (F, 3) int64 into ``uv``.
        texture: (S, S, 3) uint8 RGB.
        skeleton: the joints; their transforms are the bind pose.
        joints: (V, 4) uint16 joint indices per vertex.
        weights: (V, 4) float32 skin weights per vertex, rows summing to 1.
        morph_names: names of the morph targets (facial actions), T of them (may be empty).
        morph_deltas: (T, V, 3) float32 metres, world frame: each target's vertex offsets at
            weight 1, or None when T = 0.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    face_uv: np.ndarray
    texture: np.ndarray
    skeleton: Skeleton
    joints: np.ndarray
    weights: np.ndarray
    morph_names: tuple = field(default_factory=tuple)
    morph_deltas: np.ndarray | None = None

    def split_by_uv(self):
        """Vertices split where the UV layout has seams (one UV per vertex, as glTF needs).

        Returns:
            source: (N,) int64 original vertex of each split vertex.
            uv: (N, 2) float32 the split vertices' UVs.
            faces: (F, 3) int64 faces over the split vertices.
        """
        key = self.faces.astype(np.int64) * len(self.uv) + self.face_uv
        unique, inverse = np.unique(key.ravel(), return_inverse=True)
        source = unique // len(self.uv)
        return source, self.uv[unique % len(self.uv)], inverse.reshape(-1, 3).astype(np.int64)

"""Exact closest points on a triangle mesh (libigl's AABB tree) and barycentric coordinates."""

from __future__ import annotations

import numpy as np

from avatar.geometry.mesh import as_mesh, as_points


class MeshTree:
    """A mesh with a prebuilt AABB tree for repeated exact closest-point queries."""

    def __init__(self, v: np.ndarray, f: np.ndarray):
        import igl

        self.v, self.f = v, f
        self.tree = igl.AABB()
        self.tree.init(v, f)

    def closest(self, points: np.ndarray):
        # libigl 2.6 (nanobind) returns (sqrD, I, C).
        sq, face, c = self.tree.squared_distance(self.v, self.f, np.ascontiguousarray(points))
        return np.sqrt(np.maximum(sq, 0.0)), np.asarray(face, np.int64), c


def closest_points(points, vertices, faces) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact closest points on a triangle mesh.

    Parameters
    ----------
    points : (n, 3) array_like of float
        Query points, in the mesh's unit.
    vertices : (V, 3) array_like of float
    faces : (F, 3) array_like of int

    Returns
    -------
    distances : (n,) ndarray of float64
        Euclidean point-to-surface distances (exact point-to-triangle), mesh unit.
    face_index : (n,) ndarray of int64
        The nearest face of each point.
    closest : (n, 3) ndarray of float64
        The nearest surface point of each query.
    """
    v, f = as_mesh(vertices, faces)
    p = as_points(points)
    return MeshTree(v, f).closest(p)

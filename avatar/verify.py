"""Checks of a built avatar: mesh invariants, silhouette agreement, keypoint reprojection."""

from __future__ import annotations

import numpy as np


def face_components(faces: np.ndarray) -> np.ndarray:
    """Connected-component label of every face (faces sharing a vertex are connected).

    Args:
        faces: (F, 3) int.

    Returns:
        (F,) int64 labels, 0..C-1.
    """
    import scipy.sparse
    from scipy.sparse.csgraph import connected_components

    faces = np.asarray(faces, dtype=np.int64)
    n = int(faces.max()) + 1 if len(faces) else 0
    edges = np.concatenate((faces[:, [0, 1]], faces[:, [1, 2]]))
    graph = scipy.sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    face_labels = labels[faces[:, 0]]
    return np.unique(face_labels, return_inverse=True)[1].astype(np.int64)


def largest_component(faces: np.ndarray) -> np.ndarray:
    """(K,) int64 indices of the faces of the largest connected component of (F, 3) faces."""
    labels = face_components(faces)
    return np.flatnonzero(labels == np.bincount(labels).argmax())


def mesh_checks(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Topology and sanity checks of a triangle mesh.

    Args:
        vertices: (V, 3) float. faces: (F, 3) int.

    Returns:
        dict with ``vertices``, ``faces``, ``finite``, ``watertight`` (every edge shared by
        exactly two faces, consistently oriented), ``edge_manifold``, ``winding_consistent``,
        ``components``, ``volume`` (m^3, positive when normals point outwards), ``degenerate_faces``.
    """
    faces = np.asarray(faces, dtype=np.int64)
    v = np.asarray(vertices, dtype=np.float64)
    edges = np.concatenate((faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]))
    undirected = np.sort(edges, axis=1)
    _, counts = np.unique(undirected, axis=0, return_counts=True)
    edge_manifold = bool((counts == 2).all())
    # Consistent winding: each directed edge appears once (its twin runs the other way).
    _, dcounts = np.unique(edges, axis=0, return_counts=True)
    winding = bool((dcounts == 1).all()) and edge_manifold
    components = int(face_components(faces).max()) + 1 if len(faces) else 0
    tri = v[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    volume = float(np.einsum("ij,ij->i", tri[:, 0], cross).sum() / 6.0)
    return {
        "vertices": int(len(v)), "faces": int(len(faces)),
        "finite": bool(np.isfinite(v).all()),
        "watertight": edge_manifold and winding and len(faces) > 0,
        "edge_manifold": edge_manifold, "winding_consistent": winding,
        "components": int(components), "volume_m3": volume,
        "degenerate_faces": int((np.linalg.norm(cross, axis=1) < 1e-14).sum()),
    }


def silhouette_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (H, W) bool masks (1.0 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0

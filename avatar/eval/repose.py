"""Re-pose stretch: how a rigged avatar deforms when a viewer animates it.

The avatar is skinned as a glTF viewer skins it (three.js ``SkinnedMesh``: linear blend
skinning with the GLB's bind-pose joint transforms): a bone is turned about its joint by a
rotation given in world axes, every bone below it follows, and each edge's posed length is
divided by its rest length. A well-rigged body keeps nearly every edge under 2x; a web of
surface from an arm to the torso stretches some edges tens of times.

Frames: world metres, +Y up, facing +Z (the GLB's frame).
"""

from __future__ import annotations

import numpy as np

#: The poses the evaluation turns the avatar through: (label, bone, world axis, degrees).
#: Shoulders raise and lower the arm sideways (about +Z), elbows and hips bend (about +X).
STANDARD_POSES = (
    ("shoulder.L +45", "upperarm01.L", (0, 0, 1), 45), ("shoulder.L -45", "upperarm01.L", (0, 0, 1), -45),
    ("shoulder.L +90", "upperarm01.L", (0, 0, 1), 90), ("shoulder.L -90", "upperarm01.L", (0, 0, 1), -90),
    ("shoulder.R +45", "upperarm01.R", (0, 0, 1), -45), ("shoulder.R -45", "upperarm01.R", (0, 0, 1), 45),
    ("shoulder.R +90", "upperarm01.R", (0, 0, 1), -90), ("shoulder.R -90", "upperarm01.R", (0, 0, 1), 90),
    ("elbow.L 90", "lowerarm01.L", (1, 0, 0), -90), ("elbow.R 90", "lowerarm01.R", (1, 0, 0), -90),
    ("hip.L 45", "upperleg01.L", (1, 0, 0), -45), ("hip.R 45", "upperleg01.R", (1, 0, 0), -45),
)


def axis_angle(axis, degrees: float) -> np.ndarray:
    """(3, 3) rotation by ``degrees`` about the unit ``axis`` (3,)."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    t = np.radians(degrees)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * (k @ k)


def descendants(parents: np.ndarray, bone: int) -> np.ndarray:
    """(J,) bool: ``bone`` and every bone below it in the hierarchy."""
    parents = np.asarray(parents)
    below = np.zeros(len(parents), bool)
    below[bone] = True
    for j in range(len(parents)):  # parents precede children in the body model's order
        k = j
        while k >= 0 and not below[k]:
            k = parents[k]
        if k >= 0:
            below[j] = True
    return below


def posed_vertices(vertices: np.ndarray, joints: np.ndarray, weights: np.ndarray,
                   bind: np.ndarray, parents: np.ndarray, bone: int,
                   rotation: np.ndarray) -> np.ndarray:
    """The mesh with ``bone`` turned by ``rotation`` (3, 3, world axes) about its joint.

    Args:
        vertices: (V, 3) bind-pose vertices; joints: (V, K) int, weights: (V, K) skinning.
        bind: (J, 4, 4) bone-local -> world transforms of the bind pose.
        parents: (J,) parent index per bone (-1 for the root).
        bone: the bone turned; rotation: its turn.

    Returns:
        (V, 3) float64 skinned vertices.
    """
    bind = np.asarray(bind, np.float64)
    pivot = bind[bone, :3, 3]
    turn = np.eye(4)
    turn[:3, :3] = rotation
    turn[:3, 3] = pivot - rotation @ pivot
    skinning = np.tile(np.eye(4), (len(bind), 1, 1))
    skinning[descendants(parents, bone)] = turn  # W'_k W_k^-1 for every moved bone
    v = np.asarray(vertices, np.float64)
    homo = np.concatenate((v, np.ones((len(v), 1))), axis=1)
    w = np.asarray(weights, np.float64)
    blended = np.einsum("vk,vkij->vij", w, skinning[np.asarray(joints, np.int64)])
    return np.einsum("vij,vj->vi", blended, homo)[:, :3]


def edge_stretch(rest: np.ndarray, posed: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(E,) posed / rest length of every unique edge of ``faces`` (zero-length edges: 1)."""
    from avatar.geometry.mesh import unique_edges

    e = unique_edges(faces)
    r = np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1)
    p = np.linalg.norm(posed[e[:, 0]] - posed[e[:, 1]], axis=1)
    return np.where(r > 1e-9, p / np.maximum(r, 1e-9), 1.0)


def repose_stretch(vertices, faces, joints, weights, bind, parents, bone_names,
                   poses=STANDARD_POSES) -> dict:
    """Edge stretch of the avatar turned through ``poses``.

    Args:
        vertices (V, 3), faces (F, 3), joints (V, K), weights (V, K): the skinned mesh (its
            bind pose); bind (J, 4, 4), parents (J,), bone_names (J,): its skeleton.
        poses: (label, bone name, world axis, degrees) tuples (:data:`STANDARD_POSES`);
            poses whose bone the skeleton lacks are skipped.

    Returns:
        dict: per pose label ``{"over_2x": share of edges stretched more than 2x, "over_4x",
        "max"}``, and ``"worst"`` with the same keys over all poses (the largest of each).
    """
    names = list(bone_names)
    out, worst = {}, {"over_2x": 0.0, "over_4x": 0.0, "max": 1.0}
    rest = np.asarray(vertices, np.float64)
    for label, bone, axis, degrees in poses:
        if bone not in names:
            continue
        posed = posed_vertices(rest, joints, weights, bind, parents, names.index(bone),
                               axis_angle(axis, degrees))
        s = edge_stretch(rest, posed, faces)
        row = {"over_2x": float((s > 2).mean()), "over_4x": float((s > 4).mean()),
               "max": float(s.max())}
        out[label] = row
        worst = {k: max(worst[k], row[k]) for k in worst}
    out["worst"] = worst
    return out


def glb_repose_stretch(path, poses=STANDARD_POSES) -> dict:
    """:func:`repose_stretch` of a GLB file as the toolkit writes it (one skinned mesh)."""
    from avatar.stages.export import read_skinned_glb

    g = read_skinned_glb(path)
    bind = np.linalg.inv(g["inverse_bind"])
    return repose_stretch(g["positions"], g["indices"], g["joints"], g["weights"], bind,
                          g["parents"], g["names"], poses)

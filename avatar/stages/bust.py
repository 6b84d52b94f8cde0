"""The bust: for a portrait or an upper-body photo, the avatar is the head, neck and shoulders
(down to what the photo shows), cut by a plane across the torso and closed with a flat base.

The cut keeps the surface's own triangles above the plane (the fused face with its detail,
UVs, skin weights and morph targets untouched), moves the vertices of the cut's boundary onto
the plane (a straight base, not the mesh's zig-zag), and closes each boundary loop with a fan
of triangles round its centre: the result is closed and edge-manifold by construction. Pieces
cut off from the bust (a hand raised above the cut, whose forearm crosses it) are dropped and
counted.

Frames: world metres, +Y up (the fit's frame). The plane's normal is the torso's up axis (the
pelvis-to-neck direction of the fitted skeleton), so a leaning person is cut across the torso.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from avatar.errors import MeshError
from avatar.records import Surface

#: metres below the shoulders a bust reaches at least (chest) and at most (waist)
BUST_DEPTH_M = (0.14, 0.45)


@dataclass(frozen=True)
class BustCut:
    """Where a bust is cut and what the cut did.

    Attributes:
        origin: (3,) a point of the plane (world metres); normal: (3,) unit, pointing up the
            torso (kept side).
        depth_m: the plane's distance below the shoulders' centre, metres.
        reason: why it lies there (the photo's lower edge, or a bound of :data:`BUST_DEPTH_M`).
        loops: boundary loops closed; dropped_faces: faces of pieces cut off from the bust.
    """

    origin: np.ndarray
    normal: np.ndarray
    depth_m: float
    reason: str
    loops: int = 0
    dropped_faces: int = 0

    def report(self) -> dict:
        return {"depth_below_shoulders_m": round(self.depth_m, 4), "reason": self.reason,
                "normal": [round(float(x), 4) for x in self.normal],
                "loops_closed": self.loops, "dropped_faces": self.dropped_faces}


def bust_plane(fit, model, camera) -> BustCut:
    """The cut of a bust: across the torso below the shoulders, at the photo's lower edge
    (what the photo shows) within :data:`BUST_DEPTH_M`.

    Args:
        fit: the :class:`~avatar.fitting.body.BodyFit` (world frame); model: its body model
            (bone names ``pelvis.L``/``.R``, ``neck01``, ``upperarm01.L``/``.R``).
        camera: the fit's orthographic camera (``scale``, ``cy``, ``height``).
    """
    joint = {name: np.asarray(fit.bone_transforms[model.bone(name), :3, 3], np.float64)
             for name in ("pelvis.L", "pelvis.R", "neck01", "upperarm01.L", "upperarm01.R")}
    pelvis = (joint["pelvis.L"] + joint["pelvis.R"]) / 2
    up = joint["neck01"] - pelvis
    normal = up / max(float(np.linalg.norm(up)), 1e-9)
    shoulders = (joint["upperarm01.L"] + joint["upperarm01.R"]) / 2
    bottom_y = (camera.cy - camera.height) / camera.scale  # world y of the photo's lower edge
    shown = (shoulders[1] - bottom_y) / max(float(normal[1]), 0.3)
    lo, hi = BUST_DEPTH_M
    if shown < lo:
        depth, reason = lo, (f"the photo ends {max(shown, 0.0):.2f} m below the shoulders: the "
                             f"bust keeps the chest ({lo:.2f} m)")
    elif shown > hi:
        depth, reason = hi, f"the photo shows more: the bust ends at the waist ({hi:.2f} m)"
    else:
        depth, reason = shown, "at the photo's lower edge"
    return BustCut(origin=shoulders - depth * normal, normal=normal, depth_m=float(depth),
                   reason=reason)


def cut_surface(surface: Surface, cut: BustCut) -> tuple[Surface, BustCut]:
    """Cut ``surface`` by ``cut``'s plane and close it: (the bust's
    :class:`~avatar.records.Surface`, the cut with its loop and dropped-face counts).

    A face is kept when its three vertices lie on the kept side; the boundary vertices are
    moved onto the plane; each boundary loop gets a centre vertex (the weights, joints of its
    first vertex; no morph offset) and a fan of faces wound to face down the torso, whose UVs
    are those of the boundary (the base takes the colour of the garment at the cut).

    Raises:
        MeshError: nothing of the surface lies above the plane.
    """
    from avatar.geometry.mesh import boundary_loops, fan_faces, half_edges, largest_component

    v = np.asarray(surface.vertices, np.float64)
    faces = np.asarray(surface.faces, np.int64)
    height = (v - cut.origin) @ cut.normal
    keep = (height[faces] > 0).all(axis=1)
    if not keep.any():
        raise MeshError("the bust's plane leaves no surface above it: is the fitted body "
                        "upright?")
    kept = faces[keep]
    main = largest_component(kept)  # face indices
    dropped = int(len(kept) - len(main))
    face_idx = np.flatnonzero(keep)[main]
    kept = faces[face_idx]

    # Boundary half-edges: (a -> b) of a kept face whose twin (b -> a) is not in the mesh.
    corner = half_edges(kept)
    loops, closed = boundary_loops(kept)
    v = v.copy()
    bverts = np.unique(corner[np.concatenate(loops)]) if loops else np.zeros(0, np.int64)
    v[bverts] -= np.outer((v[bverts] - cut.origin) @ cut.normal, cut.normal)
    if not closed:
        raise MeshError("the bust's cut left an open boundary that is not a loop: the "
                        "surface was not closed")

    new_faces, new_uv_idx, new_part = [], [], []
    centres, joint_rows, weight_rows = [], [], []
    for loop in loops:
        # Half-edge e is corner e % 3 of kept face e // 3, running to the next corner.
        ring = corner[loop, 0]
        centre = len(v) + len(centres)
        centres.append(v[ring].mean(axis=0))
        joint_rows.append(surface.joints[ring[0]])
        weight_rows.append(surface.weights[ring[0]])
        corner_uv = surface.face_uv[face_idx[loop // 3]]
        ua = corner_uv[np.arange(len(loop)), loop % 3]
        ub = corner_uv[np.arange(len(loop)), (loop % 3 + 1) % 3]
        new_faces.append(fan_faces(ring, centre))
        new_uv_idx.append(np.stack((ub, ua, ua), 1))
        new_part.append(surface.face_part[face_idx[loop // 3]])
    vertices = np.concatenate((v, np.asarray(centres).reshape(-1, 3)))
    all_faces = np.concatenate((kept, *new_faces)).astype(np.int64)
    face_uv = np.concatenate((surface.face_uv[face_idx], *new_uv_idx)).astype(np.int64)
    face_part = np.concatenate((surface.face_part[face_idx], *new_part))
    joints = np.concatenate((surface.joints, np.asarray(joint_rows).reshape(-1, 4)))
    weights = np.concatenate((surface.weights, np.asarray(weight_rows).reshape(-1, 4)))
    deltas = surface.morph_deltas
    if deltas is not None:
        deltas = np.concatenate((deltas, np.zeros((len(deltas), len(centres), 3),
                                                  deltas.dtype)), axis=1)
    # Drop the vertices no face uses any more.
    used = np.unique(all_faces)
    remap = np.full(len(vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    bust = replace(surface, vertices=vertices[used].astype(np.float32), faces=remap[all_faces],
                   face_uv=face_uv, face_part=face_part.astype(surface.face_part.dtype),
                   joints=joints[used].astype(surface.joints.dtype),
                   weights=weights[used].astype(np.float32),
                   morph_deltas=None if deltas is None else deltas[:, used])
    return bust, replace(cut, loops=len(loops), dropped_faces=dropped)

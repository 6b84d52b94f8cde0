"""Build ``models/face_model.npz``: the linear head model of :mod:`avatar.face.model`.

Steps (all deterministic for ``--seed``; the file records the seeds, counts and timings):

1. **Anny**: the full-body model with the 163-bone MakeHuman rig (it has the jaw bone the
   default rig lacks), all local changes, all 11 phenotypes and the 52 facial actions, float64.
   Its vertices are those of :class:`avatar.body.model.BodyModel` (checked).
2. **Topology**: the head of the body surface (faces Anny labels ``head``, ``eye_cavity``,
   ``mouth_cavity``, as :mod:`avatar.synth.heads` cuts it) plus the two eyeballs.
3. **Identity**: ``--heads`` random identities (phenotypes; the local changes that move the
   head, chosen by measuring each on the head) in the rest pose, in the head frame (world axes,
   origin at the head joint), vertices and the jaw/eye joints; PCA, ``--components`` kept.
4. **Expression**: each facial action's offsets at the neutral identity (Anny adds them to
   any identity unchanged; that is measured too).
5. **Jaw and eyes**: the jaw bone's (and its children's) skin weights, the eye bones' weights.
6. **Linearisation error** against Anny on ``--test-heads`` held-out heads with random
   expressions, jaw and gaze, and on :func:`avatar.synth.heads.sample_head` identities.
7. **Landmarks**: near-frontal photo-like renders (:func:`avatar.synth.heads.render_head`) of
   ``--render-identities`` heads x ``--views``, MediaPipe's 478-point face mesh
   (:class:`avatar.stages.detect.Detector`), each landmark's pixel ray cast onto the posed head
   (eyeballs and the rest of the body too, as occluders; a face-mesh point whose ray meets an
   eyeball moves to the nearest point of the lids; the 10 iris points are cast onto the
   eyeballs alone, lids or not), each hit mapped to the same (face, barycentric) point of the
   mean head; per landmark the geometric median of those points, projected onto the mean
   surface, is the correspondence; the median distance of the estimates from it is its
   spread. A landmark is valid when it was found in ``--min-fraction`` of the renders.

Usage: ``.venv/bin/python scripts/make_face_model.py [--out models/face_model.npz]``
(4-5 minutes on 2 cores, 2.2 GB; the first run also builds Anny's cache of the MakeHuman-rig
model, ~2 minutes and ~0.7 GB in ``$ANNY_CACHE_DIR``; ``--quick`` for a small smoke build).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from avatar.errors import DependencyError
from avatar.eval.provenance import git_revision
from avatar.system import sha256_file
from avatar.face.model import (EYE_CAVITY, EYE_LEFT, EYE_RIGHT, FORMAT_VERSION, JOINTS,
                              MEDIAPIPE_LANDMARKS, MODEL_PATH, MOUTH_CAVITY, NUM_LANDMARKS, SKIN,
                              FaceModel, head_to_world)
from avatar.geometry.frames import ANNY_TO_WORLD, anny_to_world_points

REPO = Path(__file__).resolve().parent.parent
log = logging.getLogger("make_face_model")

_HEAD_LABELS = ((SKIN, ["head"]), (EYE_CAVITY, ["eye_cavity.L", "eye_cavity.R"]),
                (MOUTH_CAVITY, ["mouth_cavity"]))
_BATCH = 50
_IRIS = 468  #: MediaPipe's 10 iris points (refine_landmarks) come after the 468 mesh points


# ----------------------------------------------------------------------------------------------
# Anny and the topology


def load_anny():
    """The MakeHuman-rig Anny (float64) and the project's body model."""
    try:
        import anny
    except ImportError as exc:
        raise DependencyError(f"anny cannot be imported ({exc}): run `make setup`") from exc
    from avatar.body.model import load_body_model

    body = load_body_model()
    model = anny.Anny(rig="makehuman", skinning_method="lbs", local_changes="all",
                      facial_actions="all", phenotypes="all").to(dtype=torch.float64)
    ref = body.anny.template_vertices.double()
    if model.template_vertices.shape != ref.shape or \
            float((model.template_vertices - ref).abs().max()) > 1e-6:
        raise DependencyError("anny's MakeHuman-rig model has other vertices than the body "
                              "model: this anny version is not supported")
    for bone in ("head",) + JOINTS:
        if bone not in model.bone_labels:
            raise DependencyError(f"anny's MakeHuman rig has no {bone!r} bone: this anny version "
                                  "is not supported")
    return model, body


def head_topology(model, body) -> dict:
    """Head-surface vertices and faces (the body mesh's, as synth_head cuts them), eyeballs."""
    from anny.face_segmentation import get_face_segmentation_mask

    from avatar.geometry.mesh import face_components, largest_component

    faces_all = model.faces.numpy().astype(np.int64)
    body_faces_idx = largest_component(faces_all)
    full_index = body.vertex_index.numpy()
    remap = np.full(len(model.template_vertices), -1, np.int64)
    remap[full_index] = np.arange(len(full_index))
    if not np.array_equal(remap[faces_all[body_faces_idx]], body.faces):
        raise DependencyError("anny's faces differ from the body model's: unsupported anny")
    label = np.full(len(body_faces_idx), -1, np.int64)
    for value, labels in _HEAD_LABELS:
        mask = get_face_segmentation_mask(model, labels).numpy()[body_faces_idx]
        label[mask] = value
    in_head = label >= 0
    head_faces_body = body.faces[in_head]
    region = np.unique(head_faces_body)  # compact body indices, sorted (as synth_head's)
    local = np.full(body.num_vertices, -1, np.int64)
    local[region] = np.arange(len(region))
    # Eyeballs: the two smallest other components, the left (+x) first.
    comp = face_components(faces_all)
    others = [c for c in range(comp.max() + 1) if c != comp[body_faces_idx[0]]]
    parts = sorted((np.unique(faces_all[comp == c]) for c in others), key=len)
    template = model.template_vertices.numpy()
    eyes = sorted(parts[:2], key=lambda p: -template[p, 0].mean())
    if len(parts) != 3 or len(eyes[0]) != len(eyes[1]):
        raise DependencyError("anny's mesh does not have two eyeballs and a tongue beside the "
                              "body: this anny version is not supported")
    anny_vertex = np.concatenate((full_index[region], eyes[0], eyes[1]))
    to_model = np.full(len(template), -1, np.int64)
    to_model[anny_vertex] = np.arange(len(anny_vertex))
    faces = [local[head_faces_body]]
    part = [label[in_head]]
    for side, e in ((EYE_LEFT, eyes[0]), (EYE_RIGHT, eyes[1])):
        ef = faces_all[np.isin(faces_all, e).all(axis=1)]
        faces.append(to_model[ef])
        part.append(np.full(len(ef), side))
    faces = np.concatenate(faces)
    if (faces < 0).any():
        raise DependencyError("head topology: a face uses a vertex outside the head")
    return {"region": region, "anny_vertex": anny_vertex, "faces": faces,
            "face_part": np.concatenate(part).astype(np.uint8), "body_faces_idx": body_faces_idx,
            "body_face": np.flatnonzero(in_head),
            "num_head": len(region)}


class AnnyHeads:
    """Evaluate Anny and cut out the face model's points (head frame, float64)."""

    def __init__(self, model, topo: dict) -> None:
        self.model = model
        self.anny_vertex = torch.from_numpy(topo["anny_vertex"])
        self.bones = [model.bone_labels.index(b) for b in ("head",) + JOINTS]
        self.phen = list(model.phenotype_labels)
        self.local = list(model.local_change_labels)
        self.actions = list(model.facial_action_labels)

    def rest_head_origin(self, out) -> torch.Tensor:
        return anny_to_world_points(out["rest_bone_poses"][:, self.bones[0], :3, 3])

    @torch.no_grad()
    def points(self, phen, local, actions=None, pose=None) -> np.ndarray:
        """(B, P, 3) float64 head frame: vertices (posed by ``pose`` if given), then the rest
        joints. Inputs (B, 11), (B, L), (B, 52), (B, J, 4, 4) local-ref rotations of the bones
        other than the root (the root stays at rest); batched internally."""
        n = len(phen)
        out_all = []
        for s in range(0, n, _BATCH):
            sl = slice(s, min(n, s + _BATCH))
            b = sl.stop - sl.start
            p = torch.as_tensor(phen[sl], dtype=torch.float64)
            lc = torch.as_tensor(local[sl], dtype=torch.float64)
            fa = torch.zeros(b, len(self.actions), dtype=torch.float64) if actions is None else \
                torch.as_tensor(actions[sl], dtype=torch.float64)
            rest = torch.eye(4, dtype=torch.float64).expand(b, len(self.model.bone_labels), 4, 4)
            out = self.model(pose_parameters=rest, phenotype_kwargs=p, local_changes_kwargs=lc,
                             facial_actions=fa)
            v = out["rest_vertices"]
            if pose is not None:
                # The MakeHuman rig's root parameter is its absolute pose (identity is not the
                # rest pose): start from the parameters that reproduce the rest pose.
                ps = self.model.get_pose_parameterization(
                    {"rest_bone_poses": out["rest_bone_poses"],
                     "bone_poses": out["rest_bone_poses"]}, "local-ref").clone()
                given = torch.as_tensor(pose[sl], dtype=torch.float64)
                ps[:, 1:] = ps[:, 1:] @ given[:, 1:]
                v = self.model(pose_parameters=ps, phenotype_kwargs=p, local_changes_kwargs=lc,
                               facial_actions=fa)["vertices"]
            v = anny_to_world_points(v[:, self.anny_vertex])
            j = anny_to_world_points(out["rest_bone_poses"][:, self.bones[1:], :3, 3])
            origin = self.rest_head_origin(out)
            out_all.append((torch.cat((v, j), dim=1) - origin[:, None]).numpy())
        return np.concatenate(out_all)

    def neutral(self, n: int = 1):
        """Neutral inputs: phenotypes 0.5 (races 1/3 each), no local change."""
        phen = np.full((n, len(self.phen)), 0.5)
        for k, name in enumerate(self.phen):
            if name in ("african", "asian", "caucasian"):
                phen[:, k] = 1.0 / 3.0
        return phen, np.zeros((n, len(self.local)))


def head_local_changes(heads: AnnyHeads, num_head: int, threshold_m: float = 0.001):
    """The local changes that shape the head: at +1 or -1 (neutral phenotypes), some head-
    surface vertex moves by more than ``threshold_m`` in the head frame.

    Returns (labels, largest movement in metres per label)."""
    phen, local = heads.neutral(1)
    base = heads.points(phen, local)[0, :num_head]
    n = len(heads.local)
    pts = heads.points(np.repeat(phen, 2 * n, 0), np.concatenate((np.eye(n), -np.eye(n))))
    move = np.linalg.norm(pts[:, :num_head] - base, axis=2).max(axis=1)
    move = np.maximum(move[:n], move[n:])
    keep = [label for label, m in zip(heads.local, move) if m > threshold_m]
    return keep, {label: float(m) for label, m in zip(heads.local, move)}


# ----------------------------------------------------------------------------------------------
# Sampling


def sample_identities(rng, n: int, heads: AnnyHeads, local_labels: list, active: float = 0.6,
                      sigma: float = 0.4, wide: float = 0.8):
    """Random identities: (n, 11) phenotypes, (n, L) local changes (L = all of Anny's; only
    ``local_labels`` nonzero). Broader than :mod:`avatar.synth.heads`'s, so its heads lie inside:
    ages mostly adult (a quarter children and teens), mixed ancestries, 60% of the head's local
    changes active at N(0, 0.4) (a tenth of the heads at N(0, 0.8)), left and right mirrored
    with jitter in 60% of the heads, independent otherwise."""
    phen = np.zeros((n, len(heads.phen)))
    local = np.zeros((n, len(heads.local)))
    col = {name: k for k, name in enumerate(heads.local)}
    for i in range(n):
        p = dict(zip(heads.phen, rng.uniform(0, 1, len(heads.phen))))
        p["age"] = rng.uniform(0.3, 0.5) if rng.random() < 0.25 else rng.uniform(0.5, 1.0)
        race = rng.dirichlet((0.7, 0.7, 0.7))
        for name, value in zip(("african", "asian", "caucasian"), race):
            if name in p:
                p[name] = value
        phen[i] = [p[name] for name in heads.phen]
        sd = wide if rng.random() < 0.1 else sigma
        mirrored = rng.random() < 0.6
        for label in local_labels:
            if mirrored and label.startswith("r-") and "l-" + label[2:] in col:
                continue
            if rng.random() < active:
                v = float(np.clip(rng.normal(0, sd), -1, 1))
                local[i, col[label]] = v
                if mirrored and label.startswith("l-") and "r-" + label[2:] in col:
                    local[i, col["r-" + label[2:]]] = np.clip(v + rng.normal(0, 0.08), -1, 1)
    return phen, local


def sample_expressions(rng, n: int, num: int) -> np.ndarray:
    """(n, num) facial-action weights: a quarter of the actions active at U(0, 1); one head in
    ten extreme (half of them at 1)."""
    e = np.where(rng.random((n, num)) < 0.25, rng.uniform(0, 1, (n, num)), 0.0)
    extreme = rng.random(n) < 0.1
    e[extreme] = np.where(rng.random((int(extreme.sum()), num)) < 0.5, 1.0, e[extreme])
    return e


# ----------------------------------------------------------------------------------------------
# The linear model


def pca(x: np.ndarray, k: int):
    """Mean (D,), the first k principal directions (k, D) and their std (k,); x (N, D)."""
    mean = x.mean(axis=0)
    xc = x - mean
    gram = xc @ xc.T
    w, u = np.linalg.eigh(gram)
    order = np.argsort(w)[::-1][:k]
    w, u = np.maximum(w[order], 1e-30), u[:, order]
    directions = (xc.T @ u / np.sqrt(w)).T
    # A fixed sign per direction (eigenvectors have none): its largest coordinate positive.
    directions *= np.sign(directions[np.arange(k), np.abs(directions).argmax(axis=1)])[:, None]
    std = np.sqrt(w / (len(x) - 1))
    return mean, directions, std, np.sqrt(np.maximum(np.linalg.eigvalsh(gram)[::-1], 0)
                                          / (len(x) - 1))


def skin_weights(model, anny_vertex: np.ndarray, root: str) -> np.ndarray:
    """(V,) sum of the skin weights of bone ``root`` and its descendants."""
    parents = np.asarray(model.bone_parents)
    r = model.bone_labels.index(root)
    subtree = set()
    for b in range(len(parents)):
        c = b
        while c >= 0:
            if c == r:
                subtree.add(b)
                break
            c = parents[c]
    idx = model.vertex_bone_indices.numpy()[anny_vertex]
    w = model.vertex_bone_weights.numpy()[anny_vertex].astype(np.float64)
    w = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-12)
    return (w * np.isin(idx, sorted(subtree))).sum(axis=1)


def anny_pose(model, jaw_anny: np.ndarray, eyes_anny: np.ndarray) -> np.ndarray:
    """(B, J, 4, 4) local-ref pose with the jaw and eye bones rotated (anny-axes rotvecs)."""
    from scipy.spatial.transform import Rotation

    b = len(jaw_anny)
    pose = np.tile(np.eye(4), (b, len(model.bone_labels), 1, 1))
    for bone, rv in (("jaw", jaw_anny), ("eye.L", eyes_anny[:, 0]), ("eye.R", eyes_anny[:, 1])):
        pose[:, model.bone_labels.index(bone), :3, :3] = Rotation.from_rotvec(rv).as_matrix()
    return pose


def error_stats(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray | None = None) -> dict:
    """Per-vertex distances (mm): mean, median, p99, max over heads x vertices."""
    d = np.linalg.norm(pred - truth, axis=-1) * 1000.0
    if mask is not None:
        d = d[:, mask]
    return {"mean_mm": float(d.mean()), "median_mm": float(np.median(d)),
            "p99_mm": float(np.percentile(d, 99)), "max_mm": float(d.max()),
            "per_head_mean_max_mm": float(d.mean(axis=1).max())}


# ----------------------------------------------------------------------------------------------
# Landmarks


def pixel_rays(cam, uv: np.ndarray):
    """World rays (origins (N, 3), unit directions (N, 3)) through pixels ``uv`` (N, 2) of a
    :class:`avatar.synth.people.SynthCamera` (pixel centres at +0.5, as its ``project``)."""
    uv = np.asarray(uv, np.float64)
    r, t = cam.view[:3, :3], cam.view[:3, 3]
    if cam.kind == "ortho":
        # u = scale * x + cx, v = -scale * y + cy in world x, y; the camera looks down -Z.
        x = (uv[:, 0] - cam.cx) / cam.scale
        y = -(uv[:, 1] - cam.cy) / cam.scale
        origins = np.stack((x, y, np.full(len(uv), t[2])), axis=1)
        dirs = np.tile(-r[:, 2], (len(uv), 1))
        return origins, dirs
    local = np.stack(((uv[:, 0] - cam.cx) / cam.fx, -(uv[:, 1] - cam.cy) / cam.fy,
                      -np.ones(len(uv))), axis=1)
    dirs = local @ r.T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return np.tile(t, (len(uv), 1)), dirs


def cast_rays(origins: np.ndarray, dirs: np.ndarray, triangles: np.ndarray, chunk: int = 32):
    """First hits of rays on triangles (Möller-Trumbore, both sides, t > 0).

    Args:
        origins, dirs: (N, 3); triangles: (F, 3, 3).

    Returns:
        face (N,) int64 (-1: no hit), t (N,), bary (N, 3) float64 (w0, w1, w2 of the corners).
    """
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    e1, e2 = b - a, c - a
    face = np.full(len(origins), -1, np.int64)
    t_best = np.full(len(origins), np.inf)
    bary = np.zeros((len(origins), 3))
    for s in range(0, len(origins), chunk):
        o, d = origins[s:s + chunk, None], dirs[s:s + chunk, None]
        p = np.cross(d, e2[None])
        det = (e1[None] * p).sum(-1)
        ok = np.abs(det) > 1e-14
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tv = o - a[None]
        u = (tv * p).sum(-1) * inv
        q = np.cross(tv, e1[None])
        v = (d * q).sum(-1) * inv
        t = (e2[None] * q).sum(-1) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
        t = np.where(hit, t, np.inf)
        k = t.argmin(axis=1)
        rows = np.arange(len(k))
        found = np.isfinite(t[rows, k])
        idx = np.arange(s, s + len(k))[found]
        face[idx] = k[found]
        t_best[idx] = t[rows, k][found]
        uu, vv = u[rows, k][found], v[rows, k][found]
        bary[idx] = np.stack((1 - uu - vv, uu, vv), axis=1)
    return face, t_best, bary


def cast_rays_screened(origins: np.ndarray, dirs: np.ndarray, uv: np.ndarray,
                       triangles: np.ndarray, tri_uv: np.ndarray):
    """:func:`cast_rays` for rays through pixels ``uv`` (N, 2) of the camera in which the
    triangles project to ``tri_uv`` (F, 3, 2): each ray is tested only against the triangles
    whose pixel bounding box (1 px margin) holds its pixel. Same returns."""
    lo, hi = tri_uv.min(axis=1) - 1.0, tri_uv.max(axis=1) + 1.0
    face = np.full(len(origins), -1, np.int64)
    t = np.full(len(origins), np.inf)
    bary = np.zeros((len(origins), 3))
    for i in range(len(origins)):
        cand = np.flatnonzero((lo[:, 0] <= uv[i, 0]) & (uv[i, 0] <= hi[:, 0])
                              & (lo[:, 1] <= uv[i, 1]) & (uv[i, 1] <= hi[:, 1]))
        if not len(cand):
            continue
        f, ti, b = cast_rays(origins[i:i + 1], dirs[i:i + 1], triangles[cand])
        if f[0] >= 0:
            face[i], t[i], bary[i] = cand[f[0]], ti[0], b[0]
    return face, t, bary


def geometric_median(points: np.ndarray, iterations: int = 100) -> np.ndarray:
    """Weiszfeld's geometric median of (N, 3) points."""
    m = np.median(points, axis=0)
    for _ in range(iterations):
        d = np.maximum(np.linalg.norm(points - m, axis=1), 1e-9)
        new = (points / d[:, None]).sum(axis=0) / (1.0 / d).sum()
        if np.linalg.norm(new - m) < 1e-9:
            break
        m = new
    return m


def closest_on_faces(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray):
    """(face index (N,), barycentric (N, 3)) of the closest surface points."""
    import igl

    _, fi, c = igl.point_mesh_squared_distance(np.ascontiguousarray(points, np.float64),
                                               np.ascontiguousarray(vertices, np.float64),
                                               np.ascontiguousarray(faces, np.int64))
    fi = np.asarray(fi, np.int64).ravel()
    tri = vertices[faces[fi]]
    bary = barycentric(np.asarray(c, np.float64), tri)
    return fi, bary


def barycentric(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(N, 3) barycentric coordinates of points p (N, 3) in triangles (N, 3, 3), clipped to the
    triangle and normalised."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = np.maximum(d00 * d11 - d01 * d01, 1e-30)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    out = np.clip(np.stack((1 - v - w, v, w), axis=1), 0, None)
    return out / out.sum(axis=1, keepdims=True)


def render_specs(first_seed: int, identities: int, views: int, rng):
    """Neutral, near-frontal head specs from :func:`avatar.synth.heads.sample_head`: the
    identity, appearance and light of each seed; no expression; the head turned (yaw within
    25 degrees, pitch 12, roll 8, over the neck and head bones as synth_head splits it); gaze
    ahead; hair no thicker than 6 mm (so the hairline, not a cap, frames the forehead)."""
    from avatar.synth.heads import sample_head

    specs = []
    for i in range(identities):
        base = sample_head(first_seed + i)
        arms = [(b, rv) for b, rv in base.pose if b.startswith("upperarm")]
        for j in range(views):
            yaw = 0.0 if j == 0 else float(rng.uniform(-0.44, 0.44))
            pitch, roll = float(rng.uniform(-0.2, 0.2)), float(rng.uniform(-0.14, 0.14))
            pose = [("root", (0.0, 0.0, 0.0))]
            pose += [(bone, (pitch * s, roll * s, yaw * s))
                     for bone, s in (("neck01", 0.3), ("neck02", 0.2), ("head", 0.5))]
            pose += [("eye.L", (0.0, 0.0, 0.0)), ("eye.R", (0.0, 0.0, 0.0))] + arms
            specs.append(dataclasses.replace(
                base, expression="neutral", strength="neutral", facial_actions=(),
                pose=tuple(pose), hair_offset=min(base.hair_offset, 0.006)))
    return specs


def correspondence(fm_mean: np.ndarray, topo: dict, first_seed: int, identities: int,
                   views: int, seed: int, size: int, min_fraction: float) -> dict:
    """Run MediaPipe on renders, cast the landmarks onto the heads, take the consensus."""
    from avatar.config import DetectConfig
    from avatar.stages.detect import Detector
    from avatar.synth.heads import head_mesh, load_head_model, render_head

    hm = load_head_model()
    region, faces, part = topo["region"], topo["faces"], topo["face_part"]
    nh = topo["num_head"]
    rng = np.random.default_rng([seed, 0x1A4D])
    specs = render_specs(first_seed, identities, views, rng)
    obs_point = [[] for _ in range(NUM_LANDMARKS)]  # canonical (mean head) points, metres
    obs_part = [[] for _ in range(NUM_LANDMARKS)]
    detected = 0
    reasons = {"no_face": 0}
    miss = np.zeros(NUM_LANDMARKS, np.int64)
    occluded = np.zeros(NUM_LANDMARKS, np.int64)
    samples_meta = []
    snapped = []  # face-mesh points moved from an eyeball to the lids
    head_faces = np.flatnonzero(~np.isin(part, (EYE_LEFT, EYE_RIGHT)))
    t_render = t_detect = t_cast = 0.0
    with Detector(DetectConfig()) as detector:
        for k, spec in enumerate(specs):
            t0 = time.perf_counter()
            head = head_mesh(spec, hm, levels=1)
            sample = render_head(head, seed=seed * 100_000 + k, size=size, crop=1.7)
            t1 = time.perf_counter()
            det = detector.detect(sample.rgb)
            t2 = time.perf_counter()
            t_render += t1 - t0
            t_detect += t2 - t1
            found = [f for f in det.faces if f.landmarks is not None]
            if not found:
                reasons["no_face"] += 1
                continue
            face = max(found, key=lambda f: (f.box[2] - f.box[0]) * (f.box[3] - f.box[1]))
            detected += 1
            # The posed surface: head (level 0), eyeballs (their original vertices), body.
            eye_v = head.eye_vertices[:, :len(topo["anny_vertex"][nh:]) // 2].reshape(-1, 3)
            verts = np.concatenate((head.body_vertices[region], eye_v)).astype(np.float64)
            body_rest = head.body_vertices.astype(np.float64)
            tris = np.concatenate((verts[faces], body_rest[head.body_faces]))
            owner = np.concatenate((np.arange(len(faces)), np.full(len(head.body_faces), -1)))
            # Only triangles that can be seen in the crop.
            uvs = sample.camera.project(tris.reshape(-1, 3)).reshape(-1, 3, 2)
            inside = ((uvs[..., 0] > -8) & (uvs[..., 0] < size + 8) & (uvs[..., 1] > -8)
                      & (uvs[..., 1] < size + 8)).any(axis=1)
            tris, owner, uvs = tris[inside], owner[inside], uvs[inside]
            uv = face.landmarks[:, :2].astype(np.float64)
            origins, dirs = pixel_rays(sample.camera, uv)
            hit, t, bary = cast_rays_screened(origins[:_IRIS], dirs[:_IRIS], uv[:_IRIS], tris,
                                              uvs)
            # Iris points lie on the eyeball even where a lid hides them: the eyeballs alone.
            eye_tris = np.flatnonzero(np.isin(part[np.maximum(owner, 0)], (EYE_LEFT, EYE_RIGHT))
                                      & (owner >= 0))
            ihit, _, ibary = cast_rays_screened(origins[_IRIS:], dirs[_IRIS:], uv[_IRIS:],
                                                tris[eye_tris], uvs[eye_tris])
            ihit = np.where(ihit >= 0, eye_tris[np.maximum(ihit, 0)], -1)
            hit, bary = np.concatenate((hit, ihit)), np.concatenate((bary, ibary))
            # A face-mesh point whose ray meets an eyeball: the nearest point of the lids.
            on_eye = np.flatnonzero((hit[:_IRIS] >= 0) & (owner[np.maximum(hit[:_IRIS], 0)] >= 0)
                                    & np.isin(part[owner[np.maximum(hit[:_IRIS], 0)]],
                                              (EYE_LEFT, EYE_RIGHT)))
            if len(on_eye):
                p3 = origins[on_eye] + t[on_eye, None] * dirs[on_eye]
                fi, bc = closest_on_faces(p3, verts, faces[head_faces])
                snapped.extend(on_eye.tolist())
            t_cast += time.perf_counter() - t2
            for i in range(NUM_LANDMARKS):
                if hit[i] < 0:
                    miss[i] += 1
                    continue
                f = owner[hit[i]]
                if f < 0:
                    occluded[i] += 1
                    continue
                b3 = bary[i]
                if i < _IRIS and part[f] in (EYE_LEFT, EYE_RIGHT):
                    j = int(np.flatnonzero(on_eye == i)[0])
                    f, b3 = head_faces[fi[j]], bc[j]
                obs_point[i].append(b3 @ fm_mean[faces[f]])
                obs_part[i].append(int(part[f]))
            samples_meta.append({"spec_seed": spec.seed, "camera": sample.camera.kind,
                                 "box_px": float(face.box[3] - face.box[1])})
            if (k + 1) % 10 == 0:
                log.info("landmarks: %d / %d renders, %d with a face", k + 1, len(specs),
                         detected)
    # Consensus per landmark.
    group_of_part = {SKIN: 0, EYE_CAVITY: 0, MOUTH_CAVITY: 0, EYE_LEFT: 1, EYE_RIGHT: 2}
    lm_face = np.zeros(NUM_LANDMARKS, np.int64)
    lm_bary = np.full((NUM_LANDMARKS, 3), 1.0 / 3.0)
    found_any = np.zeros(NUM_LANDMARKS, bool)
    views_seen = np.array([len(p) for p in obs_point], np.int64)
    spread = np.full(NUM_LANDMARKS, np.nan)
    spread90 = np.full(NUM_LANDMARKS, np.nan)
    fverts = fm_mean[:len(topo["anny_vertex"])]
    for i in range(NUM_LANDMARKS):
        if not obs_point[i]:
            continue
        pts = np.asarray(obs_point[i])
        groups = np.array([group_of_part[p] for p in obs_part[i]])
        g = 0 if i < _IRIS else int(np.bincount(groups, minlength=3)[1:].argmax()) + 1
        sel = groups == g
        if not sel.any():
            continue
        m = geometric_median(pts[sel])
        allowed = np.flatnonzero(np.array([group_of_part[p] for p in part]) == g)
        fi, bc = closest_on_faces(m[None], fverts, faces[allowed])
        lm_face[i], lm_bary[i] = allowed[fi[0]], bc[0]
        found_any[i] = True
        consensus = bc[0] @ fverts[faces[lm_face[i]]]
        d = np.linalg.norm(pts - consensus, axis=1) * 1000.0
        spread[i], spread90[i] = float(np.median(d)), float(np.percentile(d, 90))
    valid = found_any & (views_seen >= max(3, int(np.ceil(min_fraction * max(detected, 1)))))
    return {"face": lm_face, "bary": lm_bary.astype(np.float32), "valid": valid,
            "views": views_seen, "spread": spread, "spread90": spread90,
            "renders": len(specs), "detected": detected, "reasons": reasons,
            "missed": miss, "occluded": occluded, "samples": samples_meta,
            "snapped_to_lids": len(snapped),
            "seconds": {"render": t_render, "detect": t_detect, "cast": t_cast}}


# ----------------------------------------------------------------------------------------------
# Main


def _sha256(path: Path) -> str | None:
    return sha256_file(path) if path.is_file() else None


def build(args) -> dict:
    import anny

    torch.set_num_threads(args.threads)
    times = {}
    t0 = time.perf_counter()
    model, body = load_anny()
    topo = head_topology(model, body)
    heads = AnnyHeads(model, topo)
    nv = len(topo["anny_vertex"])
    times["load"] = time.perf_counter() - t0
    log.info("anny loaded (%.1f s): %d head + %d eye vertices, %d faces", times["load"],
             topo["num_head"], nv - topo["num_head"], len(topo["faces"]))

    t0 = time.perf_counter()
    local_labels, local_move = head_local_changes(heads, topo["num_head"])
    times["local_changes"] = time.perf_counter() - t0
    log.info("%d of %d local changes move the head", len(local_labels), len(heads.local))

    t0 = time.perf_counter()
    rng = np.random.default_rng([args.seed, 0x1D])
    phen, local = sample_identities(rng, args.heads + args.test_heads, heads, local_labels)
    pts = heads.points(phen, local)
    train, test = pts[:args.heads], pts[args.heads:]
    times["identities"] = time.perf_counter() - t0
    log.info("%d identities sampled (%.1f s)", len(pts), times["identities"])

    t0 = time.perf_counter()
    shape = train.shape[1:]
    mean, directions, std, all_std = pca(train.reshape(len(train), -1), args.components)
    mean = mean.reshape(shape)
    identity_basis = (directions * std[:, None]).reshape((-1,) + shape)
    times["pca"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    ne = len(heads.actions)
    nphen, nlocal = heads.neutral(ne + 1)
    expr = heads.points(nphen, nlocal, np.concatenate((np.zeros((1, ne)), np.eye(ne))))
    expression_basis = expr[1:] - expr[:1]
    # Identity-independence of the offsets (a few random identities).
    rp, rl = phen[:4], local[:4]
    act = sample_expressions(np.random.default_rng([args.seed, 0xE]), 4, ne)
    with_e = heads.points(rp, rl, act)
    without = heads.points(rp, rl)
    lin = without + np.einsum("be,epc->bpc", act, expression_basis)
    expression_dependence_mm = float(np.linalg.norm(with_e - lin, axis=-1).max() * 1000)
    times["expression"] = time.perf_counter() - t0

    jaw_w = skin_weights(model, topo["anny_vertex"], "jaw")
    eye_w = np.stack([skin_weights(model, topo["anny_vertex"], b) for b in ("eye.L", "eye.R")])
    default_eye_w = np.stack([skin_weights(body.anny, topo["anny_vertex"], b)
                              for b in ("eye.L", "eye.R")])

    fm = FaceModel(
        mean=mean.astype(np.float32), identity_basis=identity_basis.astype(np.float32),
        identity_std=std.astype(np.float32), expression_basis=expression_basis.astype(np.float32),
        expression_labels=tuple(heads.actions), faces=topo["faces"], face_part=topo["face_part"],
        anny_vertex=topo["anny_vertex"], body_vertex=topo["region"], body_face=topo["body_face"],
        jaw_weights=jaw_w.astype(np.float32), eye_weights=eye_w.astype(np.float32),
        landmark_face=np.zeros(NUM_LANDMARKS, np.int64),
        landmark_bary=np.full((NUM_LANDMARKS, 3), 1 / 3, np.float32),
        landmark_valid=np.zeros(NUM_LANDMARKS, bool),
        landmark_views=np.zeros(NUM_LANDMARKS, np.int64),
        landmark_spread_mm=np.zeros(NUM_LANDMARKS, np.float32), provenance={})

    # Linearisation error against Anny.
    t0 = time.perf_counter()
    report = {"expression_identity_dependence_max_mm": expression_dependence_mm}
    test_phen, test_local = phen[args.heads:], local[args.heads:]
    nt = len(test)
    face_mask = np.zeros(nv, bool)
    face_mask[np.unique(topo["faces"][topo["face_part"] == SKIN])] = True
    front = face_mask & (mean[:nv, 2] > 0.02)  # the face (in front of the head joint)
    coef = fm.fit_identity(test[:, :nv])
    for k in sorted({8, 16, 32, 64, 96, 128, args.components} & set(range(1, args.components + 1))):
        pred = fm.points(identity=fm.fit_identity(test[:, :nv], components=k))[:, :nv]
        report[f"identity_{k}_head"] = error_stats(pred, test[:, :nv])
        report[f"identity_{k}_face"] = error_stats(pred, test[:, :nv], front)
    erng = np.random.default_rng([args.seed, 0x7E57])
    acts = sample_expressions(erng, nt, ne)
    jaw_anny = np.stack((erng.uniform(-0.05, 0.35, nt), erng.uniform(-0.05, 0.05, nt),
                         erng.uniform(-0.1, 0.1, nt)), axis=1)
    eyes_anny = np.stack((erng.uniform(-0.3, 0.3, (nt, 2)), np.zeros((nt, 2)),
                          erng.uniform(-0.4, 0.4, (nt, 2))), axis=2)
    truth = heads.points(test_phen, test_local, acts, anny_pose(model, jaw_anny, eyes_anny))
    pred = fm.points(identity=coef, expression=acts, jaw=jaw_anny @ ANNY_TO_WORLD.T,
                     eyes=eyes_anny @ ANNY_TO_WORLD.T)
    report["full_head"] = error_stats(pred[:, :nv], truth[:, :nv])
    report["full_face"] = error_stats(pred[:, :nv], truth[:, :nv], front)
    # The same with the true identity (isolates expression, jaw and eyes).
    report["expression_jaw_eyes_given_true_identity_head"] = error_stats(
        _points_with_identity(fm, test, acts, jaw_anny @ ANNY_TO_WORLD.T,
                              eyes_anny @ ANNY_TO_WORLD.T)[:, :nv], truth[:, :nv])
    # synth_head's identities (the regressor's training distribution).
    try:
        from avatar.synth.heads import sample_head
    except ImportError as exc:  # synth_head is optional for the model itself
        log.warning("avatar.synth.heads not importable (%s): its identities are not measured", exc)
    else:
        sp, sl = [], []
        for s in range(args.synth_heads):
            spec = sample_head(args.seed * 1000 + s)
            sp.append(spec.phenotypes)
            row = np.zeros(len(heads.local))
            for label, value in spec.local_changes:
                row[heads.local.index(label)] = value
            sl.append(row)
        st = heads.points(np.asarray(sp), np.asarray(sl))
        pred = fm.points(identity=fm.fit_identity(st[:, :nv]))[:, :nv]
        report["synth_head_identity_head"] = error_stats(pred, st[:, :nv])
        report["synth_head_identity_face"] = error_stats(pred, st[:, :nv], front)
    # The frame and indexing against the project's body model (default rig, 6 phenotypes, its
    # identity pose): its head-bone-only vertices, mapped into the head frame, are reproduced.
    with torch.no_grad():
        bo = body(torch.full((1, 6), 0.5), body.identity_pose())
    m = head_to_world(bo.bone_transforms.double().numpy(), bo.rest_bone_transforms.double()
                      .numpy(), body.bone("head"))[0]
    bv = (bo.vertices[0].double().numpy()[topo["region"]] - m[:3, 3]) @ m[:3, :3]
    head_only = np.zeros(nv, bool)
    hw = (body.skin_weights * (body.skin_indices == body.bone("head")))[topo["region"]].sum(1)
    head_only[:topo["num_head"]] = hw > 0.999
    padded = np.concatenate((bv, mean[topo["num_head"]:nv]))[None]
    pred = fm.points(identity=fm.fit_identity(padded, mask=head_only))[0, :topo["num_head"]]
    report["body_model_head_only_vertices"] = int(head_only.sum())
    report["body_model_neutral_head_max_mm"] = float(
        np.linalg.norm(pred - bv, axis=1)[head_only[:topo["num_head"]]].max() * 1000)
    angle = np.degrees(np.arccos(np.clip((np.trace(m[:3, :3]) - 1) / 2, -1, 1)))
    report["body_model_identity_pose_head_rotation_deg"] = float(angle)
    report["eye_weights_vs_default_rig_max"] = float(np.abs(eye_w - default_eye_w).max())
    times["verify"] = time.perf_counter() - t0

    # Landmarks.
    t0 = time.perf_counter()
    lm = correspondence(fm.mean.astype(np.float64), topo, args.render_seed, args.render_identities,
                        args.views, args.seed, args.size, args.min_fraction)
    times["landmarks"] = time.perf_counter() - t0
    times["total"] = sum(times.values())

    import mediapipe

    spread = lm["spread"]
    valid = lm["valid"]
    provenance = {
        "format_version": FORMAT_VERSION, "anny_version": anny.__version__,
        "mediapipe_version": mediapipe.__version__, "torch_version": torch.__version__,
        "git_revision": git_revision(REPO),
        "script_sha256": _sha256(Path(__file__)),
        "synth_head_sha256": _sha256(REPO / "avatar" / "synth_head.py"),
        "anny_model": "Anny(rig='makehuman', local_changes='all', facial_actions='all', "
                      "phenotypes='all'), float64, rest pose",
        "seed": args.seed, "heads": args.heads, "test_heads": args.test_heads,
        "components": args.components, "render_seed_first": args.render_seed,
        "render_identities": args.render_identities, "views": args.views, "size": args.size,
        "min_fraction": args.min_fraction, "synth_heads": args.synth_heads,
        "phenotype_labels": heads.phen, "local_change_labels": local_labels,
        "local_change_max_move_mm": {k: round(v * 1000, 3) for k, v in local_move.items()
                                     if k in local_labels},
        "num_expression": ne,
        "num_vertices": nv, "num_head_vertices": topo["num_head"], "num_faces":
            len(topo["faces"]), "variance_kept": float((std ** 2).sum() / (all_std ** 2).sum()),
        "std_spectrum_mm": [float(x * 1000) for x in all_std[:200]],
        "linearisation": report,
        "landmarks": {
            "renders": lm["renders"], "detected": lm["detected"], "reasons": lm["reasons"],
            "valid": int(valid.sum()), "seen_any": int((lm["views"] > 0).sum()),
            "spread_median_mm_over_valid": float(np.nanmedian(spread[valid])),
            "spread_p90_mm_over_valid": float(np.nanpercentile(spread[valid], 90)),
            "spread90_median_mm_over_valid": float(np.nanmedian(lm["spread90"][valid])),
            "missed_total": int(lm["missed"].sum()), "occluded_total": int(lm["occluded"].sum()),
            "snapped_to_lids": lm["snapped_to_lids"],
            "named": {n: {"index": i, "views": int(lm["views"][i]),
                          "spread_mm": float(spread[i])} for n, i in MEDIAPIPE_LANDMARKS.items()},
            "seconds": lm["seconds"], "samples": lm["samples"],
        },
        "seconds": times,
    }
    arrays = {
        "mean": fm.mean, "identity_basis": fm.identity_basis, "identity_std": fm.identity_std,
        "expression_basis": fm.expression_basis,
        "expression_labels": np.array(heads.actions), "faces": topo["faces"].astype(np.int32),
        "face_part": topo["face_part"], "anny_vertex": topo["anny_vertex"].astype(np.int32),
        "body_vertex": topo["region"].astype(np.int32),
        "body_face": topo["body_face"].astype(np.int32), "jaw_weights": fm.jaw_weights,
        "eye_weights": fm.eye_weights, "landmark_face": lm["face"].astype(np.int32),
        "landmark_bary": lm["bary"], "landmark_valid": valid,
        "landmark_views": lm["views"].astype(np.int32),
        "landmark_spread_mm": np.nan_to_num(spread, nan=-1.0).astype(np.float32),
        "format_version": np.array(FORMAT_VERSION),
        "provenance": np.array(json.dumps(provenance)),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, out)
    return provenance


def _points_with_identity(fm: FaceModel, identity_points: np.ndarray, expression, jaw, eyes):
    """The face model's evaluation with the true identity's points instead of mean + basis."""
    # points = identity_points + expression offsets, then the rotations (as FaceModel does).
    base = identity_points + np.einsum("be,epc->bpc", expression, fm.expression_basis)
    out = []
    for b in range(len(base)):
        single = dataclasses.replace(fm, mean=base[b].astype(np.float32))
        out.append(single.points(jaw=jaw[b:b + 1], eyes=eyes[b:b + 1])[0])
    return np.stack(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(MODEL_PATH))
    p.add_argument("--heads", type=int, default=3000, help="identities for the PCA")
    p.add_argument("--test-heads", type=int, default=300, help="held-out identities")
    p.add_argument("--synth-heads", type=int, default=200,
                   help="synth_head identities to measure the basis on")
    p.add_argument("--components", type=int, default=96, help="identity components kept")
    p.add_argument("--render-identities", type=int, default=40)
    p.add_argument("--views", type=int, default=3, help="renders per identity")
    p.add_argument("--render-seed", type=int, default=500_000,
                   help="first synth_head seed of the rendered identities")
    p.add_argument("--size", type=int, default=256, help="render side, pixels")
    p.add_argument("--min-fraction", type=float, default=0.5,
                   help="a landmark is valid when seen in this fraction of the detected renders")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="a small smoke build")
    args = p.parse_args(argv)
    if args.quick:
        args.heads, args.test_heads, args.synth_heads = 300, 20, 20
        args.components = min(args.components, 32)
        args.render_identities, args.views = 3, 2
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    start = time.perf_counter()
    prov = build(args)
    lin = prov["linearisation"]
    lm = prov["landmarks"]
    k = args.components
    print(f"wrote {args.out} in {time.perf_counter() - start:.0f} s")
    print(f"vertices {prov['num_vertices']} (head {prov['num_head_vertices']}), faces "
          f"{prov['num_faces']}; identity {k} components ({100 * prov['variance_kept']:.2f}% of "
          f"the variance), expression {prov['num_expression']} facial actions, "
          f"{len(prov['local_change_labels'])} local changes sampled")
    for key, stats in lin.items():
        if isinstance(stats, dict):
            print(f"  {key:48s} mean {stats['mean_mm']:.3f}  median {stats['median_mm']:.3f}  "
                  f"p99 {stats['p99_mm']:.3f}  max {stats['max_mm']:.3f} mm")
        else:
            print(f"  {key:48s} {stats:.6f}")
    print(f"landmarks: {lm['detected']}/{lm['renders']} renders with a face; {lm['valid']} valid "
          f"of 478 ({lm['seen_any']} seen at all); spread median {lm['spread_median_mm_over_valid']:.2f}"
          f" mm, p90 {lm['spread_p90_mm_over_valid']:.2f} mm")
    for name, d in lm["named"].items():
        print(f"  {name:20s} #{d['index']:3d}  views {d['views']:3d}  spread {d['spread_mm']:.2f} mm")
    print("seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in prov["seconds"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())

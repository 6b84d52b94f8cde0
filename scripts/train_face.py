"""Train the face regressor (models/face.py) on synthetic heads, export it, register it.

Three steps, each reproducible from its seeds:

    # 1. training crops and targets: avatar.synth.heads heads, rendered, cropped as at run time
    python scripts/train_face.py prepare --out data/face_train --heads 1600 --seed 200000
    python scripts/train_face.py prepare --out data/face_val --heads 50 --seed 300000 --crops 1
    # 2. training (time-boxed; one torch thread); --degrade 0.4: that share of the crops
    #    gets hands, phones, glasses, harsh light, low resolution or strong JPEG
    #    (avatar.synth.degrade), drawn from the training seed
    python scripts/train_face.py train --data data/face_train --val data/face_val \
        --minutes 30 --out runs/face
    # 3. ONNX export + registry entry (models/weights/, models/registry.json)
    python scripts/train_face.py export --run runs/face --name face_regressor

Targets (per head, :class:`avatar.face.params.FaceParams` in the crop's pixels):

* identity: :meth:`FaceModel.fit_identity` of the true head surface brought into the head
  frame (the skin vertices that only the head bone moves, the true expression removed);
* expression: the spec's facial actions; jaw: zero (the default rig has none);
* eyes: the eye bones' rotations relative to the head bone, head-frame axes;
* rotation: head frame -> view frame of the render camera; scale and translation: the
  orthographic camera's exactly, the perspective camera's as a least-squares weak-perspective
  fit over the face's vertices (the residual is stored per sample);
* light: least-squares SH fit of the linearised image over the head's skin pixels given the
  true normals (view frame) and albedo; albedo: the mean true skin albedo (linear RGB).

The crop is :func:`avatar.face.params.crop_window` of the target's 478 projected landmarks with
random jitter of the centre (+-6 % of the side) and the side (+-12 %), so it covers what
MediaPipe's landmarks give at run time.

Head seeds: training 200000+, validation 300000+; the face evaluation
(scripts/evaluate_faces.py) uses 900000+: keep the training ranges below it.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

RENDER_SIZE = 320  # render side, pixels: the 224 crop is ~0.7 of it
RENDER_CROP = 2.7  # render side in face sizes (avatar.synth.heads's): room for the jitter
CENTRE_JITTER = 0.06  # of the crop side
SIDE_JITTER = 0.12
IDENTITY_COMPONENTS = 32


# ----------------------------------------------------------------------------------------------
# Targets


class Labeller:
    """Head-frame targets of synthetic heads (holds the models and the fixed index sets)."""

    def __init__(self) -> None:
        import torch

        from avatar.face.model import load_face_model
        from avatar.synth.heads import load_head_model

        self.torch = torch
        self.fm = load_face_model()
        self.model = load_head_model()
        body = self.model.body
        self.fit_mask = _fit_mask()
        self.bones = [body.bone(b) for b in ("head", "eye.L", "eye.R")]

    def head_frame(self, spec):
        """(head -> world (4, 4), eye rotation vectors (2, 3) head-frame axes) of a spec."""
        from scipy.spatial.transform import Rotation

        from avatar.face.model import head_to_world
        from avatar.geometry.frames import ANNY_TO_WORLD, anny_to_world_transforms

        torch = self.torch
        m = self.model
        phen = torch.tensor([spec.phenotypes], dtype=torch.float32).expand(2, -1)
        local = torch.zeros(2, len(m.local_change_labels))
        for label, value in spec.local_changes:
            local[:, m.local_change_labels.index(label)] = float(value)
        actions = torch.zeros(2, len(m.facial_action_labels))
        # The pose, and the same pose with the eyes at rest: the eyeballs' rotation between the
        # two (rigid fit of their vertices) is the gaze. (The eye bones' own rotations differ
        # from what the eyeball meshes do by degrees: the meshes are the truth.)
        still = tuple((b, (0.0, 0.0, 0.0)) if b in ("eye.L", "eye.R") else (b, rv)
                      for b, rv in spec.pose)
        pose = torch.cat((m.body.pose_from_rotvecs(spec.pose), m.body.pose_from_rotvecs(still)))
        with torch.no_grad():
            out = m.anny(pose_parameters=pose, phenotype_kwargs=phen,
                          local_changes_kwargs=local, facial_actions=actions)
        posed = anny_to_world_transforms(out["bone_poses"][:1].double().numpy())
        rest = anny_to_world_transforms(out["rest_bone_poses"][:1].double().numpy())
        hw = head_to_world(posed, rest, self.bones[0])[0]
        verts = out["vertices"].double().numpy() @ ANNY_TO_WORLD.T
        eyes = []
        for i in range(2):
            idx = m.eye_index[i].numpy()
            moved, still_v = ((verts[k, idx] - hw[:3, 3]) @ hw[:3, :3] for k in (0, 1))
            a, b = still_v - still_v.mean(axis=0), moved - moved.mean(axis=0)
            u, _, vt = np.linalg.svd(b.T @ a)
            r = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
            eyes.append(Rotation.from_matrix(r).as_rotvec())
        return hw, np.asarray(eyes, np.float32)

    def targets(self, spec, head, sample) -> dict:
        """Photo-pixel :class:`FaceParams` fields of a rendered head, and checks."""
        from avatar.face.params import FaceParams, sh_basis

        fm = self.fm
        nh = fm.num_head_vertices
        hw, eyes = self.head_frame(spec)
        r_hw, t_hw = hw[:3, :3], hw[:3, 3]
        surface_world = head.body_vertices[fm.body_vertex].astype(np.float64)
        surface_head = (surface_world - t_hw) @ r_hw
        expression = fm.expression_vector(dict(spec.facial_actions))
        padded = np.concatenate((surface_head, fm.mean[nh:fm.num_vertices]))[None]
        identity = fm.fit_identity(padded.astype(np.float32), expression[None],
                                   components=IDENTITY_COMPONENTS, mask=self.fit_mask)[0]
        cam = sample.camera
        r_v = cam.view[:3, :3]
        rotation = r_v.T @ r_hw
        front = self.fit_mask[:nh]
        uv_true = cam.project(surface_world[front])
        q = surface_head[front] @ rotation.T
        # Weak perspective u = s qx + tu, v = -s qy + tv: least squares over (s, tu, tv).
        a = np.zeros((2 * len(q), 3))
        a[0::2, 0], a[0::2, 1] = q[:, 0], 1.0
        a[1::2, 0], a[1::2, 2] = -q[:, 1], 1.0
        (s, tu, tv), *_ = np.linalg.lstsq(a, uv_true.reshape(-1), rcond=None)
        zeros = np.zeros(3, np.float32)
        params = FaceParams(identity=identity[:IDENTITY_COMPONENTS].astype(np.float32),
                            expression=expression, jaw=zeros, eyes=eyes,
                            rotation=rotation.astype(np.float32), scale=float(s),
                            translation=np.array([tu, tv], np.float32),
                            light=np.zeros((9, 3), np.float32), albedo=zeros)
        residual = np.linalg.norm(params.project(surface_head[front]) - uv_true, axis=1)
        # Model fit: the fitted identity's surface vs the true one (head frame, fit vertices).
        full_id = np.zeros((1, fm.num_identity), np.float32)
        full_id[0, :IDENTITY_COMPONENTS] = params.identity
        model_v = fm.vertices(full_id, expression[None], None, eyes[None])[0]
        fit_mm = np.linalg.norm(model_v[:nh][front] - surface_head[front], axis=1) * 1000
        # Light and albedo over the head's skin pixels (albedo near the skin colour).
        alb = sample.albedo.astype(np.float64)
        skin = sample.head_mask & (np.abs(alb - np.asarray(spec.skin, float)).sum(axis=2) < 30)
        light = np.zeros((9, 3))
        albedo_lin = np.full(3, 0.5)
        if skin.sum() > 50:
            n_world = sample.normal[skin].astype(np.float64) / 255.0 * 2.0 - 1.0
            n_view = n_world @ r_v
            n_view /= np.maximum(np.linalg.norm(n_view, axis=1, keepdims=True), 1e-9)
            basis = sh_basis(n_view)
            a_lin = (alb[skin] / 255.0) ** 2.2
            img = (sample.rgb[skin].astype(np.float64) / 255.0) ** 2.2
            for ch in range(3):
                light[:, ch], *_ = np.linalg.lstsq(basis * a_lin[:, ch:ch + 1], img[:, ch],
                                                   rcond=None)
            albedo_lin = a_lin.mean(axis=0)
        from dataclasses import replace

        params = replace(params, light=light.astype(np.float32),
                         albedo=np.clip(albedo_lin, 0, 1).astype(np.float32))
        lm_head = fm.landmarks(model_v)
        return {"params": params, "landmarks_photo": params.project(lm_head),
                "residual_px": float(residual.mean()), "residual_rel": float(
                    residual.mean() / (s * 0.15)), "fit_mm": float(fit_mm.mean()),
                "skin_pixels": int(skin.sum())}


# ----------------------------------------------------------------------------------------------
# prepare


def _crop_samples(rgb: np.ndarray, target: dict, rng, crops: int, jitter: bool):
    """``crops`` jittered face crops of a render and the targets in each crop's pixels."""
    from avatar.face.params import crop_window, face_crop

    centre, side = crop_window(target["landmarks_photo"])
    out = []
    for _ in range(crops):
        c, sd = centre, side
        if jitter:
            c = centre + rng.uniform(-CENTRE_JITTER, CENTRE_JITTER, 2) * side
            sd = side * (1.0 + rng.uniform(-SIDE_JITTER, SIDE_JITTER))
        crop = face_crop(rgb, c, sd)
        out.append((crop, crop.from_photo(target["params"])))
    return out


def prepare(args) -> int:
    import torch

    from avatar.synth.heads import head_mesh, render_head, sample_head

    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lab = Labeller()
    rng = np.random.default_rng([args.seed, 0xC0])
    rows: dict[str, list] = {k: [] for k in (
        "image", "identity", "expression", "eyes", "rotation", "scale", "translation", "light",
        "albedo", "seed", "residual_px", "fit_mm", "camera")}
    start = time.perf_counter()
    shard = 0
    stats = []
    first = args.seed

    def flush():
        nonlocal shard
        if not rows["image"]:
            return
        np.savez(out / f"shard_{shard:03d}.npz", **{k: np.stack(v) for k, v in rows.items()})
        shard += 1
        for v in rows.values():
            v.clear()

    deadline = start + args.minutes * 60 if args.minutes else math.inf
    done = 0
    for k in range(args.heads):
        if time.perf_counter() > deadline:
            break
        seed = first + k
        spec = sample_head(seed)
        head = head_mesh(spec, lab.model, levels=args.levels)
        sample = render_head(head, seed, size=RENDER_SIZE, crop=RENDER_CROP)
        target = lab.targets(spec, head, sample)
        stats.append({"seed": seed, "camera": sample.camera.kind,
                      "residual_px": target["residual_px"], "residual_rel": target["residual_rel"],
                      "fit_mm": target["fit_mm"], "skin_pixels": target["skin_pixels"]})
        for crop, p in _crop_samples(sample.rgb, target, rng, args.crops, not args.no_jitter):
            rows["image"].append(crop.image)
            rows["identity"].append(p.identity)
            rows["expression"].append(p.expression)
            rows["eyes"].append(p.eyes)
            rows["rotation"].append(p.rotation)
            rows["scale"].append(np.float32(p.scale))
            rows["translation"].append(p.translation)
            rows["light"].append(p.light)
            rows["albedo"].append(p.albedo)
            rows["seed"].append(seed)
            rows["residual_px"].append(np.float32(target["residual_px"] * crop.scale))
            rows["fit_mm"].append(np.float32(target["fit_mm"]))
            rows["camera"].append(sample.camera.kind == "persp")
        done += 1
        if len(rows["image"]) >= args.shard:
            flush()
        if done % 20 == 0:
            el = time.perf_counter() - start
            print(f"{done} heads, {el:.0f} s ({el / done:.2f} s/head)", flush=True)
    flush()
    wall = time.perf_counter() - start
    res = np.array([s["residual_px"] for s in stats])
    rel = np.array([s["residual_rel"] for s in stats])
    persp = np.array([s["camera"] == "persp" for s in stats])
    meta = {"folder": str(args.out), "heads": done, "seed": first, "crops": args.crops,
            "samples": done * args.crops, "jitter": not args.no_jitter,
            "render_size": RENDER_SIZE, "render_crop": RENDER_CROP, "levels": args.levels,
            "identity_components": IDENTITY_COMPONENTS, "wall_s": wall, "workers": 1,
            "weak_perspective_residual_px_photo": {
                "ortho_mean": float(res[~persp].mean()) if (~persp).any() else None,
                "persp_mean": float(res[persp].mean()) if persp.any() else None,
                "persp_max": float(res[persp].max()) if persp.any() else None},
            "weak_perspective_residual_of_face_size": {
                "persp_mean": float(rel[persp].mean()) if persp.any() else None},
            "identity_fit_mm_mean": float(np.mean([s["fit_mm"] for s in stats])),
            "per_head": stats}
    (out / "meta.json").write_text(json.dumps(meta, indent=2))
    print(json.dumps({k: v for k, v in meta.items() if k != "per_head"}, indent=2))
    return 0


# ----------------------------------------------------------------------------------------------
# train


FIELDS = ("identity", "expression", "eyes", "rotation", "scale", "translation", "light", "albedo")


def load_samples(folders: str) -> dict:
    """Concatenated shards of comma-separated folders: field -> array (N, ...)."""
    parts: dict[str, list] = {}
    for folder in folders.split(","):
        for shard in sorted(Path(folder).glob("shard_*.npz")):
            with np.load(shard) as d:
                for k in d.files:
                    parts.setdefault(k, []).append(d[k])
    if not parts:
        raise SystemExit(f"no shard_*.npz in {folders}: run `prepare` first")
    return {k: np.concatenate(v) for k, v in parts.items()}


def _data_meta(folders: str) -> list:
    out = []
    for folder in folders.split(","):
        meta = json.loads((Path(folder) / "meta.json").read_text())
        meta.pop("per_head", None)
        out.append(meta)
    return out


class Geometry:
    """The face model's differentiable geometry for the losses and the metrics (torch)."""

    def __init__(self, vertices: int = 1500, seed: int = 0) -> None:
        import torch

        lab_mask = _fit_mask()
        from avatar.face.model import load_face_model

        self.fm = load_face_model()
        rng = np.random.default_rng(seed)
        idx = np.flatnonzero(lab_mask)
        self.front = torch.from_numpy(np.sort(rng.choice(idx, min(vertices, len(idx)),
                                                         replace=False)))
        self.all_front = torch.from_numpy(idx)

    def points(self, identity, expression, eyes):
        """(B, V, 3) head-frame vertices of (B, Ki<=K) identity, (B, 52), (B, 2, 3)."""
        import torch

        full = torch.zeros(identity.shape[0], self.fm.num_identity, dtype=identity.dtype)
        full[:, :identity.shape[1]] = identity
        return self.fm.vertices(full, expression, None, eyes)

    def evaluate(self, p: dict, vertex_index=None):
        """View-frame vertices (B, n, 3) metres and crop-pixel landmarks (B, 478, 2)."""
        import torch

        v = self.points(p["identity"], p["expression"], p["eyes"])
        lm = self.fm.landmarks(v)
        rot = p["rotation"]
        idx = self.front if vertex_index is None else vertex_index
        view = torch.einsum("bij,bvj->bvi", rot, v[:, idx])
        q = torch.einsum("bij,bvj->bvi", rot, lm)
        uv = torch.stack((p["scale"][:, None] * q[..., 0] + p["translation"][:, None, :1][..., 0],
                          -p["scale"][:, None] * q[..., 1] + p["translation"][:, None, 1:][..., 0]),
                         dim=-1)
        return view, uv


def _fit_mask() -> np.ndarray:
    """(V,) bool: the face model's skin vertices that only the head bone moves (as Labeller)."""
    from avatar.body.model import load_body_model
    from avatar.face.model import SKIN, load_face_model

    fm = load_face_model()
    body = load_body_model()
    nh = fm.num_head_vertices
    weights = np.asarray(body.skin_weights)
    indices = np.asarray(body.skin_indices)
    head_w = (weights * (indices == body.bone("head")))[fm.body_vertex].sum(axis=1)
    skin_v = np.zeros(fm.num_vertices, bool)
    skin_v[np.unique(fm.faces[fm.face_part == SKIN])] = True
    mask = np.zeros(fm.num_vertices, bool)
    mask[:nh] = (head_w > 0.999) & skin_v[:nh]
    return mask


def to_tensors(data: dict, idx, rng=None, degrade: float = 0.0) -> tuple:
    """(image (B, 3, S, S) float32 in [0, 1], targets: field -> tensor) of samples ``idx``;
    with ``degrade`` > 0, that share of the crops (drawn from ``rng``) gets what real photos
    have (:func:`avatar.synth.degrade.degrade`: hands, phones, glasses, harsh light, low
    resolution, strong JPEG)."""
    import torch

    crops = data["image"][idx]
    if degrade > 0:
        from avatar.synth.degrade import degrade as degraded

        crops = np.array(crops)
        for i in np.flatnonzero(rng.random(len(crops)) < degrade):
            crops[i] = degraded(crops[i], rng)[0]
    image = torch.from_numpy(crops).permute(0, 3, 1, 2).float() / 255.0
    target = {k: torch.from_numpy(np.asarray(data[k][idx], np.float32)) for k in FIELDS}
    return image, target


def losses(pred: dict, target: dict, geo: Geometry, size: int) -> dict:
    """Loss terms: vertices (cm, view frame, L1), landmarks (% of the crop, L1), parameters."""
    v_p, uv_p = geo.evaluate(pred)
    v_t, uv_t = geo.evaluate(target)
    k = pred["identity"].shape[1]
    return {
        "vertices": (v_p - v_t).abs().mean() * 100.0,
        "landmarks": (uv_p - uv_t).abs().mean() * 100.0 / size,
        "identity": 0.1 * (pred["identity"] - target["identity"][:, :k]).abs().mean(),
        "expression": 0.5 * (pred["expression"] - target["expression"]).abs().mean(),
        "eyes": 0.5 * (pred["eyes"] - target["eyes"]).abs().mean(),
        "light": 0.02 * (pred["light"] - target["light"]).abs().mean(),
        "albedo": 0.5 * (pred["albedo"] - target["albedo"]).abs().mean(),
    }


def mean_parameters(data: dict) -> dict:
    """Field -> the samples' mean (numpy), the "mean_params" baseline of :func:`evaluate`."""
    return {k: np.asarray(data[k], np.float32).mean(axis=0) for k in FIELDS}


def evaluate(net, data: dict, geo: Geometry, prior: dict | None = None, batch: int = 25) -> dict:
    """Validation figures: vertex error (mm, view frame, the face's skin vertices; raw and
    with the mean offset removed), shape error (mm, head frame: the pose left out, the mean
    offset removed), 2D landmark error (crop px), and the same for the mean head
    with the true pose and camera ("mean_head") and for the training-mean parameters
    ("mean_params": ``prior``, default the samples' own means)."""
    import torch

    n = len(data["image"])
    rows: dict[str, list] = {}
    mean_params = {k: torch.as_tensor(v) for k, v in (prior or mean_parameters(data)).items()}
    with torch.no_grad():
        for s in range(0, n, batch):
            idx = np.arange(s, min(n, s + batch))
            image, target = to_tensors(data, idx)
            pred = dict(zip(FIELDS, net(image)))
            b = len(idx)
            mean_head = dict(target)
            mean_head["identity"] = torch.zeros_like(target["identity"])
            mean_head["expression"] = torch.zeros_like(target["expression"])
            mean_head["eyes"] = torch.zeros_like(target["eyes"])
            const = {k: v.expand(b, *v.shape) for k, v in mean_params.items()}
            u, _, vt = torch.linalg.svd(const["rotation"])
            const["rotation"] = u @ vt
            v_t, uv_t = geo.evaluate(target, geo.all_front)
            h_t = geo.points(target["identity"], target["expression"], target["eyes"])
            h_t = h_t[:, geo.all_front]
            for name, p in (("net", pred), ("mean_head", mean_head), ("mean_params", const)):
                v_p, uv_p = geo.evaluate(p, geo.all_front)
                d = v_p - v_t
                # Shape alone: head-frame vertices (no pose), mean offset removed.
                h = geo.points(p["identity"], p["expression"], p["eyes"])[:, geo.all_front]
                dh = h - h_t
                rows.setdefault(f"{name}_shape_centred_mm", []).append(
                    (dh - dh.mean(dim=1, keepdim=True)).norm(dim=-1).mean(dim=1) * 1000)
                rows.setdefault(f"{name}_vertex_mm", []).append(
                    d.norm(dim=-1).mean(dim=1) * 1000)
                rows.setdefault(f"{name}_vertex_centred_mm", []).append(
                    (d - d.mean(dim=1, keepdim=True)).norm(dim=-1).mean(dim=1) * 1000)
                rows.setdefault(f"{name}_landmark_px", []).append(
                    (uv_p - uv_t).norm(dim=-1).mean(dim=1))
            rows.setdefault("net_expression_l1", []).append(
                (pred["expression"] - target["expression"]).abs().mean(dim=1))
            rot_err = torch.einsum("bij,bik->bjk", pred["rotation"], target["rotation"])
            cos = ((rot_err.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)
            rows.setdefault("net_rotation_deg", []).append(torch.rad2deg(torch.acos(cos)))
            rows.setdefault("net_scale_rel", []).append(
                (pred["scale"] / target["scale"] - 1).abs())
    out = {k: float(torch.cat(v).mean()) for k, v in rows.items()}
    out["heads"] = int(n)
    return out


def train(args) -> int:
    import torch

    from avatar.models.training import start_run
    from avatar.models.face import FaceRegressor, FaceRegressorConfig

    rng, out = start_run(args.seed, args.threads, args.out)
    data = load_samples(args.data)
    val = load_samples(args.val) if args.val else None
    config = FaceRegressorConfig(identity=args.identity)
    net = FaceRegressor(config)
    geo = Geometry()
    prior = mean_parameters(data)
    params = sum(p.numel() for p in net.parameters())
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    n = len(data["image"])
    print(f"{n} training samples ({len(np.unique(data['seed']))} heads), {params:,} parameters",
          flush=True)
    log = []
    start = time.perf_counter()
    budget = args.minutes * 60.0
    step = 0
    warmup = 200
    while True:
        elapsed = time.perf_counter() - start
        if elapsed > budget or (args.steps and step >= args.steps):
            break
        # The cosine runs over the step budget when one is given, else over the clock: a
        # step-bound run gives every head the same passes at the same rate on any machine.
        frac = min(1.0, step / args.steps) if args.steps else min(1.0, elapsed / budget)
        lr = args.lr * min(1.0, (step + 1) / warmup) * (0.02 + 0.98 * 0.5 * (1 + math.cos(
            math.pi * frac)))
        for group in opt.param_groups:
            group["lr"] = lr
        idx = rng.choice(n, args.batch, replace=False)
        image, target = to_tensors(data, idx, rng, args.degrade)
        # Photometric jitter: exposure, white balance, gamma (the light target is not changed
        # for it: a small, deliberate inconsistency against over-trusting the light).
        gain = torch.from_numpy(rng.uniform(0.8, 1.2, (args.batch, 1, 1, 1)) *
                                rng.uniform(0.92, 1.08, (args.batch, 3, 1, 1))).float()
        gamma = torch.from_numpy(rng.uniform(0.85, 1.15, (args.batch, 1, 1, 1))).float()
        image = (image.clamp_min(1e-4) ** gamma * gain).clamp_(0, 1)
        pred = dict(zip(FIELDS, net(image)))
        terms = losses(pred, target, geo, config.input_size)
        loss = sum(terms.values())
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
        opt.step()
        step += 1
        if step % 100 == 0:
            entry = {"step": step, "seconds": round(time.perf_counter() - start, 1),
                     "loss": float(loss.detach()), "lr": lr,
                     **{k: round(float(v.detach()), 4) for k, v in terms.items()}}
            if val is not None and step % args.val_every == 0:
                net.eval()
                entry["val"] = evaluate(net, val, geo, prior)
                net.train()
            log.append(entry)
            print(json.dumps(entry), flush=True)
            if step % 500 == 0:
                torch.save({"config": config.to_dict(), "state_dict": net.state_dict(),
                            "step": step}, out / "checkpoint.pt")
    net.eval()
    seconds = time.perf_counter() - start
    final = {"steps": step, "seconds": seconds,
             "train_subset": evaluate(net, {k: v[:50] for k, v in data.items()}, geo, prior)}
    if val is not None:
        final["val"] = evaluate(net, val, geo, prior)
    torch.save({"config": config.to_dict(), "state_dict": net.state_dict(), "step": step},
               out / "checkpoint.pt")
    meta = {"config": config.to_dict(), "parameters": params, "data": str(args.data),
            "data_meta": _data_meta(args.data), "val": str(args.val),
            "val_meta": _data_meta(args.val) if args.val else None, "seed": args.seed,
            "batch": args.batch, "lr": args.lr, "minutes": args.minutes, "steps": args.steps,
            "threads": args.threads, "identity": args.identity, "degrade": args.degrade,
            "final": final, "log": log}
    (out / "train.json").write_text(json.dumps(meta, indent=2))
    print(json.dumps(final, indent=2), flush=True)
    return 0


# ----------------------------------------------------------------------------------------------
# export


def onnx_latency_ms(path: Path, threads: int = 2, runs: int = 50) -> dict:
    """Median and mean milliseconds of one 224 crop through onnxruntime on ``threads``."""
    from avatar.registry import onnx_session

    sess = onnx_session(path, threads)
    x = np.random.default_rng(0).random((1, 3, 224, 224), dtype=np.float32)
    for _ in range(5):
        sess.run(None, {"image": x})
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        sess.run(None, {"image": x})
        times.append((time.perf_counter() - t) * 1000)
    return {"threads": threads, "median_ms": float(np.median(times)),
            "mean_ms": float(np.mean(times)), "runs": runs}


def export(args) -> int:
    import torch

    from avatar.system import sha256_file

    from avatar.models.face import FaceRegressor, FaceRegressorConfig, export_onnx

    run = Path(args.run)
    ckpt = torch.load(run / "checkpoint.pt", map_location="cpu")
    config = FaceRegressorConfig.from_dict(ckpt["config"])
    net = FaceRegressor(config)
    net.load_state_dict(ckpt["state_dict"])
    net.eval()
    weights = ROOT / "models" / "weights"
    weights.mkdir(parents=True, exist_ok=True)
    onnx_path = weights / f"{args.name}.onnx"
    export_onnx(net, onnx_path)
    pt = weights / f"{args.name}.pt"
    torch.save({"config": config.to_dict(), "state_dict": net.state_dict()}, pt)
    meta = json.loads((run / "train.json").read_text())
    if meta.get("val") not in (None, "None"):  # re-evaluated: the figures of this code
        geo = Geometry()
        prior = mean_parameters(load_samples(meta["data"]))
        meta["final"]["val"] = evaluate(net, load_samples(meta["val"]), geo, prior)
    latency = onnx_latency_ms(onnx_path, threads=2)
    reg_path = ROOT / "models" / "registry.json"
    registry = json.loads(reg_path.read_text()) if reg_path.exists() else {}
    registry[args.name] = {
        "kind": "face",
        "description": "DECA-style face regressor: 224 px face crop -> FaceParams (crop pixels)",
        "files": {role: {"file": f"weights/{p.name}", "sha256": sha256_file(p), "bytes": p.stat().st_size}
                  for role, p in (("onnx", onnx_path), ("torch", pt))},
        "config": config.to_dict(),
        "preprocessing": {"input": "avatar.face.params.face_crop of crop_window(478 MediaPipe "
                                   "landmarks), RGB float32 in [0, 1], (1, 3, 224, 224)",
                          "outputs": list(FIELDS)},
        "training": {k: meta[k] for k in ("parameters", "seed", "batch", "lr", "minutes",
                                          "threads", "data_meta", "val_meta")}
                    | {"degrade": meta.get("degrade", 0.0), "steps": meta["final"]["steps"],
                       "step_bound": bool(meta.get("steps")),
                       "seconds": meta["final"]["seconds"]},
        "metrics": {"val": meta["final"].get("val"),
                    "train_subset": meta["final"]["train_subset"],
                    "onnx_latency": latency},
        "command": "python scripts/train_face.py train " + " ".join(
            f"--{k} {meta[k]}" for k in ("data", "val", "minutes", "batch", "lr", "seed",
                                         "threads", "identity"))
        + f" --degrade {meta.get('degrade', 0.0)}"
        + (f" --steps {meta['steps']}" if meta.get("steps") else ""),
    }
    reg_path.write_text(json.dumps(registry, indent=2) + "\n")
    print(json.dumps(registry[args.name]["metrics"], indent=2))
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("prepare", help="render heads, cut crops, compute targets")
    p.add_argument("--out", required=True)
    p.add_argument("--heads", type=int, default=1600)
    p.add_argument("--seed", type=int, default=200000)
    p.add_argument("--crops", type=int, default=2, help="jittered crops per render")
    p.add_argument("--levels", type=int, default=0, help="head subdivision levels")
    p.add_argument("--shard", type=int, default=256, help="samples per npz shard")
    p.add_argument("--minutes", type=float, default=0.0, help="stop after this long (0: no limit)")
    p.add_argument("--no-jitter", action="store_true")
    t = sub.add_parser("train", help="train the regressor (time-boxed)")
    t.add_argument("--data", required=True, help="comma-separated prepare folders")
    t.add_argument("--val", default=None)
    t.add_argument("--out", required=True)
    t.add_argument("--minutes", type=float, default=30.0)
    t.add_argument("--steps", type=int, default=0,
                   help="stop after this many steps; the learning rate then decays over steps, "
                        "not minutes (0: time only)")
    t.add_argument("--batch", type=int, default=16)
    t.add_argument("--lr", type=float, default=2e-3)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=1)
    t.add_argument("--identity", type=int, default=IDENTITY_COMPONENTS)
    t.add_argument("--val-every", type=int, default=500)
    t.add_argument("--degrade", type=float, default=0.0,
                   help="share of training crops degraded as real photos are "
                        "(avatar.synth.degrade)")
    e = sub.add_parser("export", help="ONNX export and registry entry")
    e.add_argument("--run", required=True)
    e.add_argument("--name", default="face_regressor")
    args = parser.parse_args()
    return {"prepare": prepare, "train": train, "export": export}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())

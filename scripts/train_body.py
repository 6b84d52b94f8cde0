"""Train the body network (models/pifu.py) on synthetic people, export it, register it.

Three steps, each resumable and reproducible from its seed:

    # 1. training samples: renders of avatar.synth.people people, crops, labelled 3D points
    python scripts/train_body.py prepare --out data/body_train --subjects 170 --seed 0
    python scripts/train_body.py prepare --out data/body_train_perturbed --subjects 200 --seed 0 \
        --body perturbed
    python scripts/train_body.py prepare --out data/body_val --subjects 10 --seed 500000
    # 2. training (the full network, and the baseline without body features)
    python scripts/train_body.py train --data data/body_train,data/body_train_perturbed \
        --val data/body_val --variant full --minutes 35 --out runs/body_full
    # 3. ONNX export + registry entry (models/weights/, models/registry.json)
    python scripts/train_body.py export --run runs/body_full --name body_pifu

The fitted body that conditions the network is, in training as at run time, a real body fit
(to the render's true keypoints with detector-like noise, and its mask): the network learns the
clothing residual over the fit, and to trust the fit only as far as a fit deserves. The shipped
network also saw ``--body perturbed`` samples (the true body with coarse random errors, several
cm in 2D too), which teach it to fall back on the image where the body is off.

Subject seeds: training 0..N-1, validation 500000+, the evaluation set (scripts/make_dataset.py)
1000+: keep the training range below 1000 so the evaluation stays held out.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

POINTS_NEAR = 3000  # sigma 1 cm
POINTS_MID = 3000  # sigma 4 cm
POINTS_UNIFORM = 2000  # uniform in the extraction volume
RENDER_SIZE = 512


def mediapipe_keypoints(sample, rng, noise_px: float = 2.0):
    """(33, 2) pixels and (33,) visibility in MediaPipe's layout from a sample's true keypoints
    (with detector-like noise; keypoints outside the frame are invisible)."""
    from avatar.body.model import MEDIAPIPE_FOR_KEYPOINT

    kp = np.zeros((33, 2), np.float32)
    vis = np.zeros(33, np.float32)
    for i, label in enumerate(sample.keypoint_labels):
        j = MEDIAPIPE_FOR_KEYPOINT.get(label)
        if j is not None and sample.keypoints_in_frame[i]:
            kp[j] = sample.keypoints_2d[i] + rng.normal(0, noise_px, 2)
            vis[j] = 1.0
    return kp, vis


def perturbed_body(spec, model, rng) -> np.ndarray:
    """(V, 3) float32: the person's naked body with coarse fit-like errors (phenotypes, joint
    rotations; several cm, in 2D too): the ``--body perturbed`` conditioning."""
    import torch

    phen = np.clip(np.asarray(spec.phenotypes) + rng.normal(0, 0.06, 6), 0, 1)
    pose = {}
    for bone, rv in spec.pose:
        sigma = 0.03 if bone == "root" else 0.12
        pose[bone] = list(np.asarray(rv) + rng.normal(0, sigma, 3))
    pose_t = model.pose_from_rotvecs(pose)
    with torch.no_grad():
        out = model(torch.tensor(phen[None], dtype=torch.float32), pose_t)
    return out.vertices[0].numpy().astype(np.float32)


def _jitter_mask(mask: np.ndarray, rng) -> np.ndarray:
    """A segmentation-like mask: the true one, sometimes grown or shrunk by a pixel or two."""
    import cv2

    r = int(rng.integers(-2, 3)) if rng.random() < 0.6 else 0
    if r == 0:
        return mask
    k = np.ones((2 * abs(r) + 1,) * 2, np.uint8)
    op = cv2.dilate if r > 0 else cv2.erode
    return op(mask.astype(np.uint8), k) > 0


def make_sample(person, model, seed: int, angle: float, proxy=None) -> dict:
    """One training sample (a dict of arrays) of a person seen turned by ``angle`` degrees.

    The body that conditions the network is a real fit (``fitting.body``, balanced settings,
    no offsets) to the sample's keypoints (with detector-like noise) and mask, as at run time.
    The crop is shared; points are labelled in the true frame and read the fitted body in the
    fit's frame (depth origins at each body's depth centre: an orthographic photo fixes no
    depth). With ``proxy`` ((V, 3), the unturned body of :func:`perturbed_body`) that body
    conditions the network instead, in the true frame.
    """
    import igl

    from avatar.stages.bodynet import (BodyField, body_normal_image, body_point_features,
                                       make_normaliser, network_image)
    from avatar.config import FitConfig
    from avatar.fitting.body import fit_body
    from avatar.synth.people import occupancy_samples, render_sample, rotated_person

    rng = np.random.default_rng([seed, int(angle * 10) % 36000, 0xB0D1])
    turned, turn = rotated_person(person, angle)
    if proxy is not None:
        body_v = turn(proxy) + np.array([0, 0, rng.normal(0, 0.02)], np.float32)
    sample = render_sample(turned, seed, size=RENDER_SIZE, camera="ortho")
    mask = _jitter_mask(sample.mask, rng)
    fit_px = 0.0
    if proxy is None:
        kp, vis = mediapipe_keypoints(sample, rng)
        fit = fit_body(model, kp, vis, mask, FitConfig(iterations_offsets=0, seed=seed))
        body_v, fit_px = fit.body_vertices, fit.keypoint_error()["median_px"] or 0.0
        norm_fit = make_normaliser(mask, fit.camera, body_v)
        norm_gt = make_normaliser(mask, sample.camera.fit_camera, turned.body_vertices)
    else:
        norm_fit = norm_gt = make_normaliser(mask, sample.camera.fit_camera, body_v)
    image = network_image(sample.rgb, mask, norm_fit, body_v, model.faces)
    near, _ = occupancy_samples((turned.vertices, turned.faces), POINTS_NEAR, seed,
                                near_sigma=0.01, uniform_fraction=0.0)
    mid, _ = occupancy_samples((turned.vertices, turned.faces), POINTS_MID, seed + 7,
                               near_sigma=0.04, uniform_fraction=0.0)
    zq = norm_gt.to_crop(turned.body_vertices if proxy is None else body_v)[:, 2]
    margin = 0.3 / norm_gt.metres_per_unit
    uni = np.stack((rng.uniform(-1, 1, POINTS_UNIFORM), rng.uniform(-1, 1, POINTS_UNIFORM),
                    rng.uniform(zq.min() - margin, zq.max() + margin, POINTS_UNIFORM)), axis=1)
    world = np.concatenate((near, mid, norm_gt.to_world(uni)))
    inside = igl.fast_winding_number(turned.vertices.astype(np.float64),
                                     turned.faces.astype(np.int64), world) > 0.5
    q = norm_gt.to_crop(world)
    field = BodyField(body_v, model.faces)

    def normals8(v, f, norm, side):
        return np.round(body_normal_image(v, f, norm, side) * 127).astype(np.int8)

    return {
        "rgbm": np.round(image[:4].transpose(1, 2, 0) * 255).astype(np.uint8),
        "body_normal": np.round(image[4:].transpose(1, 2, 0) * 127).astype(np.int8),
        # the normal networks' input (the fitted body's back) and targets (the clothed person)
        "body_normal_back": normals8(body_v, model.faces, norm_fit, "back"),
        "normal_front": normals8(turned.vertices, turned.faces, norm_gt, "front"),
        "normal_back": normals8(turned.vertices, turned.faces, norm_gt, "back"),
        "points": q, "body": body_point_features(field, norm_fit.to_world(q)).astype(np.float16),
        "inside": inside, "seed": seed, "angle": angle,
        "metres_per_unit": norm_gt.metres_per_unit,
        "fit_keypoint_px": fit_px,
    }


def _prepare_subject(args):
    out, seed, views, body = args
    Path(out).mkdir(parents=True, exist_ok=True)
    target = Path(out) / f"{seed:06d}.npz"
    if target.exists():
        return seed, 0.0
    import torch

    torch.set_num_threads(1)
    from avatar.body.model import load_body_model
    from avatar.synth.people import clothed_mesh, sample_person

    t0 = time.perf_counter()
    model = load_body_model()
    spec = sample_person(seed)
    person = clothed_mesh(spec, model, resolution=128, target_faces=30_000)
    rng = np.random.default_rng([seed, 0xA9])
    proxy = perturbed_body(spec, model, rng) if body == "perturbed" else None
    angles = [0.0] + [float(rng.uniform(-180, 180)) for _ in range(views - 1)]
    samples = [make_sample(person, model, seed * 8 + k, a, proxy) for k, a in enumerate(angles)]
    arrays = {key: np.stack([s[key] for s in samples]) for key in samples[0]}
    tmp = target.with_suffix(".part.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, target)
    return seed, time.perf_counter() - t0


def prepare(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = list(range(args.seed, args.seed + args.subjects))
    tasks = [(str(out), s, args.views, args.body) for s in seeds]
    start = time.perf_counter()
    import multiprocessing

    done = 0
    with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
        for seed, secs in pool.imap_unordered(_prepare_subject, tasks):
            done += 1
            eta = (time.perf_counter() - start) / done * (len(tasks) - done)
            print(f"[{done}/{len(tasks)}] subject {seed}: {secs:.1f} s  ETA {eta / 60:.1f} min",
                  flush=True)
    wall = time.perf_counter() - start
    n = len(seeds) * args.views
    (out / "meta.json").write_text(json.dumps({
        "folder": str(out), "body": args.body, "subjects": args.subjects, "seed": args.seed,
        "views": args.views, "samples": n,
        "render_size": RENDER_SIZE, "points": POINTS_NEAR + POINTS_MID + POINTS_UNIFORM,
        "wall_s": wall, "workers": args.workers}, indent=2))
    print(f"{n} samples in {wall:.0f} s ({n / wall:.2f} samples/s with {args.workers} workers)")
    return 0


# ----------------------------------------------------------------------------------------------
# Training


KEYS = ("rgbm", "body_normal", "points", "body", "inside")
#: What the network that reads normal maps needs besides (``train_normals.py predict`` adds
#: ``pred_normals``).
NORMAL_KEYS = ("body_normal_back", "pred_normals")


def load_samples(folders, normal_maps: bool = False) -> dict:
    """The samples of one or more prepared folders (a path, or paths joined by commas)."""
    from avatar.models.training import load_samples as load

    return load(folders, KEYS + (NORMAL_KEYS if normal_maps else ()),
                "prepare it again, then run `train_normals.py predict` on it")


def to_tensors(data: dict, idx, n_points: int, rng, body_features: bool,
               normal_maps: bool = False):
    import torch

    rgbm = torch.from_numpy(data["rgbm"][idx]).float().div_(255).permute(0, 3, 1, 2)
    if body_features:
        bn = torch.from_numpy(data["body_normal"][idx]).float().div_(127).permute(0, 3, 1, 2)
        image = torch.cat((rgbm, bn), 1)
        if normal_maps:
            from avatar.stages.bodynet import repeat2

            back = data["body_normal_back"][idx]
            pred = repeat2(data["pred_normals"][idx], axes=(1, 2))
            extra = torch.from_numpy(np.concatenate((back, pred), -1)).float().div_(127)
            image = torch.cat((image, extra.permute(0, 3, 1, 2)), 1)
    else:
        image = rgbm
    total = data["points"].shape[1]
    pick = np.stack([rng.choice(total, n_points, replace=False) for _ in idx]) if n_points < total \
        else np.tile(np.arange(total), (len(idx), 1))
    rows = np.asarray(idx)[:, None]
    points = torch.from_numpy(data["points"][rows, pick])
    body = torch.from_numpy(data["body"][rows, pick].astype(np.float32))
    if not body_features:
        body = body[..., :0]
    inside = torch.from_numpy(data["inside"][rows, pick].astype(np.float32))
    return image, points, body, inside


def evaluate_points(net, data, body_features: bool, batch: int = 8,
                    normal_maps: bool = False) -> dict:
    """Point IoU and accuracy of the occupancy on every stored point of ``data``."""
    import torch

    inter = union = correct = total = 0
    rng = np.random.default_rng(0)
    with torch.no_grad():
        for s in range(0, len(data["rgbm"]), batch):
            idx = list(range(s, min(s + batch, len(data["rgbm"]))))
            image, points, body, inside = to_tensors(data, idx, 10**9, rng, body_features,
                                                     normal_maps)
            pred = net(image, points, body) > 0
            gt = inside > 0.5
            inter += int((pred & gt).sum())
            union += int((pred | gt).sum())
            correct += int((pred == gt).sum())
            total += gt.numel()
    return {"iou": inter / max(union, 1), "accuracy": correct / max(total, 1)}


def train(args) -> int:
    import torch

    from avatar.models.training import (colour_jitter, data_meta, run_fraction,
                                        save_checkpoint, set_cosine_lr, start_run)
    from avatar.models.pifu import PifuConfig, PixelAlignedOccupancy

    rng, out = start_run(args.seed, args.threads, args.out)
    maps = bool(args.normal_maps)
    data = load_samples(args.data, maps)
    val = load_samples(args.val, maps) if args.val else None
    config = PifuConfig(body_features=args.variant == "full", normal_maps=args.normal_maps)
    net = PixelAlignedOccupancy(config)
    params = sum(p.numel() for p in net.parameters())
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    n = len(data["rgbm"])
    print(f"{n} training samples, {params:,} parameters, variant {args.variant}", flush=True)
    log = []
    start = time.perf_counter()
    budget = args.minutes * 60.0
    step = 0
    while True:
        frac = run_fraction(step, time.perf_counter() - start, args.steps, budget)
        if frac is None:
            break
        lr = set_cosine_lr(opt, args.lr, frac)
        idx = rng.choice(n, args.batch, replace=False)
        image, points, body, inside = to_tensors(data, idx, args.points, rng, config.body_features,
                                                 maps)
        if rng.random() < 0.5:
            image = colour_jitter(image, rng)
        logits = net(image, points, body)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, inside)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % 50 == 0:
            entry = {"step": step, "seconds": round(time.perf_counter() - start, 1),
                     "loss": float(loss.detach()), "lr": lr}
            if val is not None and step % args.val_every == 0:
                net.eval()
                entry["val"] = evaluate_points(net, val, config.body_features, normal_maps=maps)
                net.train()
            log.append(entry)
            print(json.dumps(entry), flush=True)
            save_checkpoint(out, config, net, step)
    net.eval()
    final = {"steps": step, "seconds": time.perf_counter() - start,
             "train_subset": evaluate_points(net, {k: v[:32] for k, v in data.items()},
                                             config.body_features, normal_maps=maps)}
    if val is not None:
        final["val"] = evaluate_points(net, val, config.body_features, normal_maps=maps)
    save_checkpoint(out, config, net, step)
    meta = {"variant": args.variant, "config": config.to_dict(), "parameters": params,
            "data": str(args.data), "data_meta": data_meta(args.data),
            "val": str(args.val), "seed": args.seed, "batch": args.batch, "points": args.points,
            "lr": args.lr, "minutes": args.minutes, "threads": args.threads, "final": final,
            "log": log}
    (out / "train.json").write_text(json.dumps(meta, indent=2))
    print(json.dumps(final), flush=True)
    return 0


def export(args) -> int:
    import torch

    from avatar.models.pifu import PifuConfig, PixelAlignedOccupancy, export_onnx
    from avatar.models.training import register_weights

    run = Path(args.run)
    ckpt = torch.load(run / "checkpoint.pt", map_location="cpu")
    config = PifuConfig.from_dict(ckpt["config"])
    net = PixelAlignedOccupancy(config)
    net.load_state_dict(ckpt["state_dict"])
    weights = ROOT / "models" / "weights"
    weights.mkdir(parents=True, exist_ok=True)
    enc, qry = weights / f"{args.name}_encoder.onnx", weights / f"{args.name}_query.onnx"
    export_onnx(net, enc, qry)
    pt = weights / f"{args.name}.pt"
    torch.save({"config": config.to_dict(), "state_dict": net.state_dict()}, pt)
    meta = json.loads((run / "train.json").read_text())
    entry = register_weights(ROOT / "models", args.name, {
        "kind": "body",
        "description": "pixel-aligned implicit body network"
                       + (" conditioned on the fitted body" if config.body_features
                          else " without body features (baseline)"),
        "config": config.to_dict(),
        "training": {k: meta[k] for k in ("variant", "parameters", "seed", "batch", "points", "lr",
                                          "minutes", "threads", "data_meta")},
        "metrics": meta["final"],
        "command": "python scripts/train_body.py train " + " ".join(
            f"--{k} {meta[k]}" for k in ("data", "val", "variant", "minutes", "batch", "points",
                                         "lr", "seed", "threads"))
        + (f" --normal-maps {config.normal_maps}" if config.normal_maps else ""),
    }, {"encoder": enc, "query": qry, "torch": pt})
    print(json.dumps(entry, indent=2))
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("prepare", help="render and label training samples")
    p.add_argument("--out", required=True)
    p.add_argument("--subjects", type=int, default=240)
    p.add_argument("--views", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--body", choices=("fit", "perturbed"), default="fit",
                   help="what conditions the network: a real fit (as at run time), or the true "
                        "body with coarse random errors (cheaper, noisier)")
    t = sub.add_parser("train", help="train one variant")
    t.add_argument("--data", required=True)
    t.add_argument("--val", default=None)
    t.add_argument("--variant", choices=("full", "nobody"), default="full")
    t.add_argument("--out", required=True)
    t.add_argument("--minutes", type=float, default=30.0)
    t.add_argument("--steps", type=int, default=0, help="stop after this many steps (0: time only)")
    t.add_argument("--batch", type=int, default=4)
    t.add_argument("--points", type=int, default=2048)
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=1)
    t.add_argument("--val-every", type=int, default=500)
    t.add_argument("--normal-maps", default="", metavar="NAME",
                   help="read the normal network NAME's predicted maps (the samples' "
                        "pred_normals, from `train_normals.py predict`)")
    e = sub.add_parser("export", help="ONNX export and registry entry")
    e.add_argument("--run", required=True)
    e.add_argument("--name", required=True)
    args = parser.parse_args()
    return {"prepare": prepare, "train": train, "export": export}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())

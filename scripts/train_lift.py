"""Train the limb-direction network (models/lift.py) on synthetic people seen by MediaPipe.

MediaPipe's ``pose_world_landmarks`` give each limb's direction in depth, learned from real
people, but with a median error of 7-19 degrees per limb on the project's renders (p90 20-40;
``scripts/evaluate_fit.py landmarks``). The network reads what the detector gave a build (the
33 2D landmarks, their visibility, the 33 world landmarks) and predicts the 14 limb
directions of :data:`avatar.fitting.body.WORLD_LIMBS`, trained against the true body's.

    # 1. samples: synthetic people (clothed, photo-like backdrops), 3 views each, MediaPipe on
    #    every render; shards of 100 samples, resumable
    python scripts/train_lift.py prepare --out data/lift_train --subjects 1500 --seed 2000000
    python scripts/train_lift.py prepare --out data/lift_val --subjects 60 --seed 2900000
    # 2. training (a few minutes on one core)
    python scripts/train_lift.py train --data data/lift_train --val data/lift_val --out runs/lift
    # 3. ONNX export + registry entry (models/weights/, models/registry.json)
    python scripts/train_lift.py export --run runs/lift --name limb_lift

Subject seeds: training 2000000+, validation 2900000+; the fit evaluation uses 900000+ and the
THuman-layout set 1000+, so both stay held out.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RENDER_SIZE = 384
MESH_RESOLUTION = 96
SHARD = 100
KEYS = ("mp_kp", "mp_vis", "mp_world", "true_kp3", "image_hw")


def _turns(rng, views: int) -> list[float]:
    """The first view as sampled; the others turned by a random yaw (degrees)."""
    return [0.0] + [float(rng.uniform(-180, 180)) for _ in range(views - 1)]


def prepare(args) -> int:
    from avatar.models.training import write_shard
    from avatar.synth.people import DetectedViews

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    views = DetectedViews(MESH_RESOLUTION, RENDER_SIZE)
    seeds = list(range(args.seed, args.seed + args.subjects))
    start = time.perf_counter()
    shard_size = max(1, SHARD // args.views)
    made = 0
    for first in range(0, len(seeds), shard_size):
        path = out / f"{seeds[first]}.npz"
        if path.exists():
            continue
        rows = {k: [] for k in KEYS}
        for s in seeds[first:first + shard_size]:
            rng = np.random.default_rng([s, 0x11F7])
            for _, _, sample, p in views(s, _turns(rng, args.views)):
                rows["mp_kp"].append(p.keypoints)
                rows["mp_vis"].append(p.visibility)
                rows["mp_world"].append(p.world_landmarks)
                rows["true_kp3"].append(sample.keypoints_3d)
                rows["image_hw"].append(np.array(sample.rgb.shape[:2], np.float32))
        write_shard(path, {k: np.asarray(v, np.float32) for k, v in rows.items()})
        done = min(first + shard_size, len(seeds))
        made += len(seeds[first:first + shard_size])
        eta = (time.perf_counter() - start) / made * (len(seeds) - done)
        print(f"[{done}/{len(seeds)}] {len(rows['mp_kp'])} samples  ETA {eta / 60:.1f} min",
              flush=True)
    (out / "meta.json").write_text(json.dumps({
        "subjects": args.subjects, "seed": args.seed, "views": args.views,
        "render_size": RENDER_SIZE, "mesh_resolution": MESH_RESOLUTION,
        "wall_s": time.perf_counter() - start}, indent=2))
    return 0


def load(folder: str) -> dict:
    from avatar.models.training import load_samples

    return load_samples(folder, KEYS, f"run `train_lift.py prepare --out {folder}`",
                        script="train_lift.py")


def mirrored(data: dict) -> dict:
    """The samples as their mirror images would be seen (x -> -x, left <-> right)."""
    from avatar.body.model import load_body_model
    from avatar.stages.detect import mirrored_landmarks

    labels = list(load_body_model().keypoint_labels)
    swap = [labels.index(n.replace("left_", "@").replace("right_", "left_").replace("@", "right_"))
            for n in labels]
    kp, vis, world = mirrored_landmarks(data["mp_kp"], data["mp_vis"], data["mp_world"],
                                        data["image_hw"][:, 1])
    true = data["true_kp3"][:, swap].copy()
    true[..., 0] *= -1
    return {"mp_kp": kp, "mp_vis": vis, "mp_world": world, "true_kp3": true,
            "image_hw": data["image_hw"]}


def targets(true_kp3: np.ndarray) -> np.ndarray:
    """(N, L, 3) the true bodies' unit limb directions (world axes)."""
    from avatar.body.model import load_body_model
    from avatar.fitting.body import WORLD_LIMBS

    labels = list(load_body_model().keypoint_labels)
    a = np.array([labels.index(x) for x, _ in WORLD_LIMBS])
    b = np.array([labels.index(y) for _, y in WORLD_LIMBS])
    d = true_kp3[:, b] - true_kp3[:, a]
    return d / np.maximum(np.linalg.norm(d, axis=2, keepdims=True), 1e-6)


def _angles(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    cos = np.clip((pred * true).sum(-1) / np.maximum(
        np.linalg.norm(pred, axis=-1) * np.linalg.norm(true, axis=-1), 1e-9), -1, 1)
    return np.degrees(np.arccos(cos))


def train(args) -> int:
    import torch

    from avatar.body.lift import mediapipe_directions, network_input
    from avatar.models.lift import LiftConfig, LimbLift
    from avatar.models.training import save_best, start_run

    rng, out = start_run(args.seed, args.threads, args.out)
    data, val = load(args.data), load(args.val)

    def tensors(d):
        x = network_input(d["mp_kp"], d["mp_vis"], d["mp_world"])
        y = targets(d["true_kp3"])
        return torch.from_numpy(x), torch.from_numpy(y.astype(np.float32))

    x, y = tensors(data)
    if args.mirror:
        xm, ym = tensors(mirrored(data))
        x, y = torch.cat((x, xm)), torch.cat((y, ym))
    xv, yv = tensors(val)
    config = LiftConfig()
    net = LimbLift(config)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    steps = args.steps
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=steps)
    start = time.perf_counter()
    best, history = None, []
    base_val = _angles(mediapipe_directions(val["mp_world"]), yv.numpy())
    for step in range(steps):
        idx = torch.from_numpy(rng.integers(0, len(x), args.batch))
        xb, yb = x[idx], y[idx]
        net.train()
        pred = net(xb)
        loss = (1 - (pred * yb).sum(-1)).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if (step + 1) % 250 == 0 or step + 1 == steps:
            net.eval()
            with torch.no_grad():
                pv = net(xv).numpy()
            err = _angles(pv, yv.numpy())
            row = {"step": step + 1, "loss": float(loss), "val_deg_median": float(np.median(err)),
                   "val_deg_mean": float(err.mean()), "seconds": time.perf_counter() - start}
            history.append(row)
            print(json.dumps(row), flush=True)
            if best is None or row["val_deg_mean"] < best["val_deg_mean"]:
                best, best_err = row, err
                save_best(out, net, config)
    per_limb_net = np.median(best_err, axis=0)
    report = {"train_samples": int(len(x)), "val_samples": int(len(xv)), "best": best,
              "history": history, "args": vars(args),
              "val_mediapipe_deg_median": float(np.median(base_val)),
              "val_mediapipe_deg_mean": float(base_val.mean()),
              "val_per_limb_mediapipe_median": np.median(base_val, axis=0).tolist(),
              "val_per_limb_network_median": per_limb_net.tolist()}
    (Path(args.out) / "report.json").write_text(json.dumps(report, indent=1))
    print(f"MediaPipe's own directions: median {np.median(base_val):.1f} deg, mean "
          f"{base_val.mean():.1f}; network best: {best}")
    return 0


def export(args) -> int:
    from avatar.models.lift import LiftConfig, LimbLift, export_onnx
    from avatar.models.training import export_best, register_weights
    from avatar.registry import models_dir

    run = Path(args.run)
    ckpt, onnx_path, pt_path = export_best(run, lambda c: LimbLift(LiftConfig(**c)),
                                           export_onnx, args.name)
    report = json.loads((run / "report.json").read_text())
    entry = register_weights(models_dir(), args.name, {
        "kind": "limb_lift",
        "description": "MediaPipe's 2D + world landmarks -> the 14 limb directions of the body "
                       "fit's world-landmark term (models/lift.py)",
        "config": ckpt["config"],
        "input": "avatar.body.lift.network_input: (N, 33*2 + 33 + 33*3) float32",
        "training": {"command": "scripts/train_lift.py", "args": report["args"],
                     "train_samples": report["train_samples"],
                     "val_samples": report["val_samples"]},
        "metrics": {"val_deg_median": report["best"]["val_deg_median"],
                    "val_deg_mean": report["best"]["val_deg_mean"],
                    "val_mediapipe_deg_median": report["val_mediapipe_deg_median"],
                    "val_mediapipe_deg_mean": report["val_mediapipe_deg_mean"]},
    }, {"onnx": onnx_path, "torch": pt_path})
    print(f"registered {args.name}: {entry['metrics']}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("prepare")
    p.add_argument("--out", required=True)
    p.add_argument("--subjects", type=int, default=1500)
    p.add_argument("--seed", type=int, default=2000000)
    p.add_argument("--views", type=int, default=3)
    t = sub.add_parser("train")
    t.add_argument("--data", required=True)
    t.add_argument("--val", required=True)
    t.add_argument("--out", required=True)
    t.add_argument("--steps", type=int, default=6000)
    t.add_argument("--batch", type=int, default=256)
    t.add_argument("--lr", type=float, default=2e-3)
    t.add_argument("--threads", type=int, default=1)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--mirror", type=int, default=1, help="add mirror images of the samples")
    e = sub.add_parser("export")
    e.add_argument("--run", required=True)
    e.add_argument("--name", default="limb_lift")
    args = parser.parse_args(argv)
    return {"prepare": prepare, "train": train, "export": export}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())

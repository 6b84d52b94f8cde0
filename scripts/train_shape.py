"""Train the shape network (models/shape.py) on synthetic people seen by MediaPipe.

The fit reads a body's shape from one clothed silhouette, where a loose top and a heavier
body look alike; its shape prior pulls to the population's middle. The network reads what the
detector gave a build that speaks of the body's build (the silhouette's widths across the
torso and the limbs, the limbs' lengths in the world landmarks and in the photo,
:func:`avatar.body.shape.network_input`) and estimates the six phenotypes of the body under the clothes; the fit starts there.

    # 1. samples: synthetic people (clothed, photo-like backdrops), 2 views each, MediaPipe on
    #    every render; shards of 50 subjects, resumable; the MediaPipe mask kept (bit-packed)
    python scripts/train_shape.py prepare --out data/shape_train --subjects 1200 --seed 3000000
    python scripts/train_shape.py prepare --out data/shape_val --subjects 100 --seed 3900000
    # 2. training (minutes on one core)
    python scripts/train_shape.py train --data data/shape_train --val data/shape_val --out runs/shape
    # 3. ONNX export + registry entry (models/weights/, models/registry.json)
    python scripts/train_shape.py export --run runs/shape --name body_shape

Subject seeds: training 3000000+, validation 3900000+; the fit evaluation uses 900000+
(tuning) and 910000+ (held out), the THuman-layout set 1000+, the limb-direction network
2000000+: all apart.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RENDER_SIZE = 512
MESH_RESOLUTION = 96
SHARD = 50
KEYS = ("mp_kp", "mp_vis", "mp_world", "mask_bits", "image_hw", "phenotypes", "seed")


def prepare(args) -> int:
    from avatar.models.training import write_shard
    from avatar.synth.people import DetectedViews

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    views = DetectedViews(MESH_RESOLUTION, RENDER_SIZE)
    seeds = list(range(args.seed, args.seed + args.subjects))
    start = time.perf_counter()
    made = 0
    for first in range(0, len(seeds), SHARD):
        path = out / f"{seeds[first]}.npz"
        if path.exists() or (args.part and (first // SHARD) % args.parts != args.part - 1):
            continue
        rows = {k: [] for k in KEYS}
        for s in seeds[first:first + SHARD]:
            rng = np.random.default_rng([s, 0x5A9E])
            turns = [0.0] + [float(rng.uniform(-60, 60)) for _ in range(args.views - 1)]
            for v, spec, sample, p in views(s, turns):
                rows["mp_kp"].append(p.keypoints)
                rows["mp_vis"].append(p.visibility)
                rows["mp_world"].append(p.world_landmarks)
                rows["mask_bits"].append(np.packbits(p.mask, axis=None))
                rows["image_hw"].append(np.array(p.mask.shape, np.int32))
                rows["phenotypes"].append(np.asarray(spec.phenotypes, np.float32))
                rows["seed"].append(s * 10 + v)
        write_shard(path, {k: np.asarray(v) for k, v in rows.items()})
        made += len(seeds[first:first + SHARD])
        print(f"[{first + SHARD}/{len(seeds)}] {len(rows['seed'])} samples  "
              f"{(time.perf_counter() - start) / made:.2f} s/subject", flush=True)
    (out / "meta.json").write_text(json.dumps({
        "subjects": args.subjects, "seed": args.seed, "views": args.views,
        "render_size": RENDER_SIZE, "mesh_resolution": MESH_RESOLUTION}, indent=2))
    return 0


def load(folder: str) -> dict:
    """The samples of a prepared folder, with their silhouette features computed."""
    from avatar.body.shape import silhouette_features
    from avatar.models.training import load_samples

    data = load_samples(folder, KEYS, f"run `train_shape.py prepare --out {folder}`",
                        script="train_shape.py")
    feats = []
    for kp, vis, bits, hw in zip(data["mp_kp"], data["mp_vis"], data["mask_bits"],
                                 data["image_hw"]):
        mask = np.unpackbits(bits, count=int(hw[0] * hw[1])).reshape(hw).astype(bool)
        feats.append(silhouette_features(kp, vis, mask))
    data["silhouette"] = np.asarray(feats, np.float32)
    return data


def mirrored(data: dict) -> dict:
    """The samples as their mirror images would be seen (x -> -x, left <-> right); the
    phenotypes stay."""
    from avatar.body.shape import WIDTH_LIMBS, LIMB_STATIONS, TORSO_STATIONS
    from avatar.stages.detect import mirrored_landmarks

    kp, vis, world = mirrored_landmarks(data["mp_kp"], data["mp_vis"], data["mp_world"],
                                        data["image_hw"][:, 1])
    sil = data["silhouette"].copy()
    per = len(LIMB_STATIONS) + 1
    t = len(TORSO_STATIONS)
    for k in range(0, len(WIDTH_LIMBS), 2):  # left/right limbs are listed in pairs
        a, b = t + k * per, t + (k + 1) * per
        sil[:, a:a + per], sil[:, b:b + per] = data["silhouette"][:, b:b + per], \
            data["silhouette"][:, a:a + per]
    return {**data, "mp_kp": kp, "mp_vis": vis, "mp_world": world, "silhouette": sil}


def tensors(d: dict):
    import torch

    from avatar.body.shape import network_input

    x = network_input(d["mp_kp"], d["mp_world"], d["silhouette"])
    return torch.from_numpy(x), torch.from_numpy(d["phenotypes"].astype(np.float32))


def train(args) -> int:
    import torch

    from avatar.models.shape import ShapeConfig, ShapeNet
    from avatar.models.training import save_best, start_run

    rng, out = start_run(args.seed, args.threads, args.out)
    data, val = load(args.data), load(args.val)
    x, y = tensors(data)
    if args.mirror:
        xm, ym = tensors(mirrored(data))
        x, y = torch.cat((x, xm)), torch.cat((y, ym))
    xv, yv = tensors(val)
    config = ShapeConfig(dropout=args.dropout)
    net = ShapeNet(config)
    net.set_standardisation(x)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=args.steps)
    start = time.perf_counter()
    best, history = None, []
    base = float((yv - 0.5).abs().mean())
    for step in range(args.steps):
        idx = torch.from_numpy(rng.integers(0, len(x), args.batch))
        net.train()
        loss = (net(x[idx]) - y[idx]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if (step + 1) % 250 == 0 or step + 1 == args.steps:
            net.eval()
            with torch.no_grad():
                err = (net(xv) - yv).abs()
            row = {"step": step + 1, "loss": float(loss), "val_mae": float(err.mean()),
                   "val_mae_per_phenotype": [round(float(e), 4) for e in err.mean(dim=0)],
                   "seconds": round(time.perf_counter() - start, 1)}
            history.append(row)
            print(json.dumps(row), flush=True)
            if best is None or row["val_mae"] < best["val_mae"]:
                best = row
                save_best(out, net, config)
    report = {"train_samples": int(len(x)), "val_samples": int(len(xv)), "best": best,
              "val_mae_middle": base, "history": history, "args": vars(args)}
    (out / "report.json").write_text(json.dumps(report, indent=1))
    print(f"the population's middle (0.5): val MAE {base:.4f}; network best: {best}")
    return 0


def export(args) -> int:
    from avatar.models.shape import ShapeConfig, ShapeNet, export_onnx
    from avatar.models.training import export_best, register_weights
    from avatar.registry import models_dir

    run = Path(args.run)
    ckpt, onnx_path, pt_path = export_best(run, lambda c: ShapeNet(ShapeConfig(**c)),
                                           export_onnx, args.name)
    report = json.loads((run / "report.json").read_text())
    metrics = {"val_mae": report["best"]["val_mae"],
               "val_mae_per_phenotype": report["best"]["val_mae_per_phenotype"],
               "val_mae_middle": report["val_mae_middle"]}
    metrics.update(json.loads(args.metrics) if args.metrics else {})
    entry = register_weights(models_dir(), args.name, {
        "kind": "body_shape",
        "description": "MediaPipe's 2D + world landmarks and the silhouette's widths -> the six "
                       "body phenotypes, the body fit's start (models/shape.py)",
        "config": ckpt["config"],
        "input": "avatar.body.shape.network_input: (N, 41 + 28) float32",
        "training": {"command": "scripts/train_shape.py", "args": report["args"],
                     "train_samples": report["train_samples"],
                     "val_samples": report["val_samples"]},
        "metrics": metrics}, {"onnx": onnx_path, "torch": pt_path})
    print(f"registered {args.name}: {entry['metrics']}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("prepare")
    p.add_argument("--out", required=True)
    p.add_argument("--subjects", type=int, default=1200)
    p.add_argument("--seed", type=int, default=3000000)
    p.add_argument("--views", type=int, default=2)
    p.add_argument("--part", type=int, default=0, help="with --parts: this worker's shards (1..)")
    p.add_argument("--parts", type=int, default=1)
    t = sub.add_parser("train")
    t.add_argument("--data", required=True)
    t.add_argument("--val", required=True)
    t.add_argument("--out", required=True)
    t.add_argument("--steps", type=int, default=3000)
    t.add_argument("--batch", type=int, default=256)
    t.add_argument("--lr", type=float, default=2e-3)
    t.add_argument("--weight-decay", type=float, default=1e-2)
    t.add_argument("--dropout", type=float, default=0.3)
    t.add_argument("--threads", type=int, default=1)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--mirror", type=int, default=1, help="add mirror images of the samples")
    e = sub.add_parser("export")
    e.add_argument("--run", required=True)
    e.add_argument("--name", default="body_shape")
    e.add_argument("--metrics", default="", help="JSON merged into the entry's metrics")
    args = parser.parse_args(argv)
    return {"prepare": prepare, "train": train, "export": export}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())

"""Train the normal networks (models/normals.py): the clothed person's front and back normal maps.

They learn from the body network's own training samples (``scripts/train_body.py prepare``
stores, per sample, the fitted body's back normal map and the clothed person's true front and
back normal maps), so the body network and the normal networks see the same people:

    # 1. training (dense per-pixel loss; a few minutes pay, as the log's validation shows)
    python scripts/train_normals.py train --data data/body_train,data/body_train_perturbed \
        --val data/body_val --minutes 25 --out runs/normals
    # 2. the predicted maps, added to every sample the body network trains on
    python scripts/train_normals.py predict --run runs/normals \
        --data data/body_train,data/body_train_perturbed,data/body_val
    # 3. ONNX export + registry entry (models/weights/, models/registry.json)
    python scripts/train_normals.py export --run runs/normals --name body_normals

The body network then trains on the predicted maps, not the true ones, so that it learns to
trust them as far as a prediction deserves (``train_body.py train --normal-maps``).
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
KEYS = ("rgbm", "body_normal", "body_normal_back", "normal_front", "normal_back")


def load(folders) -> dict:
    from avatar.models.training import load_samples

    return load_samples(folders, KEYS,
                        "prepare it again with this version of scripts/train_body.py")


def net_input(data: dict, idx):
    """(B, 10, S, S) float32 network input of samples ``idx``."""
    import torch

    rgbm = torch.from_numpy(data["rgbm"][idx]).float().div_(255)
    front = torch.from_numpy(data["body_normal"][idx]).float().div_(127)
    back = torch.from_numpy(data["body_normal_back"][idx]).float().div_(127)
    return torch.cat((rgbm, front, back), -1).permute(0, 3, 1, 2).contiguous()


def targets(data: dict, idx):
    """(B, 6, S/2, S/2) true unit normals (front, back) and (B, 1, S/2, S/2) their weight."""
    import torch
    from torch.nn import functional as F

    from avatar.models.normals import unit

    gt = torch.cat([torch.from_numpy(data[k][idx]).float().div_(127)
                    for k in ("normal_front", "normal_back")], -1).permute(0, 3, 1, 2)
    covered = (gt[:, :3].abs().sum(1, keepdim=True) > 0).float()
    cover = F.avg_pool2d(covered, 2)
    return unit(F.avg_pool2d(gt, 2)), (cover > 0.99).float()


def flip(image, gt, weight):
    """Mirror left-right: the pixels and every normal's x."""
    import torch

    sign = [1.0] * image.shape[1]
    for c in (4, 7):
        sign[c] = -1.0
    s_img = torch.tensor(sign)[None, :, None, None]
    s_gt = torch.tensor([-1.0, 1, 1, -1, 1, 1])[None, :, None, None]
    return image.flip(-1) * s_img, gt.flip(-1) * s_gt, weight.flip(-1)


def angular_errors(pred, gt, weight) -> dict:
    """Mean angle (degrees) between predicted and true normals, front and back, on the
    weighted pixels that the prediction covers."""
    import torch

    out = {}
    for name, sl in (("front", slice(0, 3)), ("back", slice(3, 6))):
        p, g = pred[:, sl], gt[:, sl]
        valid = (weight[:, 0] > 0) & (p.abs().sum(1) > 0)
        cos = (p * g).sum(1).clamp(-1, 1)
        out[name] = float(torch.rad2deg(torch.acos(cos[valid])).mean()) if valid.any() else None
    return out


def evaluate(net, data, batch: int = 8) -> dict:
    """Angular error of the network and of the fitted body alone (the residual's baseline)."""
    import torch
    from torch.nn import functional as F

    from avatar.models.normals import unit

    sums = {"net_front": 0.0, "net_back": 0.0, "body_front": 0.0, "body_back": 0.0}
    count = 0
    with torch.no_grad():
        for s in range(0, len(data["rgbm"]), batch):
            idx = list(range(s, min(s + batch, len(data["rgbm"]))))
            image = net_input(data, idx)
            gt, weight = targets(data, idx)
            half = F.avg_pool2d(image, 2)
            body = unit(torch.cat((half[:, 4:7], half[:, 7:10]), 1))
            body = body * (half[:, 4:5].abs() + half[:, 5:6].abs() > 0).float()
            n = len(idx)
            for who, pred in (("net", net(image)), ("body", body)):
                e = angular_errors(pred, gt, weight)
                sums[f"{who}_front"] += (e["front"] or 0.0) * n
                sums[f"{who}_back"] += (e["back"] or 0.0) * n
            count += n
    return {k: round(v / max(count, 1), 3) for k, v in sums.items()}


def train(args) -> int:
    import torch

    from avatar.models.normals import NormalNet, NormalNetConfig
    from avatar.models.training import (colour_jitter, data_meta, run_fraction,
                                        save_checkpoint, set_cosine_lr, start_run)

    rng, out = start_run(args.seed, args.threads, args.out)
    data = load(args.data)
    val = load(args.val) if args.val else None
    config = NormalNetConfig()
    net = NormalNet(config)
    params = sum(p.numel() for p in net.parameters())
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    n = len(data["rgbm"])
    print(f"{n} training samples, {params:,} parameters", flush=True)
    log, start, step = [], time.perf_counter(), 0
    budget = args.minutes * 60.0
    while True:
        frac = run_fraction(step, time.perf_counter() - start, args.steps, budget)
        if frac is None:
            break
        lr = set_cosine_lr(opt, args.lr, frac)
        idx = rng.choice(n, args.batch, replace=False)
        image = net_input(data, idx)
        gt, weight = targets(data, idx)
        if rng.random() < 0.5:
            image, gt, weight = flip(image, gt, weight)
        if rng.random() < 0.5:
            image = colour_jitter(image, rng)
        pred = net(image)
        w = weight * (pred[:, :3].abs().sum(1, keepdim=True) > 0).float()
        loss = ((pred - gt).abs() * w).sum() / (w.sum() * 6 + 1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % 50 == 0:
            entry = {"step": step, "seconds": round(time.perf_counter() - start, 1),
                     "loss": float(loss.detach()), "lr": lr}
            if val is not None and step % args.val_every == 0:
                net.eval()
                entry["val"] = evaluate(net, val)
                net.train()
            log.append(entry)
            print(json.dumps(entry), flush=True)
            save_checkpoint(out, config, net, step)
    net.eval()
    final = {"steps": step, "seconds": time.perf_counter() - start,
             "train_subset": evaluate(net, {k: v[:32] for k, v in data.items()})}
    if val is not None:
        final["val"] = evaluate(net, val)
    save_checkpoint(out, config, net, step)
    meta = {"config": config.to_dict(), "parameters": params, "data": str(args.data),
            "data_meta": data_meta(args.data),
            "val": str(args.val), "seed": args.seed, "batch": args.batch, "lr": args.lr,
            "minutes": args.minutes, "threads": args.threads, "final": final, "log": log}
    (out / "train.json").write_text(json.dumps(meta, indent=2))
    print(json.dumps(final), flush=True)
    return 0


def _load_net(run: Path):
    import torch

    from avatar.models.normals import NormalNet, NormalNetConfig

    ckpt = torch.load(run / "checkpoint.pt", map_location="cpu")
    config = NormalNetConfig.from_dict(ckpt["config"])
    net = NormalNet(config)
    net.load_state_dict(ckpt["state_dict"])
    return net.eval(), config


def predict(args) -> int:
    """Add ``pred_normals`` ((views, S/2, S/2, 6) int8, x127) to every sample file."""
    import torch

    from avatar.models.training import sample_files

    torch.set_num_threads(args.threads)
    net, _ = _load_net(Path(args.run))
    files = sample_files(args.data)
    for i, f in enumerate(files):
        with np.load(f) as z:
            arrays = {k: z[k] for k in z.files}
        with torch.no_grad():
            pred = net(net_input(arrays, list(range(len(arrays["rgbm"]))))).permute(0, 2, 3, 1)
        arrays["pred_normals"] = np.round(pred.numpy() * 127).astype(np.int8)
        tmp = f.with_suffix(".part.npz")
        np.savez(tmp, **arrays)
        os.replace(tmp, f)
        if (i + 1) % 50 == 0 or i + 1 == len(files):
            print(f"[{i + 1}/{len(files)}] {f}", flush=True)
    return 0


def export(args) -> int:
    import torch

    from avatar.models.normals import export_onnx
    from avatar.models.training import register_weights

    run = Path(args.run)
    net, config = _load_net(run)
    weights = ROOT / "models" / "weights"
    weights.mkdir(parents=True, exist_ok=True)
    onnx_path, pt = weights / f"{args.name}.onnx", weights / f"{args.name}.pt"
    export_onnx(net, onnx_path)
    torch.save({"config": config.to_dict(), "state_dict": net.state_dict()}, pt)
    meta = json.loads((run / "train.json").read_text())
    entry = register_weights(ROOT / "models", args.name, {
        "kind": "normals",
        "description": "front and back normal maps of the clothed person, a residual over the "
                       "fitted body's",
        "config": config.to_dict(),
        "training": {k: meta[k] for k in ("parameters", "seed", "batch", "lr", "minutes",
                                          "threads", "data_meta")},
        "metrics": meta["final"],
        "command": "python scripts/train_normals.py train " + " ".join(
            f"--{k} {meta[k]}" for k in ("data", "val", "minutes", "batch", "lr", "seed",
                                         "threads")),
    }, {"onnx": onnx_path, "torch": pt})
    print(json.dumps(entry, indent=2))
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train the network")
    t.add_argument("--data", required=True)
    t.add_argument("--val", default=None)
    t.add_argument("--out", required=True)
    t.add_argument("--minutes", type=float, default=25.0)
    t.add_argument("--steps", type=int, default=0, help="stop after this many steps (0: time only)")
    t.add_argument("--batch", type=int, default=8)
    t.add_argument("--lr", type=float, default=2e-3)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=2)
    t.add_argument("--val-every", type=int, default=250)
    p = sub.add_parser("predict", help="add the predicted maps to prepared samples")
    p.add_argument("--run", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--threads", type=int, default=2)
    e = sub.add_parser("export", help="ONNX export and registry entry")
    e.add_argument("--run", required=True)
    e.add_argument("--name", required=True)
    args = parser.parse_args()
    return {"train": train, "predict": predict, "export": export}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())

"""Train the face detail network (models/face_detail.py) on synthetic heads, export it, register it.

Three steps:

    # 1. training maps: avatar.synth.heads heads rendered, unwrapped with their true coarse head,
    #    and their true displacement rasterised into the same UV map (shards of 50)
    python scripts/train_face_detail.py prepare --out data/face_detail_train --seed 400000 \
        --minutes 12
    python scripts/train_face_detail.py prepare --out data/face_detail_val --seed 409000 --count 40
    # 2. training (L1 on the island's texels, mm; random crops of the map)
    python scripts/train_face_detail.py train --data data/face_detail_train \
        --val data/face_detail_val --minutes 28 --out runs/face_detail
    # 3. ONNX export + registry entry (models/weights/, models/registry.json)
    python scripts/train_face_detail.py export --run runs/face_detail --name face_detail

Seeds: training 400000..408999, validation 409000..409999, the detail benchmark
(scripts/benchmark_face_detail.py) 410000+, scripts/evaluate_faces.py 900000+.

Each sample: the head of ``sample_head(seed)`` at ``levels=2``, rendered with ``render_head``
(camera and crop drawn from the seed; a quarter at 448 px, the rest at 224 px); the photo
unwrapped with :func:`avatar.face.detail.unwrap_projected` from the true coarse head (the
displacement-free surface's original vertices) through the render's true camera (orthographic or
perspective), with a small random misregistration (sub-pixel shift, 1 % scale) standing in for
a fit's error; and the ground truth :attr:`HeadMesh.displacement` rasterised into the map (mm).
A quarter of the heads carry no detail (``sample_head``'s own draw): the target there is 0.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

SHARD = 50


def _projection(cam, v: np.ndarray, rng):
    """Pixels, facing cosines and depths of the coarse head's vertices through a SynthCamera,
    with a small random misregistration of the pixels."""
    from avatar.geometry.mesh import vertex_normals
    from avatar.face.detail import detail_domain

    n = vertex_normals(v, detail_domain().table(0).faces).astype(np.float64)
    if cam.kind == "ortho":
        eye = np.broadcast_to(cam.view[:3, 2], v.shape)
        depth = v @ cam.view[:3, 2]
    else:
        eye = cam.view[:3, 3] - v
        eye = eye / np.linalg.norm(eye, axis=1, keepdims=True)
        depth = ((v - cam.view[:3, 3]) @ cam.view[:3, :3])[:, 2]
    px = cam.project(v)
    if rng.random() < 0.6:
        c = px.mean(axis=0)
        px = c + (px - c) * (1.0 + rng.normal(0, 0.01)) + rng.normal(0, 0.6 * cam.width / 224, 2)
    return px, (n * eye).sum(axis=1), depth


def make_sample(seed: int, model, size: int) -> dict:
    """One training sample (see the module docstring) as uint8 / float16 arrays."""
    from avatar.face.detail import (
        detail_domain,
        rasterize_vertex_values,
        unwrap_projected,
    )
    from avatar.synth.heads import head_mesh, render_head, sample_head

    rng = np.random.default_rng([seed, 0xDE7])
    spec = sample_head(seed)
    head = head_mesh(spec, model, levels=2)
    sample = render_head(head, seed, size=size)
    dom = detail_domain()
    coarse = head.base_vertices[:dom.num_head_vertices].astype(np.float64)
    px, facing, depth = _projection(sample.camera, coarse, rng)
    un = unwrap_projected(sample.rgb, px, facing, depth, dom)
    gt, _ = rasterize_vertex_values(head.displacement.astype(np.float64) * 1e3, 2, dom)
    return {"rgb": un.rgb, "facing": np.round(un.facing * 255).astype(np.uint8),
            "visible": un.visible, "gt": gt.astype(np.float16), "seed": seed, "size": size,
            "camera": sample.camera.kind, "pores": spec.pores, "wrinkles": spec.wrinkles}


def _write_shard(out: Path, index: int, samples: list) -> None:
    keys = ("rgb", "facing", "visible", "gt")
    arrays = {k: np.stack([s[k] for s in samples]) for k in keys}
    meta = [{k: s[k] for k in ("seed", "size", "camera", "pores", "wrinkles")} for s in samples]
    np.savez(out / f"shard_{index:03d}.npz", **arrays, meta=json.dumps(meta))


def prepare(args) -> int:
    from avatar.synth.heads import load_head_model

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    model = load_head_model()
    t0 = time.perf_counter()
    done = sorted(out.glob("shard_*.npz"))
    index, seed = len(done), args.seed + len(done) * SHARD  # resume after the written shards
    buf, count = [], len(done) * SHARD
    while True:
        if args.count is not None and count >= args.count:
            break
        if args.minutes is not None and time.perf_counter() - t0 > 60 * args.minutes:
            break
        rng = np.random.default_rng([seed, 0x5A])
        size = 448 if rng.random() < args.large else 224
        buf.append(make_sample(seed, model, size))
        seed += 1
        count += 1
        if len(buf) == SHARD:
            _write_shard(out, index, buf)
            index, buf = index + 1, []
            print(f"{count} samples, {time.perf_counter() - t0:.0f} s", flush=True)
    if buf:
        _write_shard(out, index, buf)
    meta = {"folder": str(args.out), "first_seed": args.seed, "samples": count,
            "large_fraction": args.large, "wall_s": time.perf_counter() - t0, "workers": 1}
    (out / "meta.json").write_text(json.dumps(meta, indent=2))
    print(json.dumps(meta))
    return 0


def load_data(folders) -> dict:
    """Stack the shards of comma-separated folders."""
    parts = {k: [] for k in ("rgb", "facing", "visible", "gt")}
    meta = []
    for folder in str(folders).split(","):
        for f in sorted(Path(folder).glob("shard_*.npz")):
            with np.load(f) as d:
                for k, chunks in parts.items():
                    chunks.append(d[k])
                meta += json.loads(str(d["meta"]))
    if not meta:
        raise SystemExit(f"no shards in {folders}")
    return {**{k: np.concatenate(v) for k, v in parts.items()}, "meta": meta}


def inputs(data: dict, idx) -> np.ndarray:
    """(B, 8, H, W) float32 network inputs of samples ``idx``."""
    from avatar.face.detail import Unwrapped, detail_domain, network_input

    dom = detail_domain()
    valid = dom.table(0).valid
    return np.stack([network_input(Unwrapped(rgb=data["rgb"][i],
                                             facing=data["facing"][i].astype(np.float32) / 255,
                                             visible=data["visible"][i], valid=valid,
                                             px_per_texel=1.0), dom) for i in idx])


def evaluate(net, data: dict, x_all: np.ndarray, batch: int = 8) -> dict:
    """Mean absolute error (mm) on the valid texels: network, zero map; with and without
    detail."""
    import torch

    from avatar.face.detail import detail_domain

    valid = torch.from_numpy(detail_domain().table(2).valid)
    errs, zeros, has = [], [], []
    net.eval()
    with torch.no_grad():
        for s in range(0, len(x_all), batch):
            x = torch.from_numpy(x_all[s:s + batch])
            gt = torch.from_numpy(data["gt"][s:s + batch].astype(np.float32))
            p = net(x)[:, 0]
            errs += [float((p[i] - gt[i]).abs()[valid].mean()) for i in range(len(x))]
            zeros += [float(gt[i].abs()[valid].mean()) for i in range(len(x))]
    has = np.array([m["pores"] > 0 or m["wrinkles"] > 0 for m in data["meta"]])
    errs, zeros = np.array(errs), np.array(zeros)
    out = {"mae_mm": float(errs.mean()), "zero_mae_mm": float(zeros.mean())}
    for name, sel in (("detail", has), ("none", ~has)):
        if sel.any():
            out[name] = {"mae_mm": float(errs[sel].mean()), "zero_mae_mm": float(zeros[sel].mean()),
                         "n": int(sel.sum())}
    return out


def train(args) -> int:
    import torch

    from avatar.models.training import start_run
    from avatar.face.detail import detail_domain
    from avatar.models.face_detail import DetailConfig, DetailUNet

    rng, out = start_run(args.seed, args.threads, args.out)
    data = load_data(args.data)
    val = load_data(args.val) if args.val else None
    dom = detail_domain()
    print(f"{len(data['meta'])} training maps", flush=True)
    x_all = inputs(data, range(len(data["meta"])))
    gt_all = data["gt"].astype(np.float32)
    xv = inputs(val, range(len(val["meta"]))) if val else None
    valid = dom.table(2).valid
    cfg = DetailConfig(width=dom.width, height=dom.height, widths=tuple(args.widths),
                       max_mm=args.max_mm)
    net = DetailUNet(cfg)
    params = sum(p.numel() for p in net.parameters())
    print(f"{params} parameters", flush=True)
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    budget = 60 * args.minutes
    # Crops of the map that contain the island (valid texels), size args.crop.
    ys, xs = np.nonzero(valid)
    c = args.crop
    t0 = time.perf_counter()
    step, log, history = 0, [], []
    lr_drop = False
    best = None
    while time.perf_counter() - t0 < budget:
        net.train()
        idx = rng.integers(0, len(x_all), args.batch)
        # One crop window per batch (the prior is sliced to it), centred on an island texel.
        j = rng.integers(len(ys))
        y0 = int(np.clip(ys[j] - c // 2, 0, dom.height - c))
        x0 = int(np.clip(xs[j] - c // 2, 0, dom.width - c))
        x = torch.from_numpy(np.ascontiguousarray(x_all[idx, :, y0:y0 + c, x0:x0 + c]))
        g = torch.from_numpy(np.ascontiguousarray(gt_all[idx, y0:y0 + c, x0:x0 + c]))
        m = torch.from_numpy(np.ascontiguousarray(
            np.broadcast_to(valid[y0:y0 + c, x0:x0 + c], (args.batch, c, c))))
        p = net(x, y0, x0)[:, 0]
        diff = (p - g).abs()
        loss = diff[m].mean()
        if args.grad_weight > 0:  # L1 of the finite differences (sharp creases)
            gx = ((p[:, :, 1:] - p[:, :, :-1]) - (g[:, :, 1:] - g[:, :, :-1])).abs()
            gy = ((p[:, 1:] - p[:, :-1]) - (g[:, 1:] - g[:, :-1])).abs()
            mx, my = m[:, :, 1:] & m[:, :, :-1], m[:, 1:] & m[:, :-1]
            loss = loss + args.grad_weight * (gx[mx].mean() + gy[my].mean())
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        log.append(float(loss.detach()))
        if not lr_drop and time.perf_counter() - t0 > 0.8 * budget:
            for gparam in opt.param_groups:
                gparam["lr"] = args.lr * 0.2
            lr_drop = True
        if step % 200 == 0:
            msg = {"step": step, "seconds": round(time.perf_counter() - t0, 1),
                   "loss": float(np.mean(log[-200:]))}
            history.append(msg)
            print(json.dumps(msg), flush=True)
            torch.save({"config": cfg.to_dict(), "state": net.state_dict(), "step": step},
                       out / "checkpoint.pt")
        if val and step % args.val_every == 0:
            score = evaluate(net, val, xv)
            history.append({"step": step, "val": score})
            print(json.dumps(history[-1]), flush=True)
            if best is None or score["mae_mm"] < best[0]:
                best = (score["mae_mm"], step)
                torch.save({"config": cfg.to_dict(), "state": net.state_dict(), "step": step},
                           out / "best.pt")
    seconds = time.perf_counter() - t0
    torch.save({"config": cfg.to_dict(), "state": net.state_dict(), "step": step},
               out / "checkpoint.pt")
    if best is not None and val:
        final = evaluate(net, val, xv)["mae_mm"]
        if best[0] < final:  # keep the best validation checkpoint as the run's result
            ck = torch.load(out / "best.pt", map_location="cpu")
            net.load_state_dict(ck["state"])
            torch.save(ck, out / "checkpoint.pt")
            print(f"best validation at step {best[1]} ({best[0]:.5f} < {final:.5f} mm)")
    sub = rng.choice(len(x_all), min(60, len(x_all)), replace=False)
    sub_data = {"gt": data["gt"][sub], "meta": [data["meta"][i] for i in sub]}
    metrics = {"steps": step, "seconds": seconds, "parameters": params,
               "checkpoint_step": int(torch.load(out / "checkpoint.pt")["step"]),
               "train_subset": evaluate(net, sub_data, x_all[sub])}
    if val:
        metrics["val"] = evaluate(net, val, xv)
    meta_files = []
    for folder in str(args.data).split(","):
        mp = Path(folder) / "meta.json"
        if mp.exists():
            meta_files.append(json.loads(mp.read_text()))
    run = {"config": cfg.to_dict(), "metrics": metrics, "history": history,
           "training": {"seed": args.seed, "val_every": args.val_every, "batch": args.batch, "crop": args.crop, "lr": args.lr,
                        "grad_weight": args.grad_weight, "minutes": args.minutes,
                        "threads": args.threads, "samples": len(data["meta"]),
                        "data_meta": meta_files, "steps": step},
           "command": "python " + " ".join(sys.argv)}
    (out / "run.json").write_text(json.dumps(run, indent=2))
    print(json.dumps(metrics, indent=2))
    return 0


def export(args) -> int:
    import hashlib

    import torch

    from avatar.models.face_detail import DetailConfig, DetailUNet, export_onnx

    run_dir = Path(args.run)
    ck = torch.load(run_dir / "checkpoint.pt", map_location="cpu")
    run = json.loads((run_dir / "run.json").read_text())
    net = DetailUNet(DetailConfig.from_dict(ck["config"]))
    net.load_state_dict(ck["state"])
    net.eval()
    weights = ROOT / "models" / "weights"
    weights.mkdir(parents=True, exist_ok=True)
    onnx_path, pt_path = weights / f"{args.name}.onnx", weights / f"{args.name}.pt"
    export_onnx(net, onnx_path)
    torch.save({"config": ck["config"], "state": net.state_dict()}, pt_path)

    def entry(path: Path) -> dict:
        return {"file": f"weights/{path.name}",
                "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
                "bytes": path.stat().st_size}

    reg_path = ROOT / "models" / "registry.json"
    registry = json.loads(reg_path.read_text()) if reg_path.exists() else {}  # others' entries kept
    registry[args.name] = {
        "kind": "face_detail",
        "description": "UV displacement map of the face's fine detail (DECA-style detail branch)",
        "files": {"onnx": entry(onnx_path), "torch": entry(pt_path)},
        "config": ck["config"],
        "preprocessing": "avatar.face.detail.network_input of avatar.face.detail.unwrap "
                         "(7 channels, map width x height, output mm along the coarse normal)",
        "training": run["training"],
        "metrics": run["metrics"],
        "command": run["command"],
    }
    reg_path.write_text(json.dumps(registry, indent=2) + "\n")
    print(json.dumps(registry[args.name]["files"], indent=2))
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("prepare", help="training maps from synthetic heads")
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=400000)
    p.add_argument("--count", type=int, default=None, help="stop after this many samples")
    p.add_argument("--minutes", type=float, default=None, help="stop after this wall time")
    p.add_argument("--large", type=float, default=0.25, help="fraction rendered at 448 px")
    t = sub.add_parser("train", help="train the network")
    t.add_argument("--data", required=True, help="comma-separated prepared folders")
    t.add_argument("--val", default=None)
    t.add_argument("--out", required=True)
    t.add_argument("--minutes", type=float, default=28.0)
    t.add_argument("--batch", type=int, default=8)
    t.add_argument("--crop", type=int, default=128)
    t.add_argument("--lr", type=float, default=2e-3)
    t.add_argument("--grad-weight", type=float, default=0.0)
    t.add_argument("--val-every", type=int, default=500)
    t.add_argument("--widths", type=int, nargs="+", default=[16, 32, 48, 64])
    t.add_argument("--max-mm", type=float, default=2.0)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=1)
    e = sub.add_parser("export", help="ONNX export and registry entry")
    e.add_argument("--run", required=True)
    e.add_argument("--name", default="face_detail")
    args = parser.parse_args()
    return {"prepare": prepare, "train": train, "export": export}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())

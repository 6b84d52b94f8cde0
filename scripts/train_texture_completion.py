"""A learned texture completion, trained on synthetic people, to compare with the rules.

Data (``make``): for each seed a synthetic clothed person (:mod:`avatar.synth.people`) is
rendered; its surface is approximated by the posed body moved out by its garment offsets (the
body model's topology and UVs, as the avatar's surface carries them); the texture stage bakes
that surface from the render (``bake_texture(parts=True)``: the photo's colours, the seen
weight and the rules' completion at 256 x 256), and the target is the colour of the clothed
surface's nearest point (its albedo, times the photo's per-channel gain on the well-seen
texels so that it matches the photo's exposure). Stored as one ``.npz`` per person.

Training (``train``): a small U-Net in UV space, inputs the rules' completion, the photo's
colours times their weight, the weight, the coverage and the texel's (u, v); output a
residual on the completion; L1 on the texels the photo shows badly (weight < 1), weighted by
1 - weight. Reports the held-out L1 of the rules and of the network on those texels.

    python scripts/train_texture_completion.py make DIR --seeds 7000:7300
    python scripts/train_texture_completion.py train DIR --out MODEL.pt [--epochs 40]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

SIZE = 256


def make(out: Path, seeds: range) -> None:
    import dataclasses

    from scipy.spatial import cKDTree

    from avatar.body.model import load_body_model
    from avatar.config import TextureConfig
    from avatar.geometry.camera import Camera
    from avatar.geometry.mesh import vertex_normals
    from avatar.synth.people import clothed_mesh, render_sample, sample_person
    from avatar.stages.texture import bake_texture

    model = load_body_model()
    out.mkdir(parents=True, exist_ok=True)
    config = dataclasses.replace(TextureConfig(), size=SIZE)
    part = model.vertex_bone[model.faces[:, 0]]
    for seed in seeds:
        path = out / f"{seed}.npz"
        if path.exists():
            continue
        t = time.perf_counter()
        person = clothed_mesh(sample_person(seed), model, resolution=128)
        sample = render_sample(person, seed, size=512)
        cam = sample.camera
        if cam.kind != "ortho":
            continue
        camera = Camera(cam.scale, cam.cx, cam.cy, cam.width, cam.height)
        body = person.body_vertices.astype(np.float64)
        surface = body + person.offsets[:, None] * vertex_normals(body, person.body_faces)
        tex = bake_texture(sample.rgb, sample.mask, surface.astype(np.float32), model.faces,
                           model.uv, model.face_uv, part, camera, part_labels=model.bone_labels,
                           config=config, parts=True)
        layers = tex.layers
        covered = layers["covered"][..., 0] > 0
        _, idx = cKDTree(person.vertices).query(layers["points"][covered])
        albedo = np.zeros((SIZE, SIZE, 3), np.float32)
        albedo[covered] = person.colors[idx]
        good = covered & (layers["weight"][..., 0] > 0.8)
        gain = np.ones(3, np.float32)
        if good.sum() > 50:
            gain = (np.median(layers["photo"][good], axis=0)
                    / np.maximum(np.median(albedo[good], axis=0), 1.0)).astype(np.float32)
        target = np.clip(albedo * np.clip(gain, 0.5, 2.0), 0, 255)
        np.savez_compressed(path, photo=layers["photo"].astype(np.uint8),
                            weight=(255 * layers["weight"][..., 0]).astype(np.uint8),
                            fill=np.clip(layers["fill"], 0, 255).astype(np.uint8),
                            covered=covered, target=target.astype(np.uint8))
        print(f"{seed}: {time.perf_counter() - t:.1f} s", flush=True)


def _inputs(photo, weight, fill, covered):
    """(B, 10, S, S) float32 network inputs from uint8 layers (B, S, S, [3])."""
    b = photo.shape[0]
    w = weight[..., None] / 255.0
    yy, xx = np.mgrid[0:SIZE, 0:SIZE] / (SIZE - 1.0)
    coords = np.broadcast_to(np.stack((xx, yy), -1), (b, SIZE, SIZE, 2))
    x = np.concatenate((fill / 255.0, photo / 255.0 * w, w, covered[..., None], coords), -1)
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2), np.float32)


def _net():
    import torch
    from torch import nn

    def block(i, o):
        return nn.Sequential(nn.Conv2d(i, o, 3, padding=1), nn.ReLU(inplace=True),
                             nn.Conv2d(o, o, 3, padding=1), nn.ReLU(inplace=True))

    class UNet(nn.Module):
        def __init__(self):
            super().__init__()
            ch = (16, 32, 48, 64)
            self.down = nn.ModuleList([block(10, ch[0]), block(ch[0], ch[1]),
                                       block(ch[1], ch[2]), block(ch[2], ch[3])])
            self.up = nn.ModuleList([block(ch[3] + ch[2], ch[2]), block(ch[2] + ch[1], ch[1]),
                                     block(ch[1] + ch[0], ch[0])])
            self.head = nn.Conv2d(ch[0], 3, 1)

        def forward(self, x):
            skips = []
            for i, d in enumerate(self.down):
                x = d(x)
                if i < len(self.down) - 1:
                    skips.append(x)
                    x = nn.functional.max_pool2d(x, 2)
            for u in self.up:
                x = nn.functional.interpolate(x, scale_factor=2, mode="nearest")
                x = u(torch.cat((x, skips.pop()), 1))
            return self.head(x)

    return UNet()


def _load(paths):
    data = [np.load(p) for p in paths]
    return {k: np.stack([d[k] for d in data]) for k in ("photo", "weight", "fill", "covered",
                                                        "target")}


def _errors(d, residual=None):
    """Mean L1 (0..1) of the completed texture on the texels weighted by 1 - weight."""
    w = d["weight"][..., None] / 255.0
    fill = d["fill"] / 255.0 + (0 if residual is None else residual)
    pred = w * d["photo"] / 255.0 + (1 - w) * fill
    err = np.abs(pred - d["target"] / 255.0).mean(-1)
    m = d["covered"] * (1 - w[..., 0])
    return float((err * m).sum() / m.sum())


def train(data: Path, out: Path, epochs: int, seed: int = 0) -> dict:
    import torch

    torch.manual_seed(seed)
    torch.set_num_threads(2)
    paths = sorted(data.glob("*.npz"))
    rng = np.random.default_rng(seed)
    rng.shuffle(paths)
    n_val = max(4, len(paths) // 8)
    val, tr = _load(paths[:n_val]), _load(paths[n_val:])
    x_tr = torch.from_numpy(_inputs(tr["photo"], tr["weight"], tr["fill"], tr["covered"]))
    y_tr = torch.from_numpy(((tr["target"] - tr["fill"].astype(np.float32)) / 255.0)
                            .transpose(0, 3, 1, 2).astype(np.float32))
    m_tr = torch.from_numpy((tr["covered"] * (1 - tr["weight"] / 255.0))[:, None]
                            .astype(np.float32))
    x_val = torch.from_numpy(_inputs(val["photo"], val["weight"], val["fill"], val["covered"]))
    net = _net()
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs)
    batch = 8
    log = []
    t0 = time.perf_counter()
    for epoch in range(epochs):
        net.train()
        order = torch.randperm(len(x_tr))
        total = 0.0
        for i in range(0, len(order), batch):
            idx = order[i:i + batch]
            pred = net(x_tr[idx])
            loss = ((pred - y_tr[idx]).abs().mean(1, keepdim=True) * m_tr[idx]).sum() / \
                m_tr[idx].sum().clamp_min(1)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss) * len(idx)
        sched.step()
        net.eval()
        with torch.no_grad():
            res = net(x_val).numpy().transpose(0, 2, 3, 1)
        entry = {"epoch": epoch, "train_l1": total / len(x_tr), "val_rules": _errors(val),
                 "val_network": _errors(val, res), "seconds": time.perf_counter() - t0}
        log.append(entry)
        print(json.dumps(entry), flush=True)
    torch.save(net.state_dict(), out)
    return {"train": len(x_tr), "val": len(x_val), "log": log}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make")
    m.add_argument("dir", type=Path)
    m.add_argument("--seeds", default="7000:7300")
    t = sub.add_parser("train")
    t.add_argument("dir", type=Path)
    t.add_argument("--out", type=Path, required=True)
    t.add_argument("--epochs", type=int, default=40)
    args = parser.parse_args(argv)
    if args.cmd == "make":
        a, b = (int(x) for x in args.seeds.split(":"))
        make(args.dir, range(a, b))
    else:
        result = train(args.dir, args.out, args.epochs)
        args.out.with_suffix(".json").write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

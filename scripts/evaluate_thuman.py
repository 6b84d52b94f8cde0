"""Evaluate avatars on THuman2.0-layout scans: Chamfer, P2S, normal error (the ICON protocol).

For every subject of ``DATA/all.txt`` (``DATA/scans/<id>/<id>.obj``), the scan is scaled to
1.8 m and centred, rendered orthographically at 512x512 from each view angle about +Y, and
each render is built with ``avatar.build``. The prediction is brought into the scan's frame
through the pixels (pixel-aligned, no fitting: x and y through both cameras, depth by the
mean depth, since an orthographic photo fixes none), then scored against the scan:

* P2S: 1,000 area samples on the scan, mean distance to the prediction; Chamfer: the mean of
  P2S and the reverse. In true cm and in ICON units (x100 in the 1.8 m space; here the same,
  since the scan is scaled to 1.8 m). Also after rigid ICP, for papers that align first.
* Normal: normal maps of both at 0/90/180/270 degrees, 512x512, colour (n+1)/2, mean squared
  difference over all pixels, summed over the four views.
* F-score at 1 cm.

Methods, all on the same body fit of each view: ``avatar`` (the chosen preset's build, with
the body network when one is installed), ``network-no-body`` (the body network trained without
body-relative features, when ``<network>_nobody`` is installed), ``fit+offsets`` (the fitted body
with its silhouette offsets: the avatar without a body network), ``fitted-body`` (the naked
fitted Anny body), and two references that need no photo: ``gt-mc`` (the scan itself through
marching cubes at ``--mc-resolution``: the discretisation floor) and, where
``DATA/fits/<id>/body.obj`` exists, ``gt-body`` (the true naked body under the clothes: what a
perfect body-only fit could reach).

Writes ``OUT/subjects/<id>.json`` (resumable: done subjects are skipped), ``OUT/results.csv``,
``OUT/report.md`` and ``OUT/report.png``, with provenance (git revision, config, weights).

    python scripts/evaluate_thuman.py DATA [--views 0,120,240] [--limit N] [--preset balanced]
        [--out DIR] [--jobs 2]
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from avatar.eval.provenance import git_revision
from avatar.eval.thuman import (load_scan,
                                marching_cubes_reference, render_view, rotation_y, score,
                                to_scan_frame)

ROOT = Path(__file__).resolve().parents[1]


def evaluate_subject(data: Path, sid: str, views, config, mc_resolution: int) -> dict:
    import avatar

    t0 = time.perf_counter()
    v, f, colours, scale = load_scan(data / "scans" / sid / f"{sid}.obj")
    result = {"id": sid, "scan_scale": scale, "views": {}, "references": {}}
    body = data / "fits" / sid / "body.obj"
    if body.exists():
        import trimesh

        bm = trimesh.load(body, force="mesh", process=True)
        scan_raw = trimesh.load(data / "scans" / sid / f"{sid}.obj", force="mesh", process=False)
        lo, hi = scan_raw.vertices.min(axis=0), scan_raw.vertices.max(axis=0)
        bv = (np.asarray(bm.vertices) - (lo + hi) / 2) * scale
        result["references"]["gt-body"] = score(bv, np.asarray(bm.faces), v, f, seed=0)
    t = time.perf_counter()
    mv, mf = marching_cubes_reference(v, f, mc_resolution)
    result["references"]["gt-mc"] = dict(score(mv, mf, v, f, seed=0),
                                         seconds=time.perf_counter() - t)
    from avatar.body.model import load_body_model

    faces = load_body_model().faces
    baseline = _baseline_network(config)
    for angle in views:
        rgba = render_view(v, f, colours, angle, seed=int(angle))
        gt_rot = v @ rotation_y(angle).T
        per_method = {}
        t = time.perf_counter()
        try:
            built = avatar.build(rgba, None, config, name=sid)
        except avatar.errors.AvatarError as exc:
            result["views"][str(int(angle))] = {"avatar": {"error": f"{type(exc).__name__}: {exc}"}}
            continue
        seconds = time.perf_counter() - t
        camera = built.report["fit"]["camera"]
        fit = built.fit
        # One fit, every method: the build's avatar, the fit alone, and the baseline network.
        candidates = {"avatar": (built.mesh.vertices, built.mesh.faces, seconds),
                      "fit+offsets": (fit.vertices, faces, None),
                      "fitted-body": (fit.body_vertices, faces, None)}
        if baseline is not None:
            from avatar.stages.bodynet import reconstruct_body

            t = time.perf_counter()
            try:
                surf = reconstruct_body(baseline, rgba[..., :3], built.mask, fit.camera,
                                        fit.body_vertices, faces, config.body_network)
                candidates["network-no-body"] = (surf.vertices, surf.faces,
                                                 time.perf_counter() - t)
            except avatar.errors.AvatarError as exc:
                per_method["network-no-body"] = {"error": f"{type(exc).__name__}: {exc}"}
        for method, (mv, mf, secs) in candidates.items():
            pv = to_scan_frame(np.asarray(mv, np.float64), camera, angle, gt_rot)
            per_method[method] = dict(score(pv, mf, v, f, seed=int(angle)), seconds=secs)
        per_method["avatar"]["silhouette_iou"] = built.report["verify"]["silhouette_iou"]
        per_method["avatar"]["body_network"] = built.report.get("body_network")
        result["views"][str(int(angle))] = per_method
    result["seconds"] = time.perf_counter() - t0
    return result


def _baseline_network(config):
    """The body network trained without body features (``<name>_nobody``), when installed."""
    from avatar.stages.bodynet import available_networks, load_body_network

    name = f"{config.body_network.network}_nobody"
    if name not in available_networks():
        return None
    return load_body_network(name, config.body_network.threads)


def _worker(args):
    data, sid, views, config_dict, mc_resolution, out_dir, threads = args
    import torch

    from avatar.config import config_from_dict

    torch.set_num_threads(threads)
    res = evaluate_subject(Path(data), sid, views, config_from_dict(config_dict), mc_resolution)
    target = Path(out_dir) / "subjects" / f"{sid}.json"
    tmp = target.with_suffix(".json.part")
    tmp.write_text(json.dumps(res, indent=1))
    os.replace(tmp, target)
    return sid, res["seconds"]


METRICS = ("chamfer_icon", "p2s_icon", "normal", "fscore", "chamfer_icon_icp", "p2s_icon_icp")


def summarise(out: Path, ids, provenance: dict) -> dict:
    rows, per_method = [], {}
    for sid in ids:
        path = out / "subjects" / f"{sid}.json"
        if not path.exists():
            continue
        res = json.loads(path.read_text())
        for name, m in res["references"].items():
            rows.append({"id": sid, "view": "-", "method": name, **{k: m.get(k) for k in METRICS},
                         "seconds": m.get("seconds")})
        for view, methods in res["views"].items():
            for name, m in methods.items():
                rows.append({"id": sid, "view": view, "method": name,
                             **{k: m.get(k) for k in METRICS}, "seconds": m.get("seconds"),
                             "error": m.get("error")})
    for r in rows:
        per_method.setdefault(r["method"], []).append(r)
    with open(out / "results.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=["id", "view", "method", *METRICS, "seconds", "error"])
        writer.writeheader()
        for r in rows:
            writer.writerow({k: r.get(k) for k in writer.fieldnames})
    table = {}
    for name, rs in per_method.items():
        good = [r for r in rs if r.get("chamfer_icon") is not None]
        table[name] = {"n": len(good), "failed": len(rs) - len(good)}
        for k in (*METRICS, "seconds"):
            vals = [r[k] for r in good if r.get(k) is not None]
            table[name][k] = float(np.mean(vals)) if vals else None
    order = [m for m in ("avatar", "network-no-body", "fit+offsets", "fitted-body", "gt-body",
                         "gt-mc") if m in table]
    lines = ["# THuman-layout evaluation", "",
             f"Data: `{provenance['data']}`, {len(ids)} subjects, views {provenance['views']}, "
             f"preset `{provenance['preset']}`; git {provenance['git']}; {provenance['date']}.",
             "", "Command: `" + provenance["command"] + "`", "",
             "Units: Chamfer and P2S in ICON units (cm with the subject scaled to 1.8 m); normal: "
             "the ICON normal error summed over 4 views; F-score at 1 cm. `_icp`: after rigid ICP.",
             "", "| method | n | failed | Chamfer | P2S | Normal | F@1cm | Chamfer (ICP) | P2S (ICP) | s / build |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name in order:
        t = table[name]
        fmt = lambda x, p=3: "-" if x is None else f"{x:.{p}f}"  # noqa: E731
        lines.append(f"| {name} | {t['n']} | {t['failed']} | {fmt(t['chamfer_icon'])} | "
                     f"{fmt(t['p2s_icon'])} | {fmt(t['normal'], 4)} | {fmt(t['fscore'])} | "
                     f"{fmt(t['chamfer_icon_icp'])} | {fmt(t['p2s_icon_icp'])} | {fmt(t['seconds'], 2)} |")
    lines += ["", "Methods: `avatar`: the full build (with the body network when installed); "
              "`network-no-body`: the same network architecture trained without the body-relative "
              "features, on the same fit; `fit+offsets`: the fitted body with its silhouette "
              "offsets (the avatar without a body network); `fitted-body`: the naked fitted Anny "
              "body; `gt-body`: the true body under the clothes "
              "(no photo involved: the best a body-only method could do); `gt-mc`: the scan "
              "itself through marching cubes (the discretisation floor).", "",
              "Provenance: " + json.dumps({k: provenance[k] for k in ("config_sha256", "weights",
                                                                      "python", "machine")})]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    _plot(table, order, out / "report.png")
    return table


def _plot(table: dict, order, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    for ax, key, label in zip(axes, ("chamfer_icon", "p2s_icon", "normal"),
                              ("Chamfer (ICON cm)", "P2S (ICON cm)", "Normal error")):
        vals = [table[m][key] or 0.0 for m in order]
        ax.bar(order, vals, color=["#d9534f", "#9b59b6", "#f0ad4e", "#e67e22", "#5bc0de",
                                   "#5cb85c"][:len(order)])
        ax.set_title(label)
        ax.tick_params(axis="x", rotation=20)
        for i, val in enumerate(vals):
            ax.text(i, val, f"{val:.2f}", ha="center", va="bottom", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", type=Path)
    parser.add_argument("--views", default="0,120,240")
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument("--preset", default="balanced")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--mc-resolution", type=int, default=256)
    args = parser.parse_args()
    from avatar.batch import config_sha256
    from avatar.config import preset

    ids = [line.strip() for line in (args.data / "all.txt").read_text().splitlines() if line.strip()]
    ids = ids[: args.limit] if args.limit else ids
    views = [float(x) for x in args.views.split(",")]
    out = args.out or (args.data / "evaluation")
    (out / "subjects").mkdir(parents=True, exist_ok=True)
    config = preset(args.preset, render=dataclasses.replace(preset(args.preset).render, enabled=False))
    todo = [sid for sid in ids if not (out / "subjects" / f"{sid}.json").exists()]
    print(f"{len(ids)} subjects, {len(ids) - len(todo)} already done, {len(todo)} to go", flush=True)
    threads = max(1, (os.cpu_count() or 1) // max(1, args.jobs))
    tasks = [(str(args.data), sid, views, config.to_dict(), args.mc_resolution, str(out), threads)
             for sid in todo]
    start = time.perf_counter()
    if args.jobs > 1 and tasks:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
            for k, (sid, secs) in enumerate(pool.imap_unordered(_worker, tasks), 1):
                eta = (time.perf_counter() - start) / k * (len(tasks) - k)
                print(f"[{k}/{len(tasks)}] {sid} {secs:.0f} s  ETA {eta / 60:.1f} min", flush=True)
    else:
        for k, task in enumerate(tasks, 1):
            sid, secs = _worker(task)
            eta = (time.perf_counter() - start) / k * (len(tasks) - k)
            print(f"[{k}/{len(tasks)}] {sid} {secs:.0f} s  ETA {eta / 60:.1f} min", flush=True)
    weights = sorted((ROOT / "models").glob("weights/*"))
    provenance = {
        "data": str(args.data), "views": args.views, "preset": args.preset, "git": git_revision(),
        "date": time.strftime("%Y-%m-%d"), "config_sha256": config_sha256(config),
        "weights": {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in weights},
        "python": platform.python_version(), "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
        "command": "python scripts/evaluate_thuman.py " + " ".join(sys.argv[1:]),
    }
    table = summarise(out, ids, provenance)
    (out / "summary.json").write_text(json.dumps({"provenance": provenance, "table": table}, indent=2))
    print((out / "report.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())

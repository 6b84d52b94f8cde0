"""The body stage's speed: octree extraction against the dense grid of the same network.

For each subject of a THuman-layout set (view 0), the photo is built once (``avatar.build``,
the chosen preset) to get the body fit; then the body stage (encode + body field + grid +
marching cubes + cleanup) runs on that fit with

* ``octree``: the preset's coarse-to-fine evaluation, silhouette skip on (what ``build`` does);
* ``dense+mask``: every grid point inside the silhouette's extrusion;
* ``dense``: every grid point (the reference procedure of PIFu-style methods);

all at the same resolution, so their surfaces and Chamfer errors can be compared directly.
Prints a table and writes ``OUT/body_stage.json``.

    python scripts/benchmark_body.py DATA [--limit 5] [--preset balanced] [--out benchmarks/body]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", type=Path)
    parser.add_argument("--limit", type=int, default=5)
    parser.add_argument("--preset", default="balanced")
    parser.add_argument("--modes", default="octree,dense+mask,dense")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "body")
    args = parser.parse_args()
    import avatar
    from avatar.body.model import load_body_model
    from avatar.stages.bodynet import load_body_network, reconstruct_body
    from avatar.config import preset
    from avatar.eval.provenance import git_revision
    from avatar.eval.thuman import load_scan, render_view, rotation_y, score, to_scan_frame

    config = preset(args.preset)
    config = dataclasses.replace(config, render=dataclasses.replace(config.render, enabled=False))
    net_cfg = config.body_network
    modes = {"octree": net_cfg,
             "dense+mask": dataclasses.replace(net_cfg, octree=False),
             "dense": dataclasses.replace(net_cfg, octree=False, skip_outside_mask=False)}
    modes = {k: modes[k] for k in args.modes.split(",")}
    network = load_body_network(net_cfg.network, net_cfg.threads)
    faces = load_body_model().faces
    ids = [s.strip() for s in (args.data / "all.txt").read_text().splitlines() if s.strip()]
    rows = []
    for sid in ids[: args.limit]:
        v, f, colours, _ = load_scan(args.data / "scans" / sid / f"{sid}.obj")
        rgba = render_view(v, f, colours, 0.0, 0)
        built = avatar.build(rgba, None, config, name=sid)
        fit = built.fit
        for mode, cfg in modes.items():
            t = time.perf_counter()
            surf = reconstruct_body(network, rgba[..., :3], built.mask, fit.camera,
                                    fit.body_vertices, faces, cfg)
            wall = time.perf_counter() - t
            pv = to_scan_frame(surf.vertices, built.report["fit"]["camera"], 0.0,
                               v @ rotation_y(0).T, pred_faces=surf.faces, gt_faces=f)
            s = score(pv, surf.faces, v, f, seed=0)
            row = {"id": sid, "mode": mode, "seconds": wall, "queries": surf.queries,
                   "grid_points": surf.grid_points, "faces": len(surf.faces),
                   "chamfer_icon": s["chamfer_icon"], "p2s_icon": s["p2s_icon"],
                   "normal": s["normal"], "steps_s": surf.seconds,
                   "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
            rows.append(row)
            print(json.dumps({k: (round(x, 4) if isinstance(x, float) else x)
                              for k, x in row.items() if k != "steps_s"}), flush=True)
    summary = {}
    for mode in modes:
        rs = [r for r in rows if r["mode"] == mode]
        summary[mode] = {k: float(np.mean([r[k] for r in rs]))
                         for k in ("seconds", "queries", "grid_points", "chamfer_icon", "p2s_icon",
                                   "normal", "faces")}
        summary[mode]["steps_s"] = {k: float(np.mean([r["steps_s"][k] for r in rs]))
                                    for k in rs[0]["steps_s"]}
    base = summary.get("octree")
    lines = ["| mode | s | queries | grid points | Chamfer | P2S | Normal |", "|---|---|---|---|---|---|---|"]
    for mode, m in summary.items():
        lines.append(f"| {mode} | {m['seconds']:.2f} | {m['queries']:,.0f} | {m['grid_points']:,.0f} "
                     f"| {m['chamfer_icon']:.3f} | {m['p2s_icon']:.3f} | {m['normal']:.4f} |")
    if base:
        for mode, m in summary.items():
            if mode != "octree":
                lines.append(f"\n{mode} / octree: {m['queries'] / base['queries']:.1f}x the queries, "
                             f"{m['seconds'] / base['seconds']:.1f}x the time, Chamfer "
                             f"{100 * (m['chamfer_icon'] / base['chamfer_icon'] - 1):+.2f}%")
    text = "\n".join(lines)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "body_stage.json").write_text(json.dumps({
        "preset": args.preset, "resolution": net_cfg.resolution, "git": git_revision(),
        "command": "python scripts/benchmark_body.py " + " ".join(sys.argv[1:]),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "summary": summary, "rows": rows, "table": text}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

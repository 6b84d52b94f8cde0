"""Run time against error, per preset and per switchable stage, on a fixed synthetic set.

Each configuration builds the same renders (THuman-layout subjects, view 0 by default) and is
scored as in ``scripts/evaluate_thuman.py``. Prints a table, writes JSON and a Pareto plot
(time on x, Chamfer on y).

    python scripts/benchmark.py DATA [--limit 10] [--views 0] [--out benchmarks/pareto]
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


def configurations():
    """name -> BuildConfig: the presets, and the stages that can be switched off."""
    from avatar.config import preset

    out = {}
    for name in ("fast", "balanced", "high"):
        base = preset(name)
        base = dataclasses.replace(base, render=dataclasses.replace(base.render, enabled=False))
        out[name] = base
        out[f"{name} -network"] = dataclasses.replace(
            base, body_network=dataclasses.replace(base.body_network, enabled=False))
        out[f"{name} -network -offsets"] = dataclasses.replace(
            out[f"{name} -network"], fit=dataclasses.replace(base.fit, iterations_offsets=0))
        if name == "balanced":  # the dense reference grid of the same network (slow)
            out[f"{name} dense"] = dataclasses.replace(
                base, body_network=dataclasses.replace(base.body_network, octree=False,
                                                       skip_outside_mask=False))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", type=Path)
    parser.add_argument("--limit", type=int, default=10)
    parser.add_argument("--views", default="0")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "pareto")
    args = parser.parse_args()
    import avatar
    from avatar.eval.thuman import load_scan, render_view, rotation_y, score, to_scan_frame

    ids = [s.strip() for s in (args.data / "all.txt").read_text().splitlines() if s.strip()]
    ids = ids[: args.limit]
    views = [float(v) for v in args.views.split(",")]
    cases = []
    for sid in ids:
        v, f, colours, _ = load_scan(args.data / "scans" / sid / f"{sid}.obj")
        for angle in views:
            cases.append((sid, angle, v, f, render_view(v, f, colours, angle, int(angle))))
    configs = configurations()
    avatar.build(cases[0][4], None, configs["fast"])  # load models and caches once
    rows = []
    for name, cfg in configs.items():
        times, errors = [], []
        for sid, angle, v, f, rgba in cases:
            t = time.perf_counter()
            try:
                built = avatar.build(rgba, None, cfg, name=sid)
            except avatar.errors.AvatarError as exc:
                errors.append({"id": sid, "error": str(exc)})
                continue
            times.append(time.perf_counter() - t)
            pv = to_scan_frame(built.mesh.vertices.astype(np.float64),
                               built.report["fit"]["camera"], angle, v @ rotation_y(angle).T,
                               pred_faces=built.mesh.faces, gt_faces=f)
            errors.append(score(pv, built.mesh.faces, v, f, seed=int(angle)))
        ok = [e for e in errors if "error" not in e]
        rows.append({
            "config": name, "builds": len(ok), "failed": len(errors) - len(ok),
            "seconds_mean": float(np.mean(times)) if times else None,
            "chamfer_icon": float(np.mean([e["chamfer_icon"] for e in ok])) if ok else None,
            "p2s_icon": float(np.mean([e["p2s_icon"] for e in ok])) if ok else None,
            "normal": float(np.mean([e["normal"] for e in ok])) if ok else None,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        })
        r = rows[-1]
        print(f"{name:<20} {r['seconds_mean']:6.2f} s  Chamfer {r['chamfer_icon']:.3f}  "
              f"P2S {r['p2s_icon']:.3f}  normal {r['normal']:.4f}  ({r['builds']} builds, "
              f"{r['failed']} failed)", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "benchmark.json").write_text(json.dumps(
        {"data": str(args.data), "subjects": ids, "views": views, "rows": rows,
         "note": "seconds: in-process build after warm-up (models loaded); peak RSS: the "
                 "whole benchmark process so far"}, indent=2))
    _pareto(rows, args.out / "pareto.png")
    print(f"wrote {args.out / 'benchmark.json'} and {args.out / 'pareto.png'}")
    return 0


def _pareto(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for r in rows:
        if r["seconds_mean"] is None:
            continue
        ax.scatter(r["seconds_mean"], r["chamfer_icon"], s=40,
                   marker="o" if "-offsets" not in r["config"] else "x")
        ax.annotate(r["config"], (r["seconds_mean"], r["chamfer_icon"]), fontsize=8,
                    xytext=(4, 4), textcoords="offset points")
    ax.set_xlabel("build time per photo (s, 2-core CPU, models loaded)")
    ax.set_ylabel("Chamfer (ICON units, cm at 1.8 m)")
    ax.set_title("avatar: run time against error")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())

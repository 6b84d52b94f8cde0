"""Benchmark the face detail branch alone: does the predicted detail lower the face error?

On held-out synthetic heads (seeds 410000+, never trained on; ``--with-detail`` heads that carry
fine displacement and ``--without-detail`` heads that carry none), rendered as 224 px
orthographic face crops, the detail network's map is applied to the **ground-truth coarse head**
(the displacement-free surface's original vertices: this isolates the detail branch from the
coarse fit's errors). For the orthographic camera (``u = scale * x + cx``, ``v = -scale * y +
cy``) the render's camera is exactly a :class:`~avatar.face.params.FaceParams` with rotation I,
so the world frame serves as the head frame and :func:`avatar.face.detail.detail_surface` runs as
in the pipeline.

Methods, each the head surface subdivided twice (~1 mm edges, the ground truth's topology):

* ``coarse``: the coarse head, no displacement (:func:`avatar.face.detail.apply_map` with None);
* ``detail``: coarse + the network's map (``detail_surface``);
* ``oracle``: coarse + the true displacement rasterised into the map and sampled back (what
  the UV map's resolution and window allow at best).

Scores: the NoW-style scan-to-mesh error of ``scripts/evaluate_faces.py`` (``score``: landmark
Procrustes with scale, rigid ICP, scan points to mesh, mm; the scan is the true detailed
surface), pooled over heads; and the displacement map's mean absolute error (mm) over the
island's texels, of the prediction and of the zero map. Writes ``benchmarks/faces/detail.json``
and ``benchmarks/faces/detail.md``.

    python scripts/benchmark_face_detail.py [--with-detail 30 --without-detail 10]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _evaluate_faces():
    spec = importlib.util.spec_from_file_location("evaluate_faces",
                                                  ROOT / "scripts" / "evaluate_faces.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def ortho_params(cam):
    """The FaceParams of an orthographic SynthCamera (world frame as head frame)."""
    from avatar.face.params import FaceParams

    z = np.zeros
    return FaceParams(identity=z(1, np.float32), expression=z(52, np.float32),
                      jaw=z(3, np.float32), eyes=z((2, 3), np.float32),
                      rotation=np.eye(3, dtype=np.float32), scale=float(cam.scale),
                      translation=np.array([cam.cx, cam.cy], np.float32),
                      light=z((9, 3), np.float32), albedo=z(3, np.float32))


def pooled(rows: list) -> dict:
    """NoW pooling of per-head scores (histograms of 0.02 mm bins)."""
    n = sum(r["n_points"] for r in rows)
    mean = sum(r["sum_mm"] for r in rows) / n
    std = float(np.sqrt(max(sum(r["sum_sq_mm2"] for r in rows) / n - mean ** 2, 0.0)))
    hist = {}
    for r in rows:
        for b, c in zip(r["hist"]["bins"], r["hist"]["counts"]):
            hist[b] = hist.get(b, 0) + c
    acc, median = 0, None
    for b in sorted(hist):
        acc += hist[b]
        if acc >= n / 2:
            median = (b + 0.5) * 0.02
            break
    return {"median_mm": median, "mean_mm": mean, "std_mm": std,
            "per_head_median_mm": float(np.mean([r["median_mm"] for r in rows])),
            "per_head_mean_mm": float(np.mean([r["mean_mm"] for r in rows])), "heads": len(rows)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--with-detail", type=int, default=30)
    parser.add_argument("--without-detail", type=int, default=10)
    parser.add_argument("--seed", type=int, default=410000)
    parser.add_argument("--network", default="face_detail")
    parser.add_argument("--checkpoint", default=None,
                        help="a training run's checkpoint.pt instead (torch; before export)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--scan-points", type=int, default=10_000)
    parser.add_argument("--crop-radius", type=float, default=0.095)
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "faces"))
    args = parser.parse_args()

    from avatar.face.detail import (
        apply_map,
        detail_domain,
        detail_surface,
        load_detail_network,
        rasterize_vertex_values,
    )
    from avatar.synth.heads import head_mesh, load_head_model, render_head, sample_head

    ev = _evaluate_faces()
    model = load_head_model()
    dom = detail_domain()
    if args.checkpoint:
        import torch

        from avatar.face.detail import TorchDetailNetwork
        from avatar.models.face_detail import DetailConfig, DetailUNet

        torch.set_num_threads(args.threads)
        ck = torch.load(args.checkpoint, map_location="cpu")
        unet = DetailUNet(DetailConfig.from_dict(ck["config"]))
        unet.load_state_dict(ck["state"])
        net = TorchDetailNetwork(unet)
        weights = {"checkpoint": args.checkpoint, "step": ck.get("step")}
    else:
        from avatar.registry import registry

        net = load_detail_network(args.network, threads=args.threads)
        weights = {"network": args.network,
                   "sha256": registry()[args.network]["files"]["onnx"]["sha256"]}
    valid = dom.table(2).valid
    want = {True: args.with_detail, False: args.without_detail}
    got = {True: 0, False: 0}
    seed = args.seed
    heads, latency = [], []
    while got[True] < want[True] or got[False] < want[False]:
        spec = sample_head(seed)
        has = spec.pores > 0 or spec.wrinkles > 0
        seed += 1
        if got[has] >= want[has]:
            continue
        got[has] += 1
        head = head_mesh(spec, model, levels=2)
        sample = render_head(head, spec.seed, size=224, camera="ortho")
        coarse = head.base_vertices[:dom.num_head_vertices].astype(np.float64)
        params = ortho_params(sample.camera)
        t = time.perf_counter()
        detailed = detail_surface(net, sample.rgb, params, coarse, levels=2)
        latency.append(time.perf_counter() - t)
        gt_map, _ = rasterize_vertex_values(head.displacement.astype(np.float64) * 1e3, 2, dom)
        surfaces = {"coarse": apply_map(coarse, None, 2), "detail": detailed,
                    "oracle": apply_map(coarse, gt_map, 2)}
        scan_v, _ = head.scan(detail=True)
        points = ev._scan_points(scan_v, args.scan_points, spec.seed)
        gt_lm = head.landmarks_3d.astype(np.float64)
        lm = head.landmark_vertices
        scan_idx = np.unique(head.faces[head.scan_faces])  # the scanned vertices
        row = {"seed": spec.seed, "detail": has, "pores_mm": spec.pores * 1e3,
               "wrinkles_mm": spec.wrinkles * 1e3,
               "map_mae_mm": float(np.abs(detailed.displacement_map - gt_map)[valid].mean()),
               "zero_map_mae_mm": float(np.abs(gt_map)[valid].mean()),
               "vertex_mae_mm": float(np.abs(detailed.displacement - head.displacement)[
                   scan_idx].mean() * 1e3),
               "vertex_zero_mae_mm": float(np.abs(head.displacement)[scan_idx].mean() * 1e3),
               "seconds": latency[-1], "methods": {}}
        for name, s in surfaces.items():
            v = s.vertices.astype(np.float64)
            row["methods"][name] = ev.score(v, s.faces, v[lm], points, gt_lm, args.crop_radius)
        heads.append(row)
        print(f"{spec.seed} detail={has} " + " ".join(
            f"{k} {m['mean_mm']:.4f}" for k, m in row["methods"].items())
            + f" map {row['map_mae_mm']:.4f}/{row['zero_map_mae_mm']:.4f}", flush=True)
    summary = {}
    for group, sel in (("with_detail", True), ("without_detail", False)):
        rows = [h for h in heads if h["detail"] == sel]
        if not rows:
            continue
        summary[group] = {
            "heads": len(rows),
            "methods": {k: pooled([h["methods"][k] for h in rows]) for k in rows[0]["methods"]},
            "map_mae_mm": float(np.mean([h["map_mae_mm"] for h in rows])),
            "zero_map_mae_mm": float(np.mean([h["zero_map_mae_mm"] for h in rows])),
            "vertex_mae_mm": float(np.mean([h["vertex_mae_mm"] for h in rows])),
            "vertex_zero_mae_mm": float(np.mean([h["vertex_zero_mae_mm"] for h in rows])),
            "improved_heads": int(sum(h["methods"]["detail"]["mean_mm"]
                                      < h["methods"]["coarse"]["mean_mm"] for h in rows))}
    rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                         capture_output=True, text=True, check=False).stdout.strip()
    result = {"summary": summary, "heads": heads,
              "latency_s": {"median": float(np.median(latency)), "mean": float(np.mean(latency)),
                            "threads": args.threads},
              "provenance": {"git": rev, **weights,
                             "seeds": f"{args.seed}..{seed - 1} (the first {args.with_detail} with "
                                      f"and {args.without_detail} without detail)",
                             "render": "224 px, orthographic, crop drawn from the seed",
                             "scan_points": args.scan_points, "crop_radius_m": args.crop_radius,
                             "command": "python " + " ".join(sys.argv)}}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "detail.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = ["# Face detail branch (detail displacement) on held-out synthetic heads", "",
             ("The network's displacement applied to the ground-truth coarse head (isolates the "
              "detail branch); 224 px orthographic crops; NoW-style scan-to-mesh error (mm, "
              "pooled over heads: mean / std; the pooled median's 0.02 mm bins are too coarse "
              "here, so the mean of the per-head medians instead) and the displacement error (mm, "
              "mean "
              "absolute) on the UV map's island texels and on the scan's vertices."), "",
             "| heads | method | mean | std | per-head median | per-head mean |",
             "|---|---|---|---|---|---|"]
    for group, s in summary.items():
        for k, m in s["methods"].items():
            lines.append(f"| {group.replace('_', ' ')} ({s['heads']}) | {k} | "
                         f"{m['mean_mm']:.4f} | {m['std_mm']:.4f} | "
                         f"{m['per_head_median_mm']:.4f} | {m['per_head_mean_mm']:.4f} |")
    lines += ["", ("| heads | map MAE net | map MAE zero | vertex MAE net | vertex MAE zero | "
                   "heads improved |"), "|---|---|---|---|---|---|"]
    for group, s in summary.items():
        lines.append(f"| {group.replace('_', ' ')} | {s['map_mae_mm']:.4f} | "
                     f"{s['zero_map_mae_mm']:.4f} | {s['vertex_mae_mm']:.4f} | "
                     f"{s['vertex_zero_mae_mm']:.4f} | {s['improved_heads']} / {s['heads']} |")
    lines += ["", (f"`detail_surface` latency (unwrap + network + subdivision, {args.threads} "
                   f"threads, shared CPU): median {np.median(latency):.2f} s."),
              "", (f"Seeds {result['provenance']['seeds']}; git {rev}; weights "
                   f"{json.dumps(weights)}. `oracle`: the true displacement through the same UV "
                   "map (the map's own resolution limit).")]
    (out / "detail.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

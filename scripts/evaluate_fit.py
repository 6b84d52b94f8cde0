"""How right the fitted body is in depth, on synthetic people seen by MediaPipe.

``prepare`` renders synthetic people (``avatar.synth.people``: clothed Anny bodies, random
shape and pose, photo-like backdrops) and runs the build's detector on each render, as a build
would; it stores the detections and the truth (the naked posed body, its keypoints, its pose).
``run`` fits each prepared person under one or more fit configurations (an ablation) and
scores the fitted naked body against the true one:

* vertex error after centring (cm): the fitted body is brought into the render's frame through
  the pixels (both cameras are orthographic: the photo fixes x, y and the size, not the depth),
  then the mean distance between corresponding vertices once both centroids coincide;
* PA-MPJPE (mm): the body keypoints (COCO 17 + 6 foot) after a similarity Procrustes;
* rigid Chamfer (cm): both naked surfaces, after rigid ICP;
* phenotype error: the mean absolute difference of the six phenotypes from the truth's;
* depth order: the share of limb joints (elbows, wrists, knees, ankles) lying more than 5 cm
  in front of or behind the torso whose side the fit gets wrong;
* the MediaPipe world landmarks themselves (``landmarks``): each limb's direction error and
  the error of its depth slope, and the depth scale that best maps them onto the truth.

    python scripts/evaluate_fit.py prepare DATA --subjects 40 --seed 900000
    python scripts/evaluate_fit.py landmarks DATA
    python scripts/evaluate_fit.py run DATA --variants baseline,world --out benchmarks/fit
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pickle
import statistics
import sys
import time
from pathlib import Path

import numpy as np

#: Limbs (MediaPipe landmark indices) whose directions are compared.
LIMBS = {"upper_arm.L": (11, 13), "forearm.L": (13, 15), "upper_arm.R": (12, 14),
         "forearm.R": (14, 16), "thigh.L": (23, 25), "shin.L": (25, 27), "thigh.R": (24, 26),
         "shin.R": (26, 28), "shoulders": (12, 11), "hips": (24, 23), "torso.L": (23, 11),
         "torso.R": (24, 12)}
#: Limb joints whose side of the torso (in depth) is checked (body keypoint labels).
DEPTH_JOINTS = ("left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_knee",
                "right_knee", "left_ankle", "right_ankle")


def prepare(out: Path, subjects: int, seed: int, camera: str, size: int) -> int:
    from avatar.body.model import MEDIAPIPE_FOR_KEYPOINT, load_body_model
    from avatar.config import DetectConfig
    from avatar.stages.detect import Detector
    from avatar.synth.people import clothed_mesh, render_sample, sample_person

    out.mkdir(parents=True, exist_ok=True)
    model = load_body_model()
    detector = Detector(DetectConfig())
    kept = 0
    for k in range(subjects):
        s = seed + k
        path = out / f"{s}.pkl"
        if path.exists():
            kept += 1
            continue
        spec = sample_person(s)
        person = clothed_mesh(spec, model)
        sample = render_sample(person, s, size=size, camera=camera)
        det = detector.detect(sample.rgb)
        record = {"seed": s, "camera": camera, "spec": dataclasses.asdict(spec),
                  "body_vertices": person.body_vertices.astype(np.float32),
                  "keypoints_3d": person.keypoints_3d.astype(np.float32),
                  "keypoint_labels": person.keypoint_labels,
                  "image_size": sample.rgb.shape[:2], "mask_true": sample.mask,
                  "render_camera": sample.camera.to_json(),
                  "person": None}
        # The true 3D position of each MediaPipe landmark the body has (for the landmark check).
        truth_mp = np.full((33, 3), np.nan, np.float32)
        for j, name in enumerate(person.keypoint_labels):
            idx = MEDIAPIPE_FOR_KEYPOINT.get(name)
            if idx is not None:
                truth_mp[idx] = person.keypoints_3d[j]
        record["truth_landmarks"] = truth_mp
        if det.persons:
            p = det.persons[0]
            record["person"] = {"keypoints": p.keypoints, "visibility": p.visibility,
                                "mask": p.mask, "world_landmarks": p.world_landmarks,
                                "face_landmarks": None if p.face is None else p.face.landmarks}
        tmp = path.with_suffix(".tmp")
        tmp.write_bytes(pickle.dumps(record))
        tmp.replace(path)
        kept += 1
        print(f"{s}: {'person' if det.persons else 'NO PERSON'}", flush=True)
    return 0


def _load(data: Path) -> list[dict]:
    return [pickle.loads(p.read_bytes()) for p in sorted(data.glob("*.pkl"))]


def _direction(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    return d / max(float(np.linalg.norm(d)), 1e-9)


def landmarks(data: Path) -> dict:
    """The MediaPipe world landmarks against the truth, per limb: direction error (degrees)
    and depth-slope error (dz / |d|), with their depth scale fitted by least squares."""
    records = [r for r in _load(data) if r["person"] is not None
               and r["person"]["world_landmarks"] is not None]
    rows = {name: {"angle": [], "dz_true": [], "dz_mp": [], "vis": []} for name in LIMBS}
    for r in records:
        w = r["person"]["world_landmarks"].astype(np.float64)
        t = r["truth_landmarks"].astype(np.float64)
        vis = r["person"]["visibility"]
        for name, (i, j) in LIMBS.items():
            if not (np.isfinite(t[i]).all() and np.isfinite(t[j]).all()):
                continue
            dt, dm = _direction(t[i], t[j]), _direction(w[i], w[j])
            rows[name]["angle"].append(float(np.degrees(np.arccos(np.clip(dt @ dm, -1, 1)))))
            lt, lm = t[j] - t[i], w[j] - w[i]
            rows[name]["dz_true"].append(float(lt[2] / max(np.linalg.norm(lt[:2]), 1e-3)))
            rows[name]["dz_mp"].append(float(lm[2] / max(np.linalg.norm(lm[:2]), 1e-3)))
            rows[name]["vis"].append(float(min(vis[i], vis[j])))
    table = {}
    all_t, all_m = [], []
    for name, r in rows.items():
        if not r["angle"]:
            continue
        zt, zm = np.array(r["dz_true"]), np.array(r["dz_mp"])
        keep = (np.abs(zt) < 5) & (np.abs(zm) < 5)
        scale = float((zt[keep] @ zm[keep]) / max(zm[keep] @ zm[keep], 1e-9))
        all_t += list(zt[keep])
        all_m += list(zm[keep])
        table[name] = {"n": len(r["angle"]), "angle_deg_median": float(np.median(r["angle"])),
                       "angle_deg_p90": float(np.percentile(r["angle"], 90)),
                       "depth_slope_error_median": float(np.median(np.abs(zt - zm))),
                       "depth_slope_sign_agreement": float(np.mean(np.sign(zt) == np.sign(zm))),
                       "depth_scale": scale}
    zt, zm = np.array(all_t), np.array(all_m)
    summary = {"subjects": len(records),
               "depth_scale_all": float((zt @ zm) / max(zm @ zm, 1e-9)),
               "limbs": table}
    return summary


def _procrustes(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """``src`` (N, 3) aligned to ``dst`` by the best similarity (Umeyama)."""
    from avatar.eval.metrics import umeyama

    s, r, t = umeyama(src, dst, with_scale=True)
    return s * src @ r.T + t


def to_render_frame(points: np.ndarray, fit, camera: dict) -> np.ndarray:
    """Fitted points (the fit's world) in the render's world through the pixels: the photo
    fixes x and y (both cameras are orthographic), depth is scaled alike (an orthographic
    photo fixes no absolute depth and no metric size: the pixels do)."""
    k = fit.camera.scale / camera["scale"]
    x = (fit.camera.scale * points[:, 0] + fit.camera.cx - camera["cx"]) / camera["scale"]
    y = (fit.camera.scale * points[:, 1] - fit.camera.cy + camera["cy"]) / camera["scale"]
    return np.stack((x, y, k * points[:, 2]), axis=1)


def _camera_frame(points: np.ndarray, camera: dict) -> np.ndarray:
    """Render-world points (N, 3) in a perspective render's camera frame (x right, y up,
    +z towards the viewer, as the fit's world)."""
    view = np.asarray(camera["view"], np.float64)
    return points @ view[:3, :3].T + view[:3, 3]


def score(record: dict, fit) -> dict:
    """The fitted body against the truth. Orthographic renders: through the pixels (see
    :func:`to_render_frame`). Perspective renders, where no pixel mapping is exact: the fitted
    body in the truth's camera frame by the best similarity of its vertices (so the vertex
    error is after a similarity there, a lower bound of the orthographic one)."""
    from avatar.eval.metrics import evaluate_shapes

    cam = record["render_camera"]
    tv = record["body_vertices"].astype(np.float64)
    tk = record["keypoints_3d"].astype(np.float64)
    if cam.get("kind") == "persp":
        tv, tk = _camera_frame(tv, cam), _camera_frame(tk, cam)
        from avatar.eval.metrics import umeyama

        s, r, t = umeyama(fit.body_vertices.astype(np.float64), tv, with_scale=True)
        fv = s * fit.body_vertices.astype(np.float64) @ r.T + t
        fk = s * fit.keypoints_3d.astype(np.float64) @ r.T + t
    else:
        fv = to_render_frame(fit.body_vertices.astype(np.float64), fit, cam)
        fk = to_render_frame(fit.keypoints_3d.astype(np.float64), fit, cam)
    verr = np.linalg.norm((fv - fv.mean(axis=0)) - (tv - tv.mean(axis=0)), axis=1)
    pa = np.linalg.norm(_procrustes(fk, tk) - tk, axis=1)
    from avatar.body.model import load_body_model

    faces = load_body_model().faces
    shapes = evaluate_shapes(fv - fv.mean(axis=0), faces, tv - tv.mean(axis=0), faces, n=2000,
                             seed=0, height_m=1.8)
    labels = list(record["keypoint_labels"])
    torso = [labels.index(n) for n in ("left_shoulder", "right_shoulder", "left_hip", "right_hip")]
    wrong = checked = 0
    for name in DEPTH_JOINTS:
        j = labels.index(name)
        dt = tk[j, 2] - tk[torso, 2].mean()
        df = fk[j, 2] - fk[torso, 2].mean()
        if abs(dt) > 0.05:
            checked += 1
            wrong += np.sign(dt) != np.sign(df)
    from avatar.body.model import PHENOTYPES

    true_phen = np.asarray(record["spec"]["phenotypes"], np.float64)
    fit_phen = np.array([fit.phenotypes[n] for n in PHENOTYPES])
    return {"seed": record["seed"], "vertex_cm": 100 * float(verr.mean()),
            "phenotype_mae": float(np.abs(fit_phen - true_phen).mean()),
            "pa_mpjpe_mm": 1000 * float(pa.mean()),
            "chamfer_cm_icp": float(shapes["chamfer_cm_icp"]),
            "depth_checked": int(checked), "depth_wrong": int(wrong),
            "fit_s": float(fit.seconds), "keypoint_px": float(fit.keypoint_error()["median_px"]),
            "terms": sorted(fit.losses)}


def _variant(name: str):
    """The fit configuration of an ablation variant: a name, optionally followed by
    ``:field=value;field=value`` overrides of :class:`~avatar.config.FitConfig` fields, read
    as :func:`~avatar.config.with_settings` reads ``fit.field=value``."""
    import dataclasses as dc

    from avatar.config import BuildConfig, FitConfig, with_settings

    if ":" in name:
        name, _, extra = name.partition(":")
        settings = [f"fit.{item}" for item in extra.split(";")]
        return with_settings(BuildConfig(fit=_variant(name)), settings).fit
    base = FitConfig()
    variants = {
        "default": base,  # what a build runs (the balanced preset's fit)
        "baseline": dc.replace(base, w_world=0.0, w_face_head=0.0),
        "world": dc.replace(base, w_face_head=0.0, lift_network=None),
        "world+lift": dc.replace(base, w_face_head=0.0),
        "world+head": dc.replace(base, w_face_head=1.0, lift_network=None),
        "head": dc.replace(base, w_world=0.0, w_face_head=1.0),
        "fast": __import__("avatar.config", fromlist=["PRESETS"]).PRESETS["fast"].fit,
    }
    if name not in variants:
        raise SystemExit(f"unknown variant {name!r}: choose from {', '.join(variants)}")
    return variants[name]


def run(data: Path, variants: list[str], out: Path | None, limit: int | None) -> int:
    from avatar.body.lift import limb_directions
    from avatar.body.model import load_body_model
    from avatar.body.shape import estimate_phenotypes
    from avatar.errors import FitError
    from avatar.fitting.body import fit_body
    from avatar.system import cpu_model

    model = load_body_model()
    records = [r for r in _load(data) if r["person"] is not None][:limit]
    results = {}
    for name in variants:
        config = _variant(name)
        rows, failed = [], 0
        for r in records:
            p = r["person"]
            directions, _ = limb_directions(p["keypoints"], p["visibility"],
                                            p["world_landmarks"], config.lift_network,
                                            config.world_depth_scale)
            phenotypes = estimate_phenotypes(p["keypoints"], p["visibility"],
                                             p["world_landmarks"], p["mask"],
                                             config.shape_network)
            try:
                fit = fit_body(model, p["keypoints"], p["visibility"], p["mask"], config,
                               limb_directions=directions, face_landmarks=p.get("face_landmarks"),
                               phenotypes=phenotypes)
            except FitError as exc:
                failed += 1
                print(f"{name} {r['seed']}: FitError {exc}", file=sys.stderr)
                continue
            rows.append(score(r, fit))
        checked = sum(x["depth_checked"] for x in rows)
        summary = {
            "subjects": len(rows), "failed": failed,
            "vertex_cm_median": statistics.median(x["vertex_cm"] for x in rows),
            "vertex_cm_mean": statistics.fmean(x["vertex_cm"] for x in rows),
            "pa_mpjpe_mm_median": statistics.median(x["pa_mpjpe_mm"] for x in rows),
            "pa_mpjpe_mm_mean": statistics.fmean(x["pa_mpjpe_mm"] for x in rows),
            "chamfer_cm_icp_mean": statistics.fmean(x["chamfer_cm_icp"] for x in rows),
            "depth_order_wrong": sum(x["depth_wrong"] for x in rows) / max(checked, 1),
            "fit_s_median": statistics.median(x["fit_s"] for x in rows),
            "keypoint_px_median": statistics.median(x["keypoint_px"] for x in rows),
            "phenotype_mae_mean": statistics.fmean(x["phenotype_mae"] for x in rows),
        }
        results[name] = {"summary": summary, "subjects": rows}
        print(f"{name:<12} " + "  ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
                                         for k, v in summary.items()), flush=True)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        report = {"data": str(data), "cpu": cpu_model(),
                  "date": time.strftime("%Y-%m-%d"), "results": results}
        (out / "fit_ablation.json").write_text(json.dumps(report, indent=1))
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("prepare")
    p.add_argument("data", type=Path)
    p.add_argument("--subjects", type=int, default=40)
    p.add_argument("--seed", type=int, default=900000)
    p.add_argument("--camera", choices=("ortho", "persp"), default="ortho")
    p.add_argument("--size", type=int, default=512)
    lm = sub.add_parser("landmarks")
    lm.add_argument("data", type=Path)
    r = sub.add_parser("run")
    r.add_argument("data", type=Path)
    r.add_argument("--variants", default="baseline,world,world+lift",
                   help="comma-separated; each NAME or NAME:field=value;field=value")
    r.add_argument("--out", type=Path, default=None)
    r.add_argument("--limit", type=int, default=None)
    args = parser.parse_args(argv)
    if args.command == "prepare":
        return prepare(args.data, args.subjects, args.seed, args.camera, args.size)
    if args.command == "landmarks":
        print(json.dumps(landmarks(args.data), indent=1))
        return 0
    return run(args.data, args.variants.split(","), args.out, args.limit)


if __name__ == "__main__":
    sys.exit(main())

"""Evaluate avatars' faces NoW-style: scan-to-mesh distance after landmark and ICP alignment.

``DATA_OR_COUNT`` is either a number N, for N synthetic held-out heads (seeds ``--seed``,
``--seed`` + 1, ...; default 900000+, which no training set should use) made, rendered and
scored on the fly with :mod:`avatar.synth.heads`, or a folder in the NoW-like layout this
script writes with ``--save-data`` (and a real set can be put into)::

    DATA/all.txt                 ids, one a line
    DATA/<id>/image.png          the photo (a face crop)
    DATA/<id>/scan.ply           the ground-truth scan, metres (any frame)
    DATA/<id>/landmarks.txt      7 lines "x y z", metres: the NoW landmarks in
                                 avatar.synth.heads.LANDMARKS order (eye corners, nose tip,
                                 mouth corners), on the scan

Each photo is built with ``avatar.build`` (``--preset``, renders off). The predicted
landmarks are the same 7 points on the built mesh, which always has the body model's
topology (:attr:`avatar.synth.heads.HeadMesh.body_landmark_vertices`). The score is
:func:`avatar.eval.metrics.now_face_error`: the scan cropped to a sphere of ``--crop-radius``
round its landmarks, the prediction aligned by landmark Procrustes with scale, then rigid ICP,
then distances from the scan's points to the prediction (mm): median, mean, std. The scan's
points are ``--scan-points`` of its vertices (seeded; the synthetic scans have ~1 mm edges, so
this is ~2 mm spacing) to keep ICP fast on a CPU.

Methods: ``avatar`` (the build: the face fused into the body), the face stage alone on the
photo (``face-regressor``: the regressor's head; ``face-fit``: refined to MediaPipe's 478
landmarks; ``face-detail``: with the predicted detail displacement; their predicted
landmarks are the same 7 points of the face model's head) and, for synthetic heads only (they
need the ground truth's parameters, not a photo), references:

* ``gt-coarse``: the ground-truth head without its fine displacement (pores, wrinkles): what a
  method perfect at Anny's resolution still misses, i.e. what the detail adds.
* ``gt-neutral``: the true identity and head pose with a neutral expression.
* ``mean-neutral``: the mean Anny face (phenotypes 0.5, age 2/3 = young adult), neutral, in the
  true head pose: what the prior alone gives (the error of ignoring the photo).

Writes ``OUT/heads/<id>.json`` (resumable: done heads are skipped), ``OUT/results.csv``,
``OUT/summary.json``, ``OUT/report.md`` and ``OUT/report.png``, with provenance: each
invocation that builds heads first appends to ``OUT/runs.jsonl`` the git revision, the tracked
files with uncommitted changes, the config sha256, the sha256 of ``models/weights/*`` and the
exact command; each head records the built surface and the pipeline stages that ran.
NoW pools the distances of all scans before taking the median, mean and std; so does the
summary (from per-head histograms of 0.02 mm bins; means and std exactly), beside the mean of
the per-head medians.

NoW's own layout (``--now DIR``: ``imagepathsvalidation.txt``, the photos under
``NoW_Dataset/final_release_version/iphone_pictures/``, ``scans/<subject>/*.obj`` in mm and
the 7 scan landmarks ``scans_lmks_onlypp/<subject>/*.pp``, MeshLab picked points;
:mod:`avatar.eval.now`), or any folder of head scans, landmarks and photos laid out the same
way, is scored the NoW way: every photo built, the scan (all its vertices, ``--scan-points 0``)
cropped to NoW's sphere from its landmarks (``--now-crop now``; ``sphere``: this script's
``--crop-radius`` round the landmarks' mean), the landmark similarity, rigid ICP and
scan-to-mesh in mm, pooled over all photos, with a table per NoW challenge. A photo whose
files are missing, or whose build fails, is a failed row; the exit status is then 10.
``--save-now DIR`` writes synthetic heads in that layout (PNG photos, scans and landmarks in
mm), so that ``--now DIR`` can be checked against the synthetic evaluation.

    python scripts/evaluate_faces.py 100 --out benchmarks/faces [--preset balanced]
    python scripts/evaluate_faces.py 20 --save-data heads/   # then: evaluate_faces.py heads/
    python scripts/evaluate_faces.py --now NoW_Evaluation/dataset --out now_eval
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

ROOT = Path(__file__).resolve().parents[1]

from avatar.eval.provenance import git_revision
from avatar.synth.heads import STRENGTHS

METHODS = ("avatar", "fitted-body", "face-regressor", "face-fit", "face-detail", "gt-coarse",
           "gt-neutral", "mean-neutral")
#: The face stage alone on the photo (no body): regressor; regressor + landmark fit; + detail.
FACE_METHODS = ("face-regressor", "face-fit", "face-detail")
REFERENCES = ("gt-coarse", "gt-neutral", "mean-neutral")
BIN_MM = 0.02
MAX_MM = 40.0
#: The mean face of the mean-neutral reference: phenotypes 0.5, age 2/3 (Anny's young adult).
MEAN_AGE = 2.0 / 3.0


def _modified_files() -> list[str]:
    """Tracked files with uncommitted changes (what '+dirty' in the git revision stands for)."""
    import subprocess

    out = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                         capture_output=True, text=True).stdout
    return sorted(line[3:] for line in out.splitlines() if line.strip())


def _run_record(args, argv, config, todo) -> dict:
    """What this invocation ran with, taken before it builds anything (``OUT/runs.jsonl``)."""
    from avatar.batch import config_sha256

    weights = sorted((ROOT / "models").glob("weights/*"))
    return {"started": time.strftime("%Y-%m-%d %H:%M:%S"), "git": git_revision(),
            "modified_files": _modified_files(), "config_sha256": config_sha256(config),
            "weights": {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in weights},
            "command": "python scripts/evaluate_faces.py " + " ".join(
                sys.argv[1:] if argv is None else argv),
            "heads": [todo[0], todo[-1], len(todo)] if todo else []}


def _scan_points(vertices: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``n`` of the scan's vertices (all when it has fewer, or ``n`` <= 0), seeded."""
    if n <= 0 or len(vertices) <= n:
        return vertices
    rng = np.random.default_rng([int(seed), 0x5CA9])
    return vertices[np.sort(rng.choice(len(vertices), n, replace=False))]


def score(pred_v, pred_f, pred_landmarks, scan_points, gt_landmarks, radius: float,
          centre=None) -> dict:
    """NoW face error of one prediction, with a histogram of its distances for pooling
    (the crop sphere of ``radius`` metres round ``centre``, default the landmarks' mean)."""
    from avatar.eval.metrics import now_face_error

    # now_face_error uses the scan as points; one valid face satisfies its mesh check.
    res = now_face_error(pred_v, pred_f, scan_points, np.array([[0, 1, 2]]), pred_landmarks,
                         gt_landmarks, crop_radius=radius, crop_centre=centre)
    d = res["distances_mm"]
    hist = np.bincount(np.minimum((d / BIN_MM).astype(np.int64), int(MAX_MM / BIN_MM)),
                       minlength=int(MAX_MM / BIN_MM) + 1)
    nz = np.flatnonzero(hist)
    return {"median_mm": res["median_mm"], "mean_mm": res["mean_mm"], "std_mm": res["std_mm"],
            "n_points": res["n_points"], "scale": res["scale"],
            "sum_mm": float(d.sum()), "sum_sq_mm2": float((d ** 2).sum()),
            "hist": {"bins": nz.tolist(), "counts": hist[nz].tolist()}}


#: The bust measure: avatar surface this far (metres) below the true landmarks' lowest is the
#: bust; a sample of it farther than BUST_STRAY_M outside the true head and body is stray.
BUST_BELOW_M = 0.05
BUST_STRAY_M = 0.03


def bust_score(pred_v, pred_f, pred_landmarks, head, samples: int = 4000, seed: int = 0) -> dict:
    """How far the avatar's neck and shoulders stand out of the true person's (a synthetic
    head's whole posed body): the avatar aligned to the truth by its 7 landmarks (similarity,
    as NoW's first step), its surface sampled below the landmarks by :data:`BUST_BELOW_M`, and
    each sample's distance to the true head-and-body surface, outside it (by the true
    surface's winding number) or inside. ``outside_share``: the share of samples more than
    :data:`BUST_STRAY_M` outside (wings, a swollen neck); ``outside_p90_mm``: the 90th
    percentile of the outside distances (0 inside). The bust's cap, inside the true torso,
    counts as inside."""
    import igl

    from avatar.eval.metrics import sample_surface, umeyama
    from avatar.geometry.closest import MeshTree

    gt_lm = head.landmarks_3d.astype(np.float64)
    s, r, t = umeyama(np.asarray(pred_landmarks, np.float64), gt_lm, with_scale=True)
    v = s * np.asarray(pred_v, np.float64) @ r.T + t
    pts, _ = sample_surface(v, pred_f, samples, seed)
    pts = pts[pts[:, 1] < gt_lm[:, 1].min() - BUST_BELOW_M]
    if not len(pts):
        return {"samples": 0, "outside_share": None, "outside_p90_mm": None}
    gt_v, gt_f = head.surface()
    d = MeshTree(gt_v, gt_f).closest(pts)[0]
    inside = np.asarray(igl.fast_winding_number(gt_v, gt_f, pts), np.float64) > 0.5
    out = np.where(inside, 0.0, d)
    return {"samples": int(len(pts)), "outside_share": float((out > BUST_STRAY_M).mean()),
            "outside_p90_mm": float(np.percentile(out, 90) * 1000)}


def _build(rgb, config):
    import avatar

    t = time.perf_counter()
    try:
        built = avatar.build(rgb, None, config)
    except avatar.errors.AvatarError as exc:
        return None, {"error": f"{type(exc).__name__}: {exc}"}, time.perf_counter() - t
    return built, {}, time.perf_counter() - t


def _predicted_landmarks(built, lm_body: np.ndarray):
    """The 7 landmarks on a built mesh, and which surface it is.

    A mesh with the body model's topology (the fitted Anny body) carries them at fixed
    vertices; another surface (the body network's) gets the closest points of the fitted
    body's landmarks, which needs the build's fit (``BuildResult.fit``)."""
    from avatar.body.model import load_body_model
    from avatar.eval.metrics import closest_points

    body = load_body_model()
    mesh = built.mesh
    if mesh.faces.shape == body.faces.shape and np.array_equal(mesh.faces, body.faces):
        return mesh.vertices[lm_body].astype(np.float64), "the fitted body's topology"
    face = getattr(built, "face", None)
    if face is not None:  # the fused face: its landmarks, on the surface
        from avatar.face.model import load_face_model

        index = {int(b): i for i, b in enumerate(load_face_model().body_vertex)}
        points = face.placed.vertices[[index[int(b)] for b in lm_body]]
        _, _, closest = closest_points(points, mesh.vertices, mesh.faces)
        return closest, "the fused face (landmarks: closest points of the fitted head's)"
    fit = getattr(built, "fit", None)
    if fit is None:
        raise ValueError("the built mesh does not have the body model's topology and the build "
                         "exposes no fit to place the landmarks from")
    _, _, closest = closest_points(fit.vertices[lm_body].astype(np.float64), mesh.vertices,
                                   mesh.faces)
    return closest, "another surface (landmarks: closest points of the fit's)"


def _predictions(rgb, config, methods, lm_body):
    """(method, vertices, faces, landmarks, info) for the photo-based methods."""
    naked = dataclasses.replace(config, fit=dataclasses.replace(config.fit, iterations_offsets=0))
    for name, cfg in (("avatar", config), ("fitted-body", naked)):
        if name not in methods:
            continue
        built, info, seconds = _build(rgb, cfg)
        info["seconds"] = seconds
        if built is None:
            yield name, None, None, None, info
            continue
        lm, surface = _predicted_landmarks(built, lm_body)
        stages = [st["name"] for st in built.report.get("plan", {}).get("stages", []) if st["run"]]
        info.update(face_landmarks=built.report["detections"]["face_landmarks"],
                    visible_keypoints=built.report["detections"]["visible_keypoints"],
                    surface=surface, stages_run=stages)
        yield name, built.mesh.vertices.astype(np.float64), built.mesh.faces, lm, info


def _face_predictions(rgb, config, methods, lm_body):
    """(method, vertices, faces, landmarks, info) for the face stage alone (no body): the
    regressor's head, the landmark-fitted head and the detailed one, in the photo's view frame
    (metres; NoW's alignment removes the frame)."""
    from avatar.errors import AvatarError
    from avatar.stages.face import detail_available, regressor_available
    from avatar.face.model import load_face_model
    from avatar.face.params import crop_window, face_crop
    from avatar.fitting.face import fit_face
    from avatar.pipeline import get_detector

    wanted = [m for m in FACE_METHODS if m in methods]
    if not wanted:
        return
    model = load_face_model()
    index = {int(b): i for i, b in enumerate(model.body_vertex)}
    lm_idx = np.array([index[int(b)] for b in lm_body])
    faces = model.faces[:len(model.body_face)]
    t = time.perf_counter()
    found = [f for f in get_detector(config.detect).detect(rgb).faces if f.landmarks is not None]
    detect_s = time.perf_counter() - t
    if not found:
        for name in wanted:
            yield name, None, None, None, {"error": "no face landmarks were detected",
                                           "seconds": detect_s}
        return
    lm = found[0].landmarks
    crop = face_crop(rgb, *crop_window(lm[:, :2]))

    def head_of(p):
        ident = np.zeros(model.num_identity, np.float32)
        ident[:len(p.identity)] = p.identity  # the regressor gives the first components
        v = model.vertices(ident[None], p.expression[None], p.jaw[None], p.eyes[None])[0]
        return v.astype(np.float64) @ np.asarray(p.rotation, np.float64).T

    start = None
    t = time.perf_counter()
    if regressor_available(config.face):
        from avatar.face.regressor import load_face_regressor

        start = crop.to_photo(load_face_regressor(config.face.regressor).predict(crop))
    reg_s = time.perf_counter() - t
    if "face-regressor" in wanted:
        if start is None:
            yield "face-regressor", None, None, None, {"error": "no face regressor installed"}
        else:
            v = head_of(start)
            yield "face-regressor", v, faces, v[lm_idx], {"seconds": detect_s + reg_s}
    if "face-fit" not in wanted and "face-detail" not in wanted:
        return
    t = time.perf_counter()
    try:
        fit = fit_face(model, lm, start, config.face)
    except AvatarError as exc:
        for name in ("face-fit", "face-detail"):
            if name in wanted:
                yield name, None, None, None, {"error": f"{type(exc).__name__}: {exc}"}
        return
    fit_s = time.perf_counter() - t
    v = head_of(fit.params)
    info = {"seconds": detect_s + reg_s + fit_s, "landmark_error_iod": fit.error_iod,
            "start": fit.start}
    if "face-fit" in wanted:
        yield "face-fit", v, faces, v[lm_idx], dict(info)
    if "face-detail" in wanted:
        if not detail_available(config.face):
            yield "face-detail", None, None, None, {"error": "no face detail network installed"}
            return
        from avatar.face.detail import detail_surface, load_detail_network

        t = time.perf_counter()
        head = model.vertices(fit.params.identity[None], fit.params.expression[None],
                              fit.params.jaw[None], fit.params.eyes[None])[0]
        d = detail_surface(load_detail_network(config.face.detail_network), rgb, fit.params, head)
        dv = np.asarray(d.vertices, np.float64) @ np.asarray(fit.params.rotation, np.float64).T
        info["seconds"] += time.perf_counter() - t
        yield "face-detail", dv, np.asarray(d.faces), dv[lm_idx], info


def _mean_neutral(head, model):
    """The mean face, neutral, posed like the ground truth: (vertices, faces) body topology."""
    import torch

    phen, local, actions = model.neutral_inputs()
    phen[0, 1] = MEAN_AGE
    with torch.no_grad():
        out = model(phen, local, actions, model.body.pose_from_rotvecs(head.spec.pose))
    return out.vertices[0].numpy().astype(np.float64), model.body.faces


#: The random stream of a head's degradations (``--degrade``), beside its seed.
DEGRADE_STREAM = 7


def _face_box(landmarks_2d: np.ndarray) -> tuple[float, float, float, float]:
    """(u0, v0, u1, v1) pixels of the face from the 7 NoW landmarks (eye corners, nose tip,
    mouth corners): their box grown to the brow above and the chin below."""
    points = np.asarray(landmarks_2d, np.float64)
    lo, hi = points.min(axis=0), points.max(axis=0)
    span = max(hi[0] - lo[0], 1.0)
    return (lo[0] - 0.35 * span, lo[1] - 0.9 * span, hi[0] + 0.35 * span, hi[1] + 0.55 * span)


def evaluate_synthetic(seed: int, config, methods, args, model) -> tuple[dict, dict]:
    """One synthetic head: (result, files to save with --save-data)."""
    from avatar.synth.heads import head_mesh, render_head, sample_head

    t0 = time.perf_counter()
    spec = sample_head(seed)
    head = head_mesh(spec, model, levels=args.levels)
    sample = render_head(head, seed, size=args.size, camera=args.camera, crop=args.crop)
    rgb, degraded = sample.rgb, ()
    if args.degrade:
        from avatar.synth.degrade import degrade

        rgb, degraded = degrade(sample.rgb, np.random.default_rng([seed, DEGRADE_STREAM]),
                                face_box=_face_box(sample.landmarks_2d))
    gen = time.perf_counter() - t0
    scan_v, scan_f = head.scan(detail=True, hair=args.scan_hair)
    points = _scan_points(scan_v, args.scan_points, seed)
    gt_lm = head.landmarks_3d.astype(np.float64)
    lm_body = head.body_landmark_vertices
    result = {"id": str(seed), "seed": seed, "summary": spec.summary(),
              "expression": spec.expression, "strength": spec.strength,
              "camera": sample.light["camera"], "crop": sample.light["crop"],
              "detail_mm": {"pores": spec.pores * 1e3, "wrinkles": spec.wrinkles * 1e3,
                            "max_abs": float(np.abs(head.displacement).max() * 1e3)},
              "landmarks_visible": int(sample.landmarks_visible.sum()),
              "degraded": list(degraded), "generate_seconds": gen, "methods": {}}
    import itertools

    for name, pv, pf, lm, info in itertools.chain(
            _predictions(rgb, config, methods, lm_body),
            _face_predictions(rgb, config, methods, lm_body)):
        if pv is not None:
            t = time.perf_counter()
            info.update(score(pv, pf, lm, points, gt_lm, args.crop_radius),
                        score_seconds=time.perf_counter() - t)
            if name in ("avatar", "fitted-body"):
                info["bust"] = bust_score(pv, pf, lm, head)
        result["methods"][name] = info
    refs = {}
    if "gt-coarse" in methods:
        refs["gt-coarse"] = (head.base_vertices.astype(np.float64), head.faces,
                             head.landmark_vertices)
    if "gt-neutral" in methods:
        neutral = head_mesh(dataclasses.replace(spec, facial_actions=()), model, levels=0)
        refs["gt-neutral"] = (neutral.body_vertices.astype(np.float64), model.body.faces, lm_body)
    if "mean-neutral" in methods:
        refs["mean-neutral"] = (*_mean_neutral(head, model), lm_body)
    for name, (pv, pf, lm) in refs.items():
        t = time.perf_counter()
        result["methods"][name] = dict(score(pv, pf, pv[lm], points, gt_lm, args.crop_radius),
                                       score_seconds=time.perf_counter() - t)
    result["seconds"] = time.perf_counter() - t0
    files = {"image": rgb, "scan": (scan_v, scan_f), "landmarks": gt_lm}
    return result, files


def save_head(data: Path, hid: str, files: dict) -> None:
    """Write one head in the NoW-like layout (see the module docstring)."""
    import cv2
    import trimesh

    d = data / hid
    d.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(d / "image.png"), files["image"][..., ::-1])
    v, f = files["scan"]
    trimesh.Trimesh(v, f, process=False).export(d / "scan.ply")
    np.savetxt(d / "landmarks.txt", files["landmarks"], fmt="%.6f")


def evaluate_folder(data: Path, hid: str, config, methods, args) -> dict:
    """One head of a NoW-like folder (photo-based methods only)."""
    import trimesh

    from avatar.stages.io import load_image
    from avatar.synth.heads import body_landmark_vertices

    t0 = time.perf_counter()
    rgb = load_image(data / hid / "image.png").rgb
    scan = trimesh.load(data / hid / "scan.ply", process=False, force="mesh")
    points = _scan_points(np.asarray(scan.vertices, np.float64), args.scan_points,
                          int(hashlib.sha256(hid.encode()).hexdigest()[:8], 16))
    gt_lm = np.loadtxt(data / hid / "landmarks.txt").reshape(-1, 3)
    lm_body = body_landmark_vertices()
    result = {"id": hid, "methods": {}}
    for name, pv, pf, lm, info in _predictions(rgb, config, methods, lm_body):
        if pv is not None:
            t = time.perf_counter()
            info.update(score(pv, pf, lm, points, gt_lm, args.crop_radius),
                        score_seconds=time.perf_counter() - t)
        result["methods"][name] = info
    result["seconds"] = time.perf_counter() - t0
    return result


def save_now(root: Path, hid: str, files: dict, expression: str) -> str:
    """Write one synthetic head in NoW's layout (photo as PNG, scan and landmarks in mm);
    returns its image-list line."""
    import cv2

    from avatar.eval.now import PICTURES, write_pp

    subject = f"synthetic_{hid}"
    challenge = "multiview_neutral" if expression == "neutral" else "multiview_expressions"
    line = f"{subject}/{challenge}/{hid}.png"
    image = root / PICTURES / line
    image.parent.mkdir(parents=True, exist_ok=True)
    tmp = image.with_name(image.stem + ".part.png")
    cv2.imwrite(str(tmp), files["image"][..., ::-1])
    os.replace(tmp, image)
    v, f = files["scan"]
    scan = root / "scans" / subject / f"{subject}.obj"
    scan.parent.mkdir(parents=True, exist_ok=True)
    text = "".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in (1000.0 * v).tolist())
    text += "".join(f"f {a} {b} {c}\n" for a, b, c in (np.asarray(f) + 1).tolist())
    tmp = scan.with_name(scan.name + ".part")
    tmp.write_text(text)
    os.replace(tmp, scan)
    write_pp(root / "scans_lmks_onlypp" / subject / f"{subject}_picked_points.pp",
             1000.0 * files["landmarks"], mesh_name=scan.name)
    return line


def evaluate_now(item, config, methods, args) -> dict:
    """One photo of a NoW-layout folder (:class:`avatar.eval.now.NowItem`): the photo-based
    methods, scored against the subject's scan the NoW way (or with ``--now-crop sphere``)."""
    from avatar.errors import InputError
    from avatar.eval.metrics import now_mask
    from avatar.eval.now import NowError, load_now_scan, read_landmarks
    from avatar.eval.scans import ScanError
    from avatar.stages.io import load_image
    from avatar.synth.heads import body_landmark_vertices

    t0 = time.perf_counter()
    result = {"id": item.file_id, "key": item.key, "subject": item.subject,
              "challenge": item.challenge, "image": str(item.image), "methods": {}}
    try:
        gt_lm = read_landmarks(item.landmarks, args.now_unit)
        scan_v, _, dropped = load_now_scan(item.scan, args.now_unit)
    except (NowError, ScanError) as exc:
        result["error"] = f"{type(exc).__name__}: {exc}"
        result["methods"] = {m: {"error": result["error"]} for m in methods}
        result["seconds"] = time.perf_counter() - t0
        return result
    try:
        rgb = load_image(item.image).rgb
    except InputError as exc:
        result["error"] = f"{type(exc).__name__}: {exc}"
        result["methods"] = {m: {"error": result["error"]} for m in methods}
        result["seconds"] = time.perf_counter() - t0
        return result
    if args.now_crop == "now":
        centre, radius = now_mask(gt_lm)
    else:
        centre, radius = None, args.crop_radius
    points = _scan_points(scan_v, args.scan_points,
                          int(hashlib.sha256(item.key.encode()).hexdigest()[:8], 16))
    result.update(scan_dropped={k: v for k, v in dropped.items() if v},
                  crop={"mode": args.now_crop, "radius_m": float(radius),
                        "centre_m": None if centre is None else [float(x) for x in centre]})
    lm_body = body_landmark_vertices()
    import itertools

    for name, pv, pf, lm, info in itertools.chain(
            _predictions(rgb, config, methods, lm_body),
            _face_predictions(rgb, config, methods, lm_body)):
        if pv is not None:
            t = time.perf_counter()
            try:
                info.update(score(pv, pf, lm, points, gt_lm, radius, centre),
                            score_seconds=time.perf_counter() - t)
            except ValueError as exc:
                info["error"] = f"{type(exc).__name__}: {exc}"
        result["methods"][name] = info
    result["seconds"] = time.perf_counter() - t0
    return result


def _now_done(path: Path, options: dict) -> bool:
    """Whether a ``--now`` photo's JSON holds a result a rerun would repeat: made with the
    same options, and not failed for a missing or unreadable file (which the user may have
    put right since; a build failure is kept, as it would fail again)."""
    try:
        res = json.loads(path.read_text()) if path.is_file() else {}
    except (OSError, ValueError):  # half-written or not this script's: redo the photo
        res = {}
    return bool(res) and res.get("options") == options and "error" not in res


def _pooled(rows: list[dict]) -> dict:
    """NoW's statistics over all distances of all heads (median from the histograms)."""
    n = sum(r["n_points"] for r in rows)
    if not n:
        return {"median_mm": None, "mean_mm": None, "std_mm": None}
    hist = np.zeros(int(MAX_MM / BIN_MM) + 1)
    for r in rows:
        np.add.at(hist, r["hist"]["bins"], r["hist"]["counts"])
    cum = np.cumsum(hist)
    k = int(np.searchsorted(cum, n / 2))
    below = cum[k - 1] if k else 0.0
    median = (k + (n / 2 - below) / max(hist[k], 1)) * BIN_MM
    mean = sum(r["sum_mm"] for r in rows) / n
    var = sum(r["sum_sq_mm2"] for r in rows) / n - mean ** 2
    return {"median_mm": float(median), "mean_mm": float(mean),
            "std_mm": float(np.sqrt(max(var, 0.0)))}


def summarise(out: Path, ids, provenance: dict) -> dict:
    results = []
    for hid in ids:
        path = out / "heads" / f"{hid}.json"
        if path.exists():
            results.append(json.loads(path.read_text()))
    rows = []
    for res in results:
        for name, m in res["methods"].items():
            rows.append({"id": res["id"], "method": name, "expression": res.get("expression"),
                         "strength": res.get("strength"), "camera": res.get("camera"),
                         **{k: m.get(k) for k in ("median_mm", "mean_mm", "std_mm", "n_points",
                                                  "scale", "seconds")},
                         "error": m.get("error")})
    keys = ["id", "method", "expression", "strength", "camera", "median_mm", "mean_mm", "std_mm",
            "n_points", "scale", "seconds", "error"]
    with open(out / "results.csv.part", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys)
        writer.writeheader()
        for r in rows:
            writer.writerow({k: round(r[k], 4) if isinstance(r[k], float) else r[k]
                             for k in keys})
    os.replace(out / "results.csv.part", out / "results.csv")
    table = {}
    order = [m for m in METHODS if any(m in r["methods"] for r in results)]
    for name in order:
        ms = [r["methods"][name] for r in results if name in r["methods"]]
        good = [m for m in ms if "median_mm" in m]
        per_head = np.array([m["median_mm"] for m in good]) if good else np.zeros(0)
        t = {"n": len(good), "failed": len(ms) - len(good), **_pooled(good),
             "per_head_median_mm": float(np.mean(per_head)) if good else None,
             "per_head_median_sd_mm": float(np.std(per_head)) if good else None,
             "seconds": float(np.mean([m["seconds"] for m in ms if "seconds" in m]))
             if any("seconds" in m for m in ms) else None}
        by = {}
        for r in results:
            m = r["methods"].get(name)
            if m and "median_mm" in m and r.get("strength"):
                by.setdefault(r["strength"], []).append(m["median_mm"])
        t["per_head_median_by_strength"] = {k: float(np.mean(v)) for k, v in sorted(by.items())}
        busts = [m["bust"] for m in good if (m.get("bust") or {}).get("samples")]
        if busts:
            shares = np.array([b["outside_share"] for b in busts])
            t["bust"] = {"n": len(busts), "outside_share_mean": float(shares.mean()),
                         "heads_over_10pct": int((shares > 0.10).sum()),
                         "outside_p90_mm_median": float(np.median(
                             [b["outside_p90_mm"] for b in busts]))}
        table[name] = t
    gen = [r["generate_seconds"] for r in results if "generate_seconds" in r]
    fmt = lambda x, p=2: "-" if x is None else f"{x:.{p}f}"  # noqa: E731
    lines = ["# NoW-style face evaluation", "",
             f"Data: {provenance['data']}; {len(results)} heads; preset `{provenance['preset']}`; "
             f"report written at git {provenance['git']}, {provenance['date']}; "
             f"{provenance['machine']} (runs below).", "",
             "Command: `" + provenance["command"] + "`", "",
             f"Scan: {provenance['scan']}. Distances in mm after landmark Procrustes (with scale) "
             "and rigid ICP, scan points to the prediction; median / mean / std pooled over all "
             "points of all heads (NoW's convention); `per-head median`: the mean of the heads' "
             "medians (± their SD).", "",
             "| method | n | failed | median | mean | std | per-head median | s / head |",
             "|---|---|---|---|---|---|---|---|"]
    for name in order:
        t = table[name]
        lines.append(f"| {name} | {t['n']} | {t['failed']} | {fmt(t['median_mm'])} | "
                     f"{fmt(t['mean_mm'])} | {fmt(t['std_mm'])} | {fmt(t['per_head_median_mm'])} "
                     f"± {fmt(t['per_head_median_sd_mm'])} | {fmt(t['seconds'], 1)} |")
    busts = [(name, table[name]["bust"]) for name in order if "bust" in table[name]]
    if busts:
        lines += ["", f"The bust (synthetic heads: `bust_score`): the avatar aligned by its "
                  f"landmarks, its surface more than {BUST_BELOW_M * 100:.0f} cm below them "
                  f"against the true head and body; stray: farther than "
                  f"{BUST_STRAY_M * 100:.0f} cm outside them (wings, a swollen neck).", "",
                  "| method | heads | stray share (mean) | heads with > 10% stray | "
                  "p90 outside distance (median, mm) |", "|---|---|---|---|---|"]
        for name, b in busts:
            lines.append(f"| {name} | {b['n']} | {100 * b['outside_share_mean']:.1f}% | "
                         f"{b['heads_over_10pct']} | {b['outside_p90_mm_median']:.1f} |")
    seen = {s for t in table.values() for s in t["per_head_median_by_strength"]}
    strengths = [s for s in STRENGTHS if s in seen]
    if strengths:
        lines += ["", "Per-head median (mm) by expression strength:", "",
                  "| method | " + " | ".join(strengths) + " |",
                  "|---|" + "---|" * len(strengths)]
        for name in order:
            by = table[name]["per_head_median_by_strength"]
            lines.append(f"| {name} | " + " | ".join(fmt(by.get(s)) for s in strengths) + " |")
    challenges = sorted({r["challenge"] for r in results if r.get("challenge")})
    if challenges:
        lines += ["", "Per NoW challenge (median / mean / std mm, pooled over the challenge's "
                  "photos):", "", "| method | " + " | ".join(challenges) + " |",
                  "|---|" + "---|" * len(challenges)]
        for name in order:
            cells = []
            for ch in challenges:
                good = [r["methods"][name] for r in results if r.get("challenge") == ch
                        and "median_mm" in r["methods"].get(name, {})]
                pooled = _pooled(good)
                cells.append("-" if not good else f"{fmt(pooled['median_mm'])} / "
                             f"{fmt(pooled['mean_mm'])} / {fmt(pooled['std_mm'])} ({len(good)})")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    failures = [(r["id"], name, m["error"]) for r in results for name, m in r["methods"].items()
                if "error" in m]
    lines += ["", "Methods: `avatar`: `avatar.build` on the photo (the face fused into the body); "
              "`fitted-body`: the same without the silhouette offsets; `face-regressor`: the "
              "face regressor's head alone (MediaPipe's landmarks only choose the crop); "
              "`face-fit`: the regressor's head refined to the 478 landmarks (the face stage "
              "without the body); `face-detail`: that head with the predicted detail "
              "displacement; `gt-coarse`: the true head without its fine "
              "displacement (what detail adds); `gt-neutral`: the true identity and pose, neutral "
              "expression; `mean-neutral`: the mean Anny face, neutral, in the true pose (the "
              "prior alone). The references need no photo.",
              "", "Published anchors on the real NoW benchmark (different data, for orientation "
              "only): DECA 1.09 / 1.38 / 1.18, MICA 0.91 / 1.14 / 0.95 (median / mean / std mm)."]
    if gen:
        lines += ["", f"Generator: {np.mean(gen):.2f} s per head (sample, mesh, render; "
                  f"{1 / np.mean(gen):.2f} heads/s, one process)."]
    if failures:
        kinds: dict[tuple, list] = {}
        for i, name, e in failures:
            kinds.setdefault((name, e.split(".")[0]), []).append(i)
        lines += ["", f"Failures ({len(failures)}): " + "; ".join(
            f"{name}: {e} ({len(which)}: {', '.join(which)})"
            for (name, e), which in kinds.items())]
    combos = sorted({f"{m.get('surface')}; stages run: {', '.join(m.get('stages_run', []))}"
                     for r in results for m in r["methods"].values() if "surface" in m})
    if combos:
        lines += ["", "Built surfaces scored: " + " | ".join(combos) + "."]
    lines += ["", "Provenance: " + json.dumps({k: provenance[k] for k in (
        "config_sha256", "python", "levels", "size", "camera", "crop", "crop_radius_m",
        "scan_points", "seed")})]
    for run in provenance["runs"]:
        lines += ["", f"Run {run['started']}: heads {run['heads']}, git {run['git']}, "
                  f"config {run['config_sha256'][:12]}, weights "
                  f"{ {k: v[:12] for k, v in run['weights'].items()} or 'none'}, modified "
                  f"files {', '.join(run['modified_files']) or 'none'}."
                  + (f" Note: {run['note']}." if run.get("note") else "")]
    (out / "report.md.part").write_text("\n".join(lines) + "\n")
    os.replace(out / "report.md.part", out / "report.md")
    _plot(results, table, order, out / "report.png")
    return table


def _plot(results, table, order, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"avatar": "#d9534f", "fitted-body": "#f0ad4e", "gt-coarse": "#5cb85c",
               "gt-neutral": "#5bc0de", "mean-neutral": "#777777"}
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    x = np.arange(len(order))
    for k, (key, label) in enumerate((("median_mm", "median"), ("mean_mm", "mean"),
                                      ("std_mm", "std"))):
        vals = [table[m][key] or 0.0 for m in order]
        axes[0].bar(x + (k - 1) * 0.27, vals, 0.27, label=label,
                    color=["#333333", "#888888", "#cccccc"][k])
    axes[0].set_xticks(x, order, rotation=20)
    axes[0].set_ylabel("mm (pooled)")
    axes[0].set_title("NoW-style scan-to-mesh error")
    axes[0].legend(fontsize=8)
    data = [[r["methods"][m]["median_mm"] for r in results
             if m in r["methods"] and "median_mm" in r["methods"][m]] for m in order]
    box = axes[1].boxplot(data, patch_artist=True)
    for patch, m in zip(box["boxes"], order):
        patch.set_facecolor(colours.get(m, "#999999"))
    axes[1].set_xticks(np.arange(1, len(order) + 1), order, rotation=20)
    axes[1].set_ylabel("per-head median, mm")
    axes[1].set_title("per head")
    strengths = tuple(STRENGTHS)
    for m in order:
        by = table[m]["per_head_median_by_strength"]
        ys = [by.get(s, np.nan) for s in strengths]
        axes[2].plot(strengths, ys, "o-", label=m, color=colours.get(m, "#999999"))
    axes[2].set_ylabel("per-head median, mm")
    axes[2].set_title("by expression strength")
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".part.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", nargs="?", default=None,
                        help="N synthetic heads, or a NoW-like folder (omit with --now)")
    parser.add_argument("--now", type=Path, default=None,
                        help="NoW's validation layout (imagepathsvalidation.txt, scans/, "
                        "scans_lmks_onlypp/, NoW_Dataset/final_release_version/iphone_pictures/)")
    parser.add_argument("--now-list", type=Path, default=None,
                        help="the image list (default NOW/imagepathsvalidation.txt)")
    parser.add_argument("--now-unit", type=float, default=0.001,
                        help="metres per unit of the scans and landmarks (NoW: mm, 0.001)")
    parser.add_argument("--now-crop", choices=("now", "sphere"), default=None,
                        help="the scan's crop: NoW's sphere from its landmarks, or "
                        "--crop-radius round their mean (default: now with --now, else sphere)")
    parser.add_argument("--seed", type=int, default=900000, help="first synthetic seed")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--preset", default="balanced")
    parser.add_argument("--scan-hair", action="store_true",
                        help="synthetic heads: score against the head's outer surface, the hair "
                        "cap included (with a --crop-radius that takes the whole head, e.g. "
                        "0.15: the head's shape beyond the face)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                        help="a configuration setting over the preset (repeatable), e.g. "
                        "hair.enabled=false")
    parser.add_argument("--methods", default="avatar,gt-coarse,gt-neutral,mean-neutral",
                        help=f"comma-separated, of {', '.join(METHODS)}")
    parser.add_argument("--levels", type=int, default=2, help="subdivisions of the GT head")
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--degrade", action="store_true",
                        help="synthetic heads: add what real photos have (hands, phones, "
                             "glasses, harsh light, low resolution, strong JPEG; "
                             "avatar.synth.degrade) to each photo, seeded by the head")
    parser.add_argument("--camera", choices=("ortho", "persp"), default=None,
                        help="default: drawn per head")
    parser.add_argument("--crop", type=float, default=None,
                        help="image side in face sizes; default: drawn per head in [1.2, 1.8]")
    parser.add_argument("--crop-radius", type=float, default=0.095, help="metres")
    parser.add_argument("--scan-points", type=int, default=None,
                        help="scan vertices measured from (default 10,000; with --now all: 0)")
    parser.add_argument("--save-data", type=Path, default=None,
                        help="also write the synthetic heads in the NoW-like layout here")
    parser.add_argument("--save-now", type=Path, default=None,
                        help="also write the synthetic heads in NoW's own layout here")
    args = parser.parse_args(argv)
    if (args.data is None) == (args.now is None):
        parser.error("give either DATA_OR_COUNT or --now DIR")
    if args.scan_points is None:
        args.scan_points = 0 if args.now is not None else 10_000
    if args.now_crop is None:
        args.now_crop = "now" if args.now is not None else "sphere"
    import torch

    from avatar.batch import config_sha256
    from avatar.config import preset, with_settings

    torch.set_num_threads(1)
    methods = [m for m in args.methods.split(",") if m]
    unknown = set(methods) - set(METHODS)
    if unknown:
        parser.error(f"unknown methods {sorted(unknown)}; known: {', '.join(METHODS)}")
    synthetic = args.data is not None and args.data.isdigit()
    items = {}
    if args.now is not None:
        from avatar.eval.now import NowError, now_items

        try:
            listed = now_items(args.now, args.now_list)
        except NowError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        ids = []
        for k, it in enumerate(listed):
            hid = it.file_id or f"line_{k + 1:05d}"
            ids.append(hid)
            items[hid] = it
        out = args.out or (args.now / "evaluation")
        dropped = [m for m in methods if m in REFERENCES]
        methods = [m for m in methods if m not in REFERENCES]
        if dropped:
            print(f"note: {', '.join(dropped)} need the synthetic truth (the head's "
                  "parameters), which a NoW folder has not: left out", file=sys.stderr)
        if not methods:
            print(f"error: no photo-based method left to score on {args.now} (give "
                  f"--methods from {', '.join(m for m in METHODS if m not in REFERENCES)})",
                  file=sys.stderr)
            return 2
    elif synthetic:
        ids = [str(args.seed + k) for k in range(int(args.data))]
        out = args.out or Path("faces_evaluation")
    else:
        data = Path(args.data)
        ids = [x.strip() for x in (data / "all.txt").read_text().splitlines() if x.strip()]
        out = args.out or (data / "evaluation")
        methods = [m for m in methods if m not in REFERENCES]
    (out / "heads").mkdir(parents=True, exist_ok=True)
    config = with_settings(preset(args.preset, render=dataclasses.replace(
        preset(args.preset).render, enabled=False)), args.set)
    now_options = None
    if args.now is not None:
        now_options = {"methods": methods, "now_crop": args.now_crop,
                       "crop_radius": args.crop_radius, "scan_points": args.scan_points,
                       "now_unit": args.now_unit, "preset": args.preset}
        todo = [h for h in ids if not _now_done(out / "heads" / f"{h}.json", now_options)]
    else:
        todo = [h for h in ids if not (out / "heads" / f"{h}.json").exists()]
    print(f"{len(ids)} heads, {len(ids) - len(todo)} already done, {len(todo)} to go",
          flush=True)
    if todo:
        with open(out / "runs.jsonl", "a") as fh:
            fh.write(json.dumps(_run_record(args, argv, config, todo)) + "\n")
    model = None
    if todo and synthetic:
        from avatar.synth.heads import load_head_model

        model = load_head_model()
    start = time.perf_counter()
    now_lines = []
    for k, hid in enumerate(todo, 1):
        if args.now is not None:
            it = items[hid]
            if isinstance(it, Exception):
                res = {"id": hid, "key": it.key, "error": f"{type(it).__name__}: {it}",
                       "seconds": 0.0,
                       "methods": {m: {"error": f"{type(it).__name__}: {it}"} for m in methods}}
            else:
                res = evaluate_now(it, config, methods, args)
            res["options"] = now_options
        elif synthetic:
            res, files = evaluate_synthetic(int(hid), config, methods, args, model)
            if args.save_data is not None:
                save_head(args.save_data, hid, files)
            if args.save_now is not None:
                now_lines.append(save_now(args.save_now, hid, files, res["expression"]))
        else:
            res = evaluate_folder(data, hid, config, methods, args)
        target = out / "heads" / f"{hid}.json"
        tmp = target.with_suffix(".json.part")
        tmp.write_text(json.dumps(res, indent=1))
        os.replace(tmp, target)
        a = res["methods"].get("avatar", {})
        eta = (time.perf_counter() - start) / k * (len(todo) - k)
        print(f"[{k}/{len(todo)}] {hid} avatar median "
              f"{a.get('median_mm', float('nan')):.2f} mm {res['seconds']:.0f} s  "
              f"ETA {eta / 60:.1f} min" + (f"  ({a['error'][:60]})" if "error" in a else ""),
              flush=True)
    if args.save_data is not None and synthetic:
        (args.save_data / "all.txt").write_text("\n".join(ids) + "\n")
    if args.save_now is not None and synthetic and now_lines:
        listing = args.save_now / "imagepathsvalidation.txt"
        old = listing.read_text().splitlines() if listing.is_file() else []
        tmp = listing.with_name(listing.name + ".part")
        tmp.write_text("".join(f"{x}\n" for x in dict.fromkeys(old + now_lines)))
        os.replace(tmp, listing)
    if args.now is not None:
        data_text = f"NoW layout `{args.now}` ({len(ids)} photos)"
        scan_text = (f"{'all' if args.scan_points <= 0 else args.scan_points} vertices of the "
                     "scan, cropped to " + ("NoW's sphere from its landmarks"
                                            if args.now_crop == "now" else
                                            f"{args.crop_radius * 100:.1f} cm round the "
                                            "landmarks' mean"))
    else:
        data_text = (f"{len(ids)} synthetic heads (avatar.synth.heads), seeds {ids[0]}..{ids[-1]}"
                     if synthetic else f"`{args.data}`")
        scan_text = (f"{'all' if args.scan_points <= 0 else args.scan_points} vertices of the "
                     + ("skin and the hair cap (the head's outer surface, no cavities)"
                        if args.scan_hair else "skin (no hair, no cavities)") + ", cropped to "
                     + ("NoW's sphere from its landmarks" if args.now_crop == "now" else
                        f"{args.crop_radius * 100:.1f} cm round the landmarks"))
    provenance = {
        "data": data_text,
        "preset": args.preset, "git": git_revision(), "date": time.strftime("%Y-%m-%d"),
        "config_sha256": config_sha256(config), "python": platform.python_version(),
        "runs": [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
        if (out / "runs.jsonl").exists() else [],
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
        "command": "python scripts/evaluate_faces.py " + " ".join(
            sys.argv[1:] if argv is None else argv),
        "scan": scan_text,
        "levels": args.levels, "size": args.size, "degrade": bool(args.degrade),
        "camera": args.camera or "drawn",
        "crop": args.crop or "drawn in [1.2, 1.8]", "crop_radius_m": args.crop_radius,
        "scan_points": args.scan_points, "seed": args.seed, "now_crop": args.now_crop,
    }
    table = summarise(out, ids, provenance)
    tmp = out / "summary.json.part"
    tmp.write_text(json.dumps({"provenance": provenance, "table": table}, indent=2))
    os.replace(tmp, out / "summary.json")
    print((out / "report.md").read_text())
    if args.now is not None:
        results = [json.loads((out / "heads" / f"{h}.json").read_text()) for h in ids
                   if (out / "heads" / f"{h}.json").exists()]
        failed = any("error" in m for r in results for m in r["methods"].values())
        return 10 if failed or len(results) < len(ids) else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())

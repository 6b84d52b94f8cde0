"""Evaluate avatars on THuman2.0-layout scans: Chamfer, P2S, normal error (the ICON protocol).

For every subject of ``DATA/all.txt`` (``DATA/scans/<id>/<id>.obj``) the scan is read by a
tolerant reader, cleaned (non-finite vertices, broken and duplicate faces dropped), wound
outwards and checked (pieces, holes, non-manifold edges: :mod:`avatar.eval.scans`), scaled to
1.8 m and centred. Each view is then either

* rendered here (default): orthographic, 512x512, the scan turned by the view angle about +Y,
  2 m across (as ICON renders), RGBA with the silhouette as alpha; or
* read from ICON's render layout (``--renders DIR``: ``DIR/<id>/render/<deg:03d>.png`` and
  ``DIR/<id>/calib/<deg:03d>.txt``, the ``thuman2_36views`` folder ICON, ECON and SIFU
  evaluate on; :mod:`avatar.eval.icon_layout`),

and built with ``avatar.build``. A view whose person is not found is retried with a margin
round the render (25%, then 50%; MediaPipe misses some tightly framed views); every attempt is
recorded. The prediction is brought into the scan's frame through the pixels (x and y through
both cameras; depth by the surfaces' area-weighted mean depth, since an orthographic photo
fixes none, and a vertex mean would depend on the tessellation) and scored:

* P2S / Chamfer over 1,000 area samples, in ICON units (cm with the subject at 1.8 m), raw and
  after rigid ICP; F-score at 1 cm; the normal error (4 views, 512x512, summed) with its
  per-view values and the sides (90 + 270) apart; the stray surface (share of 10,000 samples of
  the prediction > 5 cm from the scan after ICP); the creases (share of the prediction's edge
  length with a dihedral angle > 60 degrees, seam vertices merged).
* With ``--renders``, also exactly as ICON's ``Evaluator``: the scan through the calib's
  projection into NDC (``--loader-scale`` 100: ICON's THuman2.0 loader holds metres x 100),
  Chamfer / P2S as NDC x 100 over 1,000 samples, the normal error from ICON's four fixed
  cameras over the NDC square: numbers that sit beside ICON / ECON / SIFU's tables (the
  references' in the first view's calib).

Methods, all on the same body fit of each view: ``avatar`` (the build), ``network-no-body``
(the body network trained without body features, when installed), ``fit+offsets``,
``fitted-body``; references that need no photo: ``gt-mc`` (the scan through a winding-number
grid and marching cubes at ``--mc-resolution``: the discretisation floor; only where the
scan's occupancy is reliable, else recorded as skipped with the reason) and ``gt-body`` (the
true body under the clothes: ``DATA/fits/<id>/body.obj``, ICON's ``DATA/smplx/<id>.obj`` or
THuman2.0's ``DATA/fits/<id>/mesh_smplx.obj``, in the scan's frame).

A subject whose scan cannot be read becomes a failed row with its error; a view that cannot be
built, a failed view; the run goes on. Exit status: 0 when every subject succeeded, 10 when
some failed (as ``avatar batch``), 2 for a bad command line or dataset folder.

Writes ``OUT/subjects/<id>.json`` (resumable: subjects done with the same options from the
same scan file, or failed for a reason a rerun cannot change, are skipped; a scan file
replaced since is redone), ``OUT/results.csv``, ``OUT/scans.csv``,
``OUT/report.md``, ``OUT/report.png`` and ``OUT/summary.json`` with provenance (git revision,
config, weights, command), all written atomically.

    python scripts/evaluate_thuman.py DATA [--views 0,120,240] [--limit N | --subjects ID,ID]
        [--renders DIR] [--preset balanced] [--out DIR] [--jobs 2] [--mc-resolution 256]
    python scripts/evaluate_thuman.py DATA --export-icon-layout DIR [--views 0,120,240]
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import io
import json
import logging
import os
import platform
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from avatar.eval.provenance import git_revision
from avatar.eval.thuman import EvalOptions as Options

ROOT = Path(__file__).resolve().parents[1]
EXIT_OK, EXIT_USAGE, EXIT_SOME_FAILED = 0, 2, 10
log = logging.getLogger(__name__)

METRICS = ("chamfer_icon", "p2s_icon", "normal", "normal_side", "fscore", "chamfer_icon_icp",
           "p2s_icon_icp", "stray_5cm", "creases_60")
COLOUR_METRICS = ("colour_l1_front", "colour_l1_unseen", "ssim_front", "ssim_unseen")
ICON_METRICS = ("chamfer_ndc100", "p2s_ndc100", "normal_ndc", "normal_ndc_side",
                "chamfer_ndc100_icp", "p2s_ndc100_icp")
ORDER = ("avatar", "network-no-body", "fit+offsets", "fitted-body", "gt-body", "gt-mc")


# --------------------------------------------------------------------------------------------
# one subject
# --------------------------------------------------------------------------------------------

def _error(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def default_builder(image: np.ndarray, config, name: str):
    """``avatar.build`` on an RGBA array, nothing written."""
    import avatar

    return avatar.build(image, None, config, name=name)


def build_view(rgba: np.ndarray, config, builder, name: str) -> tuple[object, dict]:
    """Build one render, retrying a person not found with a margin round it.

    Returns (the build or None, record: ``attempts`` [{name, pad, result}], ``used`` (the
    attempt that built), ``offset`` (du, dv) of the render in the built image,
    ``image_size`` (w, h) of the built image, ``error`` when no attempt built, ``seconds``).
    """
    import avatar
    from avatar.eval.thuman import DETECTION_ATTEMPTS, detection_input

    record = {"attempts": []}
    for label, pad in DETECTION_ATTEMPTS:
        image, offset = detection_input(rgba, pad)
        t = time.perf_counter()
        try:
            built = builder(image, config, name)
        except avatar.errors.NoPersonError as exc:
            record["attempts"].append({"name": label, "pad": pad, "result": _error(exc),
                                       "seconds": time.perf_counter() - t})
            continue
        except avatar.errors.AvatarError as exc:
            record["attempts"].append({"name": label, "pad": pad, "result": _error(exc),
                                       "seconds": time.perf_counter() - t})
            record["error"] = _error(exc)
            return None, record
        record["attempts"].append({"name": label, "pad": pad, "result": "built",
                                   "seconds": time.perf_counter() - t})
        record.update(used=label, offset=list(offset), image_size=[image.shape[1],
                                                                   image.shape[0]],
                      seconds=time.perf_counter() - t)
        return built, record
    record["error"] = record["attempts"][-1]["result"]
    return None, record


def _processed_size(built, image_size):
    cam = getattr(getattr(built, "fit", None), "camera", None)
    if cam is not None and getattr(cam, "width", None):
        return int(cam.width), int(cam.height)
    return tuple(image_size)


def _candidates(built, config, rgba, baseline, body_faces, build_seconds):
    """(method -> (vertices (V, 3) metres build frame, faces, seconds)), errors."""
    import avatar

    out = {"avatar": (np.asarray(built.mesh.vertices, np.float64), np.asarray(built.mesh.faces),
                      build_seconds)}
    errors = {}
    fit = getattr(built, "fit", None)
    if fit is not None and body_faces is not None:
        out["fit+offsets"] = (np.asarray(fit.vertices, np.float64), body_faces, None)
        out["fitted-body"] = (np.asarray(fit.body_vertices, np.float64), body_faces, None)
        if baseline is not None:
            from avatar.stages.bodynet import reconstruct_body

            t = time.perf_counter()
            try:
                surf = reconstruct_body(baseline, rgba[..., :3], built.mask, fit.camera,
                                        fit.body_vertices, body_faces, config.body_network)
                out["network-no-body"] = (np.asarray(surf.vertices, np.float64), surf.faces,
                                          time.perf_counter() - t)
            except avatar.errors.AvatarError as exc:
                errors["network-no-body"] = {"error": _error(exc)}
    return out, errors


class ViewFrame:
    """How a view's pixels relate to the scan: the render's own camera or ICON's calib."""

    def __init__(self, scan, angle: float, projection=None, loader_scale: float = 100.0):
        from avatar.eval.icon_layout import ndc_per_unit, to_ndc
        from avatar.eval.thuman import RENDER_SIZE, VIEW_HALF_M, rotation_y

        self.scan, self.angle, self.projection = scan, angle, projection
        self.loader_scale = loader_scale
        if projection is None:
            self.px_per_unit = RENDER_SIZE / (2 * VIEW_HALF_M)
            self.gt_view = scan.vertices @ rotation_y(angle).T
        else:
            self.gt_view = to_ndc(scan.file_vertices * loader_scale, projection)
            #: NDC units per metre of the evaluation frame (the scan at 1.8 m)
            self.ndc_per_m = ndc_per_unit(projection) * loader_scale / scan.scale

    def to_eval(self, pv_view: np.ndarray) -> np.ndarray:
        """View-frame points -> the evaluation frame (metres, the scan at 1.8 m)."""
        from avatar.eval.icon_layout import from_ndc
        from avatar.eval.thuman import rotation_y

        if self.projection is None:
            return pv_view @ rotation_y(self.angle)
        return self.scan.from_file(from_ndc(pv_view, self.projection) / self.loader_scale)

    def eval_to_view(self, points: np.ndarray) -> np.ndarray:
        """Evaluation-frame points -> this view's frame (NDC with a calib)."""
        from avatar.eval.icon_layout import to_ndc
        from avatar.eval.thuman import rotation_y

        if self.projection is None:
            return points @ rotation_y(self.angle).T
        return to_ndc(self.scan.to_file(points) * self.loader_scale, self.projection)


def score_icon(pred_ndc, pred_f, gt_ndc, gt_f, ndc_per_m: float, seed: int) -> dict:
    """ICON's ``Evaluator`` numbers in its NDC space: Chamfer / P2S as NDC x 100 over 1,000
    samples (raw and after ICP), the normal error from the fixed cameras over [-1, 1]^2
    (per view and the sides apart), the F-score at 1 cm of the 1.8-m subject."""
    from avatar.eval.metrics import evaluate_shapes, normal_error_fixed, view_breakdown

    s = evaluate_shapes(pred_ndc, pred_f, gt_ndc, gt_f, n=1000, seed=seed,
                        fscore_threshold_m=0.01 * ndc_per_m)
    total, per_view = normal_error_fixed(pred_ndc, pred_f, gt_ndc, gt_f, size=512)
    views = view_breakdown(per_view)
    return {"chamfer_ndc100": float(s["chamfer_cm"]), "p2s_ndc100": float(s["p2s_cm"]),
            "chamfer_ndc100_icp": float(s["chamfer_cm_icp"]),
            "p2s_ndc100_icp": float(s["p2s_cm_icp"]), "fscore_ndc": float(s["fscore"]),
            "normal_ndc": float(total), "normal_ndc_per_view": [float(x) for x in per_view],
            "normal_ndc_side": views["side"], "ndc_per_m": float(ndc_per_m)}


def _score_all(pred_eval, pred_f, scan, frame: ViewFrame | None, seed: int) -> dict:
    from avatar.eval.thuman import score_view

    out = score_view(pred_eval, pred_f, scan.vertices, scan.faces, seed=seed)
    if frame is not None and frame.projection is not None:
        out.update(score_icon(frame.eval_to_view(pred_eval), pred_f, frame.gt_view, scan.faces,
                              frame.ndc_per_m, seed))
    return out


def body_reference(data: Path, sid: str) -> tuple[Path | None, str]:
    """The true body's mesh in the scan's frame, if the dataset has one, and what was looked at."""
    for p in (data / "fits" / sid / "body.obj", data / "smplx" / f"{sid}.obj",
              data / "fits" / sid / "mesh_smplx.obj"):
        if p.is_file():
            return p, str(p.relative_to(data))
    pkl = data / "fits" / sid / "smplx_param.pkl"
    if pkl.is_file():
        return None, ("only fits/<id>/smplx_param.pkl: posing it needs the SMPL-X model; export "
                      "its mesh as fits/<id>/mesh_smplx.obj (the scan's frame)")
    return None, "no body fit in the dataset"


def _references(data: Path, sid: str, scan, opts: Options, frame0: ViewFrame | None) -> dict:
    from avatar.eval.scans import ScanError, prepare_scan
    from avatar.eval.thuman import ReferenceSkipped, mc_reference

    refs = {}
    if not opts.references:
        return {"gt-mc": {"skipped": "references switched off (--no-references)"}}
    path, what = body_reference(data, sid)
    if path is None:
        refs["gt-body"] = {"skipped": what}
    else:
        try:
            body = prepare_scan(path)
            bv = scan.from_file(body.file_vertices)
            refs["gt-body"] = dict(_score_all(bv, body.faces, scan, frame0, seed=0), source=what)
        except (ScanError, ValueError) as exc:
            refs["gt-body"] = {"error": _error(exc), "source": what}
    reliable, why = scan.check.occupancy_reliable
    if not reliable:
        refs["gt-mc"] = {"skipped": why}
        return refs
    t = time.perf_counter()
    try:
        mv, mf, info = mc_reference(scan.vertices, scan.faces, opts.mc_resolution)
    except ReferenceSkipped as exc:
        refs["gt-mc"] = {"skipped": str(exc)}
        return refs
    try:
        refs["gt-mc"] = dict(_score_all(mv, mf, scan, frame0, seed=0), **info,
                             occupancy=why, seconds=time.perf_counter() - t)
    except ValueError as exc:
        refs["gt-mc"] = {"error": _error(exc)}
    return refs


def evaluate_view(scan, angle: float, config, builder, baseline, body_faces,
                  opts: Options, renders: Path | None, sid: str) -> dict:
    """One view of one subject: the render (made or read), the build, every method's scores."""
    from avatar.errors import RenderError
    from avatar.eval.icon_layout import LayoutError, read_calib, read_render, view_files
    from avatar.eval.thuman import render_scan, rotation_y, surface_mean, view_from_pixels

    out: dict = {}
    try:
        if renders is None:
            rgba, matte = render_scan(scan, angle), "the render's alpha (rendered here)"
            frame = ViewFrame(scan, angle)
        else:
            png, txt = view_files(renders, sid, int(round(angle)))
            projection = read_calib(txt)
            rgba, matte = read_render(png)
            if rgba.shape[0] != rgba.shape[1]:
                raise LayoutError(f"{png} is {rgba.shape[1]}x{rgba.shape[0]}: ICON's renders "
                                  "are square (the calib's NDC spans the image both ways)")
            frame = ViewFrame(scan, angle, projection, opts.loader_scale)
    except LayoutError as exc:
        return {"avatar": {"error": _error(exc), "stage": "input"}}
    except RenderError as exc:  # the renderer, not the scan: a rerun may render it
        return {"avatar": {"error": _error(exc), "stage": "render"}}
    built, detection = build_view(rgba, config, builder, name=f"{sid}@{angle:g}")
    detection["matte"] = matte
    if built is None:
        return {"avatar": {"error": detection["error"], "stage": "build",
                           "detection": detection}}
    candidates, errors = _candidates(built, config, rgba, baseline, body_faces,
                                     detection["seconds"])
    out.update(errors)
    camera = built.report["fit"]["camera"]
    size = (rgba.shape[1], rgba.shape[0])
    processed = _processed_size(built, detection["image_size"])
    depth = float(surface_mean(frame.gt_view, scan.faces)[2])  # area-weighted, as below
    px = frame.px_per_unit if frame.projection is None else rgba.shape[1] / 2
    in_eval = {}  # method -> its vertices in the evaluation frame
    for method, (mv, mf, secs) in candidates.items():
        pv_view = view_from_pixels(mv, camera, size, tuple(detection["offset"]), px, depth,
                                   processed_size=processed, pred_faces=np.asarray(mf))
        in_eval[method] = frame.to_eval(pv_view)
        try:
            out[method] = dict(_score_all(in_eval[method], np.asarray(mf), scan, frame,
                                          seed=int(angle)), seconds=secs)
        except ValueError as exc:  # a degenerate prediction: the metrics name the problem
            out[method] = {"error": _error(exc), "stage": "score"}
    if "error" not in out.get("avatar", {}):
        view_vertices = in_eval["avatar"] @ rotation_y(angle).T
        for method, scores in _colour(built, config, view_vertices, scan, angle, opts,
                                      sid).items():
            out.setdefault(method, {}).update(scores)
    verify = built.report.get("verify") or {}
    out["avatar"]["silhouette_iou"] = verify.get("silhouette_iou")
    out["avatar"]["body_network"] = built.report.get("body_network")
    out["avatar"]["detection"] = detection
    return out


def _colour(built, config, view_vertices, scan, angle: float, opts: Options, sid: str) -> dict:
    """Colour from four sides (:mod:`avatar.eval.colour`) of the build's texture and of each
    of ``opts.texture_fills`` re-baked on the same surface: method -> scores (the sheets
    written to ``opts.sheets``). ``view_vertices``: (V, 3) the build's mesh vertices in the
    view frame; every re-baked mesh shares them, its UV seams and faces."""
    from avatar.eval.colour import colour_views, sheet
    from avatar.eval.thuman import rotation_y

    if getattr(built.mesh, "texture", None) is None:  # an injected builder's untextured mesh
        return {}
    meshes = {"avatar": built.mesh}
    if getattr(built, "surface", None) is not None and built.rgb is not None:
        from avatar.stages.texture import textured_mesh

        for fill in opts.texture_fills:
            if fill != config.texture.back_fill:
                meshes[f"avatar[fill={fill}]"], _ = textured_mesh(
                    built.rgb, built.mask, built.surface, built.mesh.skeleton, built.fit.camera,
                    config=dataclasses.replace(config.texture, back_fill=fill))
    gt = scan.vertices @ rotation_y(angle).T
    source, uv, faces = built.mesh.split_by_uv()
    pv = view_vertices[source]
    out = {}
    for method, mesh in meshes.items():
        res = colour_views(pv, faces, uv, mesh.texture, gt, scan.faces, scan.colours,
                           images=opts.sheets is not None)
        if opts.sheets is not None:
            import cv2

            name = method.replace("[", "_").replace("]", "").replace("=", "-")
            ok, png = cv2.imencode(".png", cv2.cvtColor(sheet(res.pop("images")),
                                                        cv2.COLOR_RGB2BGR))
            if ok:
                _write_bytes(Path(opts.sheets) / f"{sid}_{angle:g}_{name}.png", png.tobytes())
        out[method] = {"colour_l1_front": res["front"]["l1"], "ssim_front": res["front"]["ssim"],
                       "colour_l1_unseen": res["unseen"]["l1"],
                       "ssim_unseen": res["unseen"]["ssim"], "colour_by_view": res["by_view"]}
    return out


def evaluate_subject(data: Path, sid: str, config, opts: Options, builder=None) -> dict:
    """One subject: its scan checked, the references, every view. Never raises for a bad
    scan or a failed build: the result's ``status`` (``ok``, ``partial``, ``failed``) says."""
    from avatar.eval.scans import ScanError, prepare_scan

    builder = builder or default_builder
    t0 = time.perf_counter()
    result = {"id": sid, "options": opts.key(), "options_detail": dataclasses.asdict(opts),
              "status": "ok", "references": {}, "views": {}}
    try:
        result["scan_file"] = scan_file_state(data, sid)
        scan = prepare_scan(scan_path(data, sid))
    except ScanError as exc:
        result.update(status="failed", final=True, error=_error(exc), stage="scan",
                      reason=exc.reason, seconds=time.perf_counter() - t0)
        return result
    result["scan_scale"] = scan.scale
    result["scan_check"] = scan.check.to_dict()
    try:
        from avatar.eval.metrics import crease_share

        result["scan_check"]["creases_60"] = crease_share(scan.vertices, scan.faces)["share"]
    except ValueError as exc:
        result["scan_check"]["creases_60"] = None
        log.warning("%s: creases of the scan: %s", sid, exc)
    renders = Path(opts.renders) if opts.renders else None
    frame0 = None
    if renders is not None and opts.views:
        from avatar.eval.icon_layout import LayoutError, read_calib, view_files

        try:
            frame0 = ViewFrame(scan, opts.views[0],
                               read_calib(view_files(renders, sid, int(opts.views[0]))[1]),
                               opts.loader_scale)
        except LayoutError as exc:
            log.warning("%s: references without ICON's units: %s", sid, exc)
    result["references"] = _references(data, sid, scan, opts, frame0)
    body_faces = baseline = None
    if opts.views and builder is default_builder:
        from avatar.body.model import load_body_model

        body_faces = load_body_model().faces
        baseline = _baseline_network(config)
    for angle in opts.views:
        result["views"][f"{angle:g}"] = evaluate_view(scan, angle, config, builder, baseline,
                                                     body_faces, opts, renders, sid)
    failed = [v for v, m in result["views"].items() if "error" in m.get("avatar", {})]
    if failed:
        result["status"] = "failed" if len(failed) == len(opts.views) else "partial"
        result["error"] = "; ".join(f"view {v}: {result['views'][v]['avatar']['error']}"
                                    for v in failed)
        # A person not found, an unusable photo or a failed fit fails again on a rerun.
        result["final"] = all(result["views"][v]["avatar"].get("stage") in ("build", "input")
                              for v in failed)
    result["seconds"] = time.perf_counter() - t0
    return result


def _baseline_network(config):
    """The body network trained without body features (``<name>_nobody``), when installed."""
    from avatar.stages.bodynet import available_networks, load_body_network

    name = f"{config.body_network.network}_nobody"
    if name not in available_networks():
        return None
    return load_body_network(name, config.body_network.threads)


def _write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(obj, indent=1, default=_json_default))
    os.replace(tmp, path)


def _write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(text)
    os.replace(tmp, path)


def _json_default(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    raise TypeError(f"not JSON-able: {type(x).__name__}")


def run_subject(data: Path, sid: str, config, opts: Options, out: Path, builder=None) -> dict:
    """:func:`evaluate_subject`, its JSON written atomically; an unexpected error (a bug, an
    exhausted machine) becomes a failed row with its traceback in the JSON, not a crash."""
    t0 = time.perf_counter()
    try:
        res = evaluate_subject(data, sid, config, opts, builder)
    except Exception as exc:  # the run's boundary: record, never crash the run
        res = {"id": sid, "options": opts.key(), "status": "failed", "final": False,
               "stage": "unexpected", "error": _error(exc),
               "traceback": traceback.format_exc(), "references": {}, "views": {},
               "seconds": time.perf_counter() - t0}
        log.error("%s: unexpected %s (traceback in its JSON)", sid, _error(exc))
    _write_json(out / "subjects" / f"{sid}.json", res)
    return res


def _worker(args):
    data, sid, config_dict, opts, out_dir, threads = args
    import torch

    from avatar.config import config_from_dict

    torch.set_num_threads(threads)
    res = run_subject(Path(data), sid, config_from_dict(config_dict), opts, Path(out_dir))
    return sid, res["status"], res.get("seconds", 0.0), res.get("error")


# --------------------------------------------------------------------------------------------
# the report
# --------------------------------------------------------------------------------------------

def _rows(results: list[dict]) -> list[dict]:
    keys = (*METRICS, *ICON_METRICS, *COLOUR_METRICS)
    rows = []
    for res in results:
        sid = res["id"]
        if res.get("stage") in ("scan", "unexpected"):
            rows.append({"id": sid, "view": "-", "method": "-", "error": res.get("error")})
            continue
        for name, m in res.get("references", {}).items():
            rows.append({"id": sid, "view": "-", "method": name, **{k: m.get(k) for k in keys},
                         "seconds": m.get("seconds"), "skipped": m.get("skipped"),
                         "error": m.get("error")})
        for view, methods in res.get("views", {}).items():
            for name, m in methods.items():
                det = m.get("detection") or {}
                rows.append({"id": sid, "view": view, "method": name,
                             **{k: m.get(k) for k in keys}, "seconds": m.get("seconds"),
                             "detection": det.get("used"), "error": m.get("error")})
    return rows


def _table(rows: list[dict]) -> dict:
    table = {}
    for r in rows:
        if r["method"] == "-":
            continue
        t = table.setdefault(r["method"], {"rows": []})
        t["rows"].append(r)
    out = {}
    for name, t in table.items():
        rs = t["rows"]
        good = [r for r in rs if r.get("chamfer_icon") is not None
                or r.get("colour_l1_front") is not None]
        out[name] = {"n": len(good), "failed": sum(1 for r in rs if r.get("error")),
                     "skipped": sum(1 for r in rs if r.get("skipped"))}
        for k in (*METRICS, *ICON_METRICS, *COLOUR_METRICS, "seconds"):
            vals = [r[k] for r in good if r.get(k) is not None]
            out[name][k] = float(np.mean(vals)) if vals else None
    return out


def _fmt(x, p=3, pct=False):
    if x is None:
        return "-"
    return f"{100 * x:.{max(p - 2, 1)}f}%" if pct else f"{x:.{p}f}"


def summarise(out: Path, ids, provenance: dict) -> tuple[dict, dict]:
    """Read the subjects' JSON, write results.csv, scans.csv, report.md, report.png:
    (table, counts)."""
    results = []
    for sid in ids:
        path = out / "subjects" / f"{sid}.json"
        if path.exists():
            results.append(json.loads(path.read_text()))
    rows = _rows(results)
    fields = ["id", "view", "method", *METRICS, *ICON_METRICS, *COLOUR_METRICS, "seconds",
              "detection", "skipped", "error"]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: r.get(k) for k in fields})
    _write_text(out / "results.csv", buf.getvalue())
    scan_fields = ["id", "status", "scan_status", "vertices", "faces", "components", "holes",
                   "hole_area_share", "non_manifold_edges", "rewound_faces", "volume_m3",
                   "gt_mc", "issues", "error"]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=scan_fields)
    writer.writeheader()
    scan_lines = []
    for res in results:
        c = res.get("scan_check") or {}
        mc = res.get("references", {}).get("gt-mc", {})
        mc_text = ("skipped: " + mc["skipped"]) if "skipped" in mc else \
            ("error: " + mc["error"]) if "error" in mc else ("computed" if mc else "-")
        row = {"id": res["id"], "status": res["status"], "scan_status": c.get("status", "failed"),
               **{k: c.get(k) for k in scan_fields[3:11]}, "gt_mc": mc_text,
               "issues": "; ".join(c.get("issues", [])), "error": res.get("error")}
        writer.writerow(row)
        scan_lines.append(f"| {res['id']} | {res['status']} | "
                          f"{row['scan_status']} | {row['issues'] or '-'} | {mc_text} | "
                          f"{(res.get('error') or '-')[:160]} |")
    _write_text(out / "scans.csv", buf.getvalue())
    table = _table(rows)
    counts = {s: sum(1 for r in results if r["status"] == s) for s in ("ok", "partial", "failed")}
    counts["missing"] = len(ids) - len(results)
    order = [m for m in ORDER if m in table] + sorted(set(table) - set(ORDER))
    renders = provenance.get("renders")
    lines = ["# THuman-layout evaluation", "",
             f"Data: `{provenance['data']}`"
             + (f", renders `{renders}` (ICON's layout)" if renders else ", rendered here")
             + f"; {len(ids)} subjects ({counts['ok']} ok, {counts['partial']} partial, "
             f"{counts['failed']} failed"
             + (f", {counts['missing']} not run" if counts["missing"] else "")
             + f"), views {provenance['views']}, preset `{provenance['preset']}`; git "
             f"{provenance['git']}; {provenance['date']}.", "",
             "Command: `" + provenance["command"] + "`", "",
             "Units: Chamfer and P2S in ICON units (cm with the subject scaled to 1.8 m); normal: "
             "the ICON normal error summed over 4 views (`side`: the 90 + 270 views); F-score at "
             "1 cm. `_icp`: after rigid ICP. Stray: share of the surface > 5 cm from the scan "
             "after ICP; creases: share of the edge length with a dihedral angle > 60 degrees.",
             "", "| method | n | failed | Chamfer | P2S | Normal | Normal side | F@1cm | "
             "Chamfer (ICP) | P2S (ICP) | Stray >5cm | Creases >60° | s / build |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name in [m for m in order if table[m]["chamfer_icon"] is not None
                 or table[m]["colour_l1_front"] is None]:
        t = table[name]
        lines.append(f"| {name} | {t['n']} | {t['failed']}"
                     + (f" (+{t['skipped']} skipped)" if t["skipped"] else "")
                     + f" | {_fmt(t['chamfer_icon'])} | {_fmt(t['p2s_icon'])} | "
                     f"{_fmt(t['normal'], 4)} | {_fmt(t['normal_side'], 4)} | "
                     f"{_fmt(t['fscore'])} | {_fmt(t['chamfer_icon_icp'])} | "
                     f"{_fmt(t['p2s_icon_icp'])} | {_fmt(t['stray_5cm'], 3, True)} | "
                     f"{_fmt(t['creases_60'], 3, True)} | {_fmt(t['seconds'], 2)} |")
    if any(table[m]["chamfer_ndc100"] is not None for m in order):
        lines += ["", "ICON's own numbers (its `Evaluator`: the calib's projection, NDC x 100, "
                  "1,000 samples; the normal error from its four fixed cameras over the NDC "
                  "square). One NDC unit is 102.4 cm of a 1.8-m subject at ICON's render "
                  "settings, so these distances are 0.977 x the ICON units above.", "",
                  "| method | n | Chamfer | P2S | Normal | Normal side | Chamfer (ICP) | "
                  "P2S (ICP) |", "|---|---|---|---|---|---|---|---|"]
        for name in order:
            t = table[name]
            if t["chamfer_ndc100"] is None:
                continue
            lines.append(f"| {name} | {t['n']} | {_fmt(t['chamfer_ndc100'])} | "
                         f"{_fmt(t['p2s_ndc100'])} | {_fmt(t['normal_ndc'], 4)} | "
                         f"{_fmt(t['normal_ndc_side'], 4)} | {_fmt(t['chamfer_ndc100_icp'])} | "
                         f"{_fmt(t['p2s_ndc100_icp'])} |")
    colour = [m for m in order if table[m]["colour_l1_front"] is not None]
    if colour:
        colour_views = _view_colours(results)
        lines += ["", "Colour (`avatar.eval.colour`): the textured avatar and the scan's colours "
                  "rendered unlit from the photo's side (0°) and from 90°, 180° and 270° "
                  "(`unseen`: their mean); L1 in sRGB over 0..1 on the pixels both cover, SSIM "
                  "over their union. `avatar[fill=...]`: the same build's surface re-baked with "
                  "another texture fill.", "",
                  "| method | n | L1 front | L1 unseen | SSIM front | SSIM unseen | L1 0° | "
                  "L1 90° | L1 180° | L1 270° |", "|---|---|---|---|---|---|---|---|---|---|"]
        for name in colour:
            t, v = table[name], colour_views.get(name, {})
            lines.append(f"| {name} | {t['n']} | {_fmt(t['colour_l1_front'], 4)} | "
                         f"{_fmt(t['colour_l1_unseen'], 4)} | {_fmt(t['ssim_front'], 4)} | "
                         f"{_fmt(t['ssim_unseen'], 4)} | "
                         + " | ".join(_fmt(v.get(y), 4) for y in ("0", "90", "180", "270"))
                         + " |")
    per_view = _view_normals(results)
    if per_view:
        views = sorted({v for m in per_view.values() for v in m}, key=float)
        lines += ["", "Normal error per view of the normal maps (mean; the normal error is "
                  "their sum):", "", "| method | " + " | ".join(f"{v}°" for v in views) + " |",
                  "|---|" + "---|" * len(views)]
        for name in [m for m in order if m in per_view]:
            lines.append(f"| {name} | " + " | ".join(_fmt(per_view[name].get(v), 4)
                                                    for v in views) + " |")
    det = _detection(results)
    lines += ["", "Detection per view (builds that found their person; on the render as it is, "
              "or after a margin was added round it):", "",
              "| view | views | as rendered | padded 25% | padded 50% | not found | other "
              "failure |", "|---|---|---|---|---|---|---|"]
    for view in sorted(det, key=float):
        d = det[view]
        lines.append(f"| {view}° | {d['total']} | {d.get('as rendered', 0)} | "
                     f"{d.get('padded 25%', 0)} | {d.get('padded 50%', 0)} | {d['not_found']} | "
                     f"{d['other']} |")
    lines += ["", "Scans (`warning`: usable, see the issues; references needing a closed "
              "surface only where its occupancy is reliable):", "",
              "| id | subject | scan | issues | gt-mc | error |", "|---|---|---|---|---|---|",
              *scan_lines]
    lines += ["", "Methods: `avatar`: the full build (with the body network when installed); "
              "`network-no-body`: the same network architecture trained without the body-relative "
              "features, on the same fit; `fit+offsets`: the fitted body with its silhouette "
              "offsets (the avatar without a body network); `fitted-body`: the naked fitted Anny "
              "body; `gt-body`: the true body under the clothes (no photo involved: the best a "
              "body-only method could do); `gt-mc`: the scan itself through marching cubes (the "
              "discretisation floor).", "",
              "Provenance: " + json.dumps({k: provenance[k] for k in (
                  "config_sha256", "weights", "python", "machine", "options")})]
    _write_text(out / "report.md", "\n".join(lines) + "\n")
    _plot(table, [m for m in order if table[m]["chamfer_icon"] is not None], out / "report.png")
    return table, counts


def _view_normals(results) -> dict:
    acc: dict = {}
    for res in results:
        for methods in res.get("views", {}).values():
            for name, m in methods.items():
                pv = m.get("normal_per_view")
                if pv:
                    for yaw, e in zip(("0", "90", "180", "270"), pv):
                        acc.setdefault(name, {}).setdefault(yaw, []).append(e)
    return {n: {v: float(np.mean(x)) for v, x in d.items()} for n, d in acc.items()}


def _view_colours(results) -> dict:
    acc: dict = {}
    for res in results:
        for methods in res.get("views", {}).values():
            for name, m in methods.items():
                for yaw, c in (m.get("colour_by_view") or {}).items():
                    if c.get("l1") is not None:
                        acc.setdefault(name, {}).setdefault(yaw, []).append(c["l1"])
    return {n: {v: float(np.mean(x)) for v, x in d.items()} for n, d in acc.items()}


def _detection(results) -> dict:
    det: dict = {}
    for res in results:
        for view, methods in res.get("views", {}).items():
            a = methods.get("avatar", {})
            d = det.setdefault(view, {"total": 0, "not_found": 0, "other": 0})
            d["total"] += 1
            rec = a.get("detection") or {}
            if rec.get("used"):
                d[rec["used"]] = d.get(rec["used"], 0) + 1
            elif "NoPersonError" in (a.get("error") or ""):
                d["not_found"] += 1
            elif a.get("error"):
                d["other"] += 1
    return det


def _plot(table: dict, order, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(17, 3.8))
    for ax, key, label in zip(axes, ("chamfer_icon", "p2s_icon", "normal", "stray_5cm"),
                              ("Chamfer (ICON cm)", "P2S (ICON cm)", "Normal error",
                               "Stray surface > 5 cm")):
        vals = [table[m][key] or 0.0 for m in order]
        ax.bar(order, vals, color=["#d9534f", "#9b59b6", "#f0ad4e", "#e67e22", "#5bc0de",
                                   "#5cb85c", "#777777"][:len(order)])
        ax.set_title(label)
        ax.tick_params(axis="x", rotation=20)
        for i, val in enumerate(vals):
            ax.text(i, val, f"{val:.2f}" if key != "stray_5cm" else f"{100 * val:.1f}%",
                    ha="center", va="bottom", fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".part.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


# --------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------

def select_subjects(data: Path, subjects: str | None, limit: int | None) -> list[str]:
    """Ids of ``DATA/all.txt`` (or, without it, of ``DATA/scans/*``), in its order:
    ``subjects`` (comma-separated) picks by id, ``limit`` keeps the first N.

    Raises:
        ValueError: no dataset there, or ids not in it (named).
    """
    listing = data / "all.txt"
    if listing.is_file():
        ids = [x.strip() for x in listing.read_text(errors="replace").splitlines() if x.strip()]
    elif (data / "scans").is_dir():
        ids = sorted(p.name for p in (data / "scans").iterdir() if p.is_dir())
    else:
        raise ValueError(f"{data} is not a THuman2.0-layout folder: it has neither all.txt nor "
                         "scans/ (expected all.txt and scans/<id>/<id>.obj)")
    if subjects:
        wanted = [s.strip() for s in subjects.split(",") if s.strip()]
        unknown = [s for s in wanted if s not in ids]
        if unknown:
            raise ValueError(f"subjects not in {listing if listing.is_file() else data / 'scans'}: "
                             f"{', '.join(unknown)}")
        ids = wanted
    return ids[:limit] if limit else ids


def scan_path(data: Path, sid: str) -> Path:
    """A subject's scan in the THuman2.0 layout: ``DATA/scans/<id>/<id>.obj``."""
    return data / "scans" / sid / f"{sid}.obj"


def scan_file_state(data: Path, sid: str) -> list[int] | None:
    """[size in bytes, modification time in ns] of a subject's scan file (None: no such
    file): a result made from another state of the file is redone."""
    try:
        st = scan_path(data, sid).stat()
    except OSError:
        return None
    return [int(st.st_size), int(st.st_mtime_ns)]


def _done(out: Path, data: Path, sid: str, opts: Options) -> bool:
    """Whether a subject's result stands: made with the same options from the scan file as
    it is now, and either ok or failed for a reason a rerun cannot change."""
    path = out / "subjects" / f"{sid}.json"
    if not path.is_file():
        return False
    try:
        res = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    if res.get("options") != opts.key() or res.get("scan_file") != scan_file_state(data, sid):
        return False
    return res.get("status") == "ok" or bool(res.get("final"))


def export_icon_layout(data: Path, ids, views, target: Path, ortho_ratio: float | None = None):
    """Render the selected scans into ICON's layout (render/, calib/) under ``target``
    (``ortho_ratio`` None: ICON's 0.4 at 512 px): yields (id, None or the error that kept it
    out)."""
    from avatar.eval.icon_layout import write_layout
    from avatar.eval.scans import ScanError, prepare_scan

    for sid in ids:
        try:
            scan = prepare_scan(scan_path(data, sid))
        except ScanError as exc:
            yield sid, _error(exc)
            continue
        write_layout(scan, target, sid, [int(round(v)) for v in views], ortho_ratio=ortho_ratio)
        yield sid, None


def main(argv=None, builder=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", type=Path)
    parser.add_argument("--views", default="0,120,240", help="degrees, comma-separated ('' for "
                        "none: check the scans and the references only)")
    parser.add_argument("--limit", type=int, default=None, help="the first N subjects")
    parser.add_argument("--subjects", default=None, help="ids, comma-separated")
    parser.add_argument("--renders", type=Path, default=None,
                        help="ICON's render layout (<id>/render/<deg:03d>.png, calib/...)")
    parser.add_argument("--loader-scale", type=float, default=100.0,
                        help="scan units -> the units ICON's calib expects (THuman2.0: 100)")
    parser.add_argument("--export-icon-layout", type=Path, default=None,
                        help="render the scans into ICON's layout here and stop")
    parser.add_argument("--export-ortho-ratio", type=float, default=None,
                        help="the exported calibs' ortho_ratio (default ICON's 0.4 at 512 px; "
                        "0.390625 frames the person as this script's own renders do)")
    parser.add_argument("--preset", default="balanced")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                        help="a configuration setting over the preset (repeatable), e.g. "
                        "body_network.smooth_cells=1.0")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--mc-resolution", type=int, default=256)
    parser.add_argument("--no-references", action="store_true",
                        help="skip gt-mc and gt-body")
    parser.add_argument("--texture-fills", default="",
                        help="texture fills to re-bake and score for colour beside the build's "
                        "own, comma-separated (completed, projected, mean)")
    parser.add_argument("--sheets", action="store_true",
                        help="write each view's colour sheet (avatar above scan, 0/90/180/270) "
                        "to OUT/sheets")
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        ids = select_subjects(args.data, args.subjects, args.limit)
        views = tuple(float(x) for x in args.views.split(",") if x.strip())
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.renders is not None and not args.renders.is_dir():
        print(f"error: --renders {args.renders} is not a folder (ICON's layout: "
              "<id>/render/<deg:03d>.png and <id>/calib/<deg:03d>.txt)", file=sys.stderr)
        return EXIT_USAGE
    if args.export_icon_layout is not None:
        from avatar.errors import RenderError

        failed = 0
        try:
            for sid, error in export_icon_layout(args.data, ids, views, args.export_icon_layout,
                                                 args.export_ortho_ratio):
                failed += error is not None
                print(f"{sid}: " + (f"not exported: {error}" if error else
                                    f"{len(views)} views -> {args.export_icon_layout / sid}"),
                      flush=True)
        except RenderError as exc:  # the renderer itself: no scan can be exported
            print(f"error: {exc}", file=sys.stderr)
            return exc.exit_code
        return EXIT_SOME_FAILED if failed else EXIT_OK
    from avatar.batch import config_sha256
    from avatar.config import preset

    from avatar.config import BACK_FILLS

    fills = tuple(x.strip() for x in args.texture_fills.split(",") if x.strip())
    unknown = [x for x in fills if x not in BACK_FILLS]
    if unknown:
        print(f"error: unknown --texture-fills {', '.join(unknown)}: choose from "
              f"{', '.join(BACK_FILLS)}", file=sys.stderr)
        return EXIT_USAGE
    out = args.out or (args.data / "evaluation")
    opts = Options(views=views, mc_resolution=args.mc_resolution,
                   renders=str(args.renders.resolve()) if args.renders else None,
                   loader_scale=args.loader_scale, references=not args.no_references,
                   texture_fills=fills, sheets=str(out / "sheets") if args.sheets else None)
    (out / "subjects").mkdir(parents=True, exist_ok=True)
    from avatar.config import with_settings
    from avatar.errors import ConfigError

    try:
        config = with_settings(preset(args.preset, render=dataclasses.replace(
            preset(args.preset).render, enabled=False)), args.set)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    todo = [sid for sid in ids if not _done(out, args.data, sid, opts)]
    print(f"{len(ids)} subjects, {len(ids) - len(todo)} already done, {len(todo)} to go",
          flush=True)
    threads = max(1, (os.cpu_count() or 1) // max(1, args.jobs))
    start = time.perf_counter()

    def progress(k, sid, status, secs, error):
        eta = (time.perf_counter() - start) / k * (len(todo) - k)
        print(f"[{k}/{len(todo)}] {sid} {status} {secs:.0f} s  ETA {eta / 60:.1f} min"
              + (f"  ({error[:120]})" if error else ""), flush=True)

    if args.jobs > 1 and todo and builder is None:
        import multiprocessing

        tasks = [(str(args.data), sid, config.to_dict(), opts, str(out), threads) for sid in todo]
        with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
            for k, res in enumerate(pool.imap_unordered(_worker, tasks), 1):
                progress(k, *res)
    else:
        for k, sid in enumerate(todo, 1):
            res = run_subject(args.data, sid, config, opts, out, builder)
            progress(k, sid, res["status"], res.get("seconds", 0.0), res.get("error"))
    weights = sorted((ROOT / "models").glob("weights/*"))
    provenance = {
        "data": str(args.data), "renders": opts.renders, "views": args.views,
        "preset": args.preset, "settings": list(args.set), "git": git_revision(), "date": time.strftime("%Y-%m-%d"),
        "config_sha256": config_sha256(config),
        "weights": {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in weights},
        "python": platform.python_version(),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
        "options": dataclasses.asdict(opts),
        "command": "python scripts/evaluate_thuman.py " + " ".join(
            sys.argv[1:] if argv is None else argv),
    }
    table, counts = summarise(out, ids, provenance)
    _write_json(out / "summary.json", {"provenance": provenance, "table": table,
                                       "subjects": counts})
    print((out / "report.md").read_text())
    return EXIT_OK if counts["ok"] == len(ids) else EXIT_SOME_FAILED


if __name__ == "__main__":
    sys.exit(main())

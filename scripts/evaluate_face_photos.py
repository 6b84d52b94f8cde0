"""The face on real photos: landmark reprojection error and renders of the fused avatar.

For each photo: ``avatar.build`` (``--preset``), then the fitted head's 478 landmarks projected
into the photo against MediaPipe's, as fractions of the inter-ocular distance (outer eye
corners): mean over the landmarks the fit uses, and over the inner face only (the face-oval
points excluded: MediaPipe puts them on the silhouette, which slides over the surface as the
head turns). Writes ``OUT/photos.json`` and ``OUT/sheet.png`` (per photo: the input's face,
the fused avatar's face front / 3/4 / profile, and shaded closed / jaw open).

    python scripts/evaluate_face_photos.py photo1.jpg photo2.png ... --out benchmarks/faces/photos
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def _tile(images, height: int):
    import cv2

    out = []
    for img in images:
        scale = height / img.shape[0]
        out.append(cv2.resize(img, (max(1, round(img.shape[1] * scale)), height),
                              interpolation=cv2.INTER_AREA))
    return np.concatenate(out, axis=1)


def main(argv=None) -> int:
    import cv2

    import avatar
    from avatar.config import preset
    from avatar.errors import AvatarError
    from avatar.face.model import load_face_model
    from avatar.fitting.face import landmark_error_iod

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("photos", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, default=Path("face_photos"))
    parser.add_argument("--preset", default="balanced")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    fm = load_face_model()
    rows, strips = [], []
    for path in args.photos:
        t = time.perf_counter()
        try:
            built = avatar.build(path, args.out / "builds", preset(args.preset), force=True)
        except AvatarError as exc:
            rows.append({"photo": path.name, "error": f"{type(exc).__name__}: {exc}"})
            print(f"{path.name}: {rows[-1]['error']}", flush=True)
            continue
        rep = built.report
        row = {"photo": path.name, "framing": rep["plan"]["framing"],
               "stages": {s["name"]: s["run"] for s in rep["plan"]["stages"]},
               "seconds": round(time.perf_counter() - t, 2), "mesh": rep["mesh"]}
        if built.face is not None:
            lm = built.face.fit
            err = landmark_error_iod(fm, lm.params, _landmarks(built))
            row.update(iod_px=round(lm.iod_px, 1), landmark_error_iod=round(err["mean"], 4),
                       landmark_error_iod_inner=round(err["inner"], 4),
                       landmark_error_iod_median=round(err["median"], 4),
                       regressor=rep["face"]["regressor"], detail=rep["face"]["detail"],
                       regressor_landmark_error_iod=None if built.face.start_params is None
                       else round(landmark_error_iod(fm, built.face.start_params,
                                                     _landmarks(built))["mean"], 4),
                       face_seconds=rep["face"]["seconds"],
                       fusion_seconds=rep["face"]["fusion"]["seconds"],
                       network_field_seconds=rep["face"]["fusion"].get("network_field_seconds"),
                       timings=rep["timings_s"])
            pv = built.face.placed.vertices
            margin = 0.03
            box = (pv.min(axis=0) - margin, pv.max(axis=0) + margin)
            row["head_self_intersections"] = self_intersections(built.mesh.vertices,
                                                                built.mesh.faces, *box)
            # The same box of the avatar built without the face stage: what the body had.
            import dataclasses

            cfg = preset(args.preset)
            plain = avatar.build(path, None, dataclasses.replace(
                cfg, face=dataclasses.replace(cfg.face, enabled=False),
                render=dataclasses.replace(cfg.render, enabled=False)))
            row["head_self_intersections_without_face"] = self_intersections(
                plain.mesh.vertices, plain.mesh.faces, *box)
            r = built.renders
            box = built.face.fit.landmarks_2d
            lo, hi = box.min(axis=0), box.max(axis=0)
            c, half = (lo + hi) / 2, 0.8 * float(np.max(hi - lo))
            rgb = avatar.stages.io.load_image(path).rgb
            s = rgb.shape[0] / built.mask.shape[0]
            u0, v0 = np.maximum(((c - half) * s).astype(int), 0)
            u1, v1 = ((c + half) * s).astype(int)
            crop = np.ascontiguousarray(rgb[v0:v1, u0:u1])
            views = [crop] + [r[k] for k in ("face_front", "face_34", "face_profile",
                                               "face_jaw_open") if k in r]
            strips.append(_tile(views, 256))
        rows.append(row)
        print(json.dumps(row)[:400], flush=True)
    (args.out / "photos.json").write_text(json.dumps(rows, indent=1))
    if strips:
        width = max(s.shape[1] for s in strips)
        sheet = np.concatenate([np.pad(s, ((0, 0), (0, width - s.shape[1]), (0, 0)))
                                for s in strips], axis=0)
        cv2.imwrite(str(args.out / "sheet.png"), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    return 0


def self_intersections(vertices: np.ndarray, faces: np.ndarray, lo: np.ndarray,
                       hi: np.ndarray) -> int:
    """Pairs of intersecting faces among those with a vertex inside the box [lo, hi] (libigl's
    CGAL-based detection: used for checking only, never by the toolkit itself)."""
    import igl.copyleft.cgal

    v = np.asarray(vertices, np.float64)
    inside = np.all((v >= lo) & (v <= hi), axis=1)
    f = np.asarray(faces, np.int64)
    f = f[inside[f].any(axis=1)]
    if not len(f):
        return 0
    used, inv = np.unique(f, return_inverse=True)
    pairs = igl.copyleft.cgal.remesh_self_intersections(
        np.ascontiguousarray(v[used]), np.ascontiguousarray(inv.reshape(-1, 3)),
        detect_only=True)[2]
    return int(len(pairs))


def _landmarks(built) -> np.ndarray:
    """MediaPipe's landmarks the build fitted (from the fit's record of them)."""
    return built.face.landmarks


if __name__ == "__main__":
    sys.exit(main())

"""Build photos and lay out what a reader needs to judge them: the photo, the overlay, and the
front / side / back renders (textured and shaded), one row per photo, with the silhouette IoU.

With ``--fills``, the avatar from every side instead, one row per texture fill: each photo
built once, its surface baked with each fill (e.g. the earlier ``projected`` rule and today's
``completed``) and rendered unlit from 0, 45, 90, 180 and 270 degrees, with the head from 45
and 90 degrees when the build fitted a face; the texture stage's time and the regions it
completed in the JSON.

    python scripts/photo_sheet.py OUT.png PHOTO [PHOTO ...] [--preset balanced] [--json OUT.json]
        [--fills projected,completed] [--set body_network.smooth_cells=1.5 ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np


def _fit(img: np.ndarray, h: int) -> np.ndarray:
    return cv2.resize(img, (max(1, round(img.shape[1] * h / img.shape[0])), h),
                      interpolation=cv2.INTER_AREA)


YAWS = (0, 45, 90, 180, 270)
FACE_YAWS = (45, 90)


def _views(mesh, centre, half, yaws, size):
    from avatar.render import get_renderer, look_from

    source, uv, faces = mesh.split_by_uv()
    views = [(look_from(centre, yaw), half, half, (size, size)) for yaw in yaws]
    return [img for img, _, _ in get_renderer().render_views(
        mesh.vertices[source], faces, views, uv=uv, texture=mesh.texture, encode=False)]


def texture_rows(photos, fills, preset_name: str, size: int, settings=()):
    """One row per photo and fill: the photo, the avatar from each of :data:`YAWS` and the
    head from :data:`FACE_YAWS`. Returns (rows, summary)."""
    import avatar
    from avatar.config import preset, with_settings
    from avatar.stages.io import load_image
    from avatar.stages.texture import textured_mesh

    base = with_settings(preset(preset_name), settings)
    config = dataclasses.replace(base, render=dataclasses.replace(base.render, enabled=False))
    rows, summary = [], {}
    for photo in photos:
        try:
            built = avatar.build(photo, None, config)
        except avatar.errors.AvatarError as exc:
            print(f"{photo.name}: not built: {type(exc).__name__}: {exc}", flush=True)
            summary[photo.name] = {"error": f"{type(exc).__name__}: {exc}"}
            continue
        rgb = load_image(photo).rgb
        lo, hi = built.mesh.vertices.min(axis=0), built.mesh.vertices.max(axis=0)
        centre, half = (lo + hi) / 2, 0.55 * float(np.max(hi - lo))
        head = None
        if built.face is not None:
            hlo, hhi = built.face.placed.vertices.min(axis=0), built.face.placed.vertices.max(0)
            head = ((hlo + hhi) / 2, 0.75 * float(np.max(hhi - hlo)))
        summary[photo.name] = {}
        for fill in fills:
            t = time.perf_counter()
            mesh, tex = textured_mesh(built.rgb, built.mask, built.surface, built.mesh.skeleton,
                                      built.fit.camera, config=dataclasses.replace(
                                          config.texture, back_fill=fill))
            seconds = time.perf_counter() - t
            tiles = [_fit(rgb, size)] + _views(mesh, centre, half, YAWS, size)
            if head is not None:
                tiles += _views(mesh, head[0], head[1], FACE_YAWS, size)
            row = np.concatenate(tiles, axis=1)
            label = f"{photo.name}: {fill}"
            cv2.putText(row, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 0), 2)
            rows.append(row)
            summary[photo.name][fill] = {
                "seconds": seconds, "seen_fraction": tex.seen_fraction,
                "completed": {k: r["source"] for k, r in tex.regions.items()
                              if r["source"] != "photo"}}
            print(f"{label}: texture {seconds:.2f} s", flush=True)
    return rows, summary


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("photos", nargs="+", type=Path)
    parser.add_argument("--preset", default="balanced")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--height", type=int, default=300)
    parser.add_argument("--fills", default=None,
                        help="texture fills, comma-separated: a row per photo and fill")
    parser.add_argument("--framing", choices=("auto", "bust", "full"), default="auto")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                        help="a configuration setting over the preset (repeatable)")
    args = parser.parse_args()
    import avatar
    from avatar.config import preset, with_settings
    from avatar.stages.io import load_image

    if args.fills:
        rows, summary = texture_rows(args.photos, [f.strip() for f in args.fills.split(",")
                                                   if f.strip()], args.preset, args.height,
                                    args.set)
        return _write(rows, summary, args)
    rows, summary = [], {}
    base = with_settings(preset(args.preset), args.set)
    config = dataclasses.replace(base, render=dataclasses.replace(base.render, level="all"),
                                 plan=dataclasses.replace(base.plan, framing=args.framing))
    import tempfile

    from avatar.eval.metrics import crease_share
    from avatar.eval.repose import glb_repose_stretch

    for photo in args.photos:
        with tempfile.TemporaryDirectory() as tmp:
            result = avatar.build(photo, tmp, dataclasses.replace(
                config, export=dataclasses.replace(config.export, formats=("glb",))),
                name="avatar")
            repose = glb_repose_stretch(Path(tmp) / "avatar.glb")
        r = result.report
        rgb = load_image(photo).rgb
        tiles = [rgb] + [result.renders[k] for k in ("overlay", "front", "side", "back",
                                                      "front_shaded", "side_shaded")]
        row = np.concatenate([_fit(t, args.height) for t in tiles], axis=1)
        iou = r["verify"]["silhouette_iou"]
        net = r.get("body_network")
        creases = crease_share(result.mesh.vertices, result.mesh.faces)["share"]
        label = (f"{photo.name}: {r['plan']['framing']}, IoU {iou:.3f}, creases "
                 f"{100 * creases:.1f}%, re-pose >2x {100 * repose['worst']['over_2x']:.2f}%, "
                 f"{'body network' if net else 'fitted body'}, {r['mesh']['faces']} faces, "
                 f"{r['timings_s']['total']:.1f} s")
        cv2.putText(row, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 0), 2)
        rows.append(row)
        summary[photo.name] = {"framing": r["plan"]["framing"], "silhouette_iou": iou,
                               "body_network": net, "mesh": r["mesh"],
                               "keypoints": r["verify"]["keypoints"], "timings_s": r["timings_s"],
                               "creases_60": creases,
                               "repose_worst": repose["worst"]}
        print(label, flush=True)
    return _write(rows, summary, args)


def _write(rows, summary, args) -> int:
    if not rows:
        print("error: no photo was built", file=sys.stderr)
        return 1
    width = max(r.shape[1] for r in rows)
    sheet = np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    if args.json:
        args.json.write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

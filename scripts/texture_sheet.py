"""The avatar from every side, one texture fill per row: each photo built once, its surface
baked with each fill (``--fills``, default the earlier ``projected`` rule and today's
``completed``) and rendered unlit from the front, 45, 90, 180 and 270 degrees, with the head
from 45 and 90 degrees when the build fitted a face; the texture stage's time and the
regions it completed in the JSON.

    python scripts/texture_sheet.py OUT.png PHOTO [PHOTO ...] [--fills projected,completed]
        [--preset balanced] [--json OUT.json] [--size 260]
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

YAWS = (0, 45, 90, 180, 270)
FACE_YAWS = (45, 90)


def _views(mesh, centre, half, yaws, size):
    from avatar.render import get_renderer, look_from

    source, uv, faces = mesh.split_by_uv()
    views = [(look_from(centre, yaw), half, half, (size, size)) for yaw in yaws]
    return [img for img, _, _ in get_renderer().render_views(
        mesh.vertices[source], faces, views, uv=uv, texture=mesh.texture, encode=False)]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("photos", nargs="+", type=Path)
    parser.add_argument("--fills", default="projected,completed")
    parser.add_argument("--preset", default="balanced")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--size", type=int, default=260)
    args = parser.parse_args(argv)
    import avatar
    from avatar.config import preset
    from avatar.stages.io import load_image
    from avatar.stages.texture import textured_mesh

    base = preset(args.preset)
    config = dataclasses.replace(base, render=dataclasses.replace(base.render, enabled=False))
    fills = [f.strip() for f in args.fills.split(",") if f.strip()]
    rows, summary = [], {}
    for photo in args.photos:
        try:
            built = avatar.build(photo, None, config)
        except avatar.errors.AvatarError as exc:
            print(f"{photo.name}: not built: {type(exc).__name__}: {exc}", flush=True)
            summary[photo.name] = {"error": f"{type(exc).__name__}: {exc}"}
            continue
        rgb = load_image(photo).rgb
        v = built.mesh.vertices
        lo, hi = v.min(axis=0), v.max(axis=0)
        centre, half = (lo + hi) / 2, 0.55 * float(np.max(hi - lo))
        head = None
        if built.face is not None:
            hv = built.face.placed.vertices
            hlo, hhi = hv.min(axis=0), hv.max(axis=0)
            head = ((hlo + hhi) / 2, 0.75 * float(np.max(hhi - hlo)))
        summary[photo.name] = {}
        for fill in fills:
            t = time.perf_counter()
            mesh, tex = textured_mesh(built.rgb, built.mask, built.surface, built.mesh.skeleton,
                                      built.fit.camera, config=dataclasses.replace(
                                          config.texture, back_fill=fill))
            seconds = time.perf_counter() - t
            tiles = [cv2.resize(rgb, (round(rgb.shape[1] * args.size / rgb.shape[0]),
                                      args.size), interpolation=cv2.INTER_AREA)]
            tiles += _views(mesh, centre, half, YAWS, args.size)
            if head is not None:
                tiles += _views(mesh, head[0], head[1], FACE_YAWS, args.size)
            row = np.concatenate(tiles, axis=1)
            label = f"{photo.name}: {fill}"
            cv2.putText(row, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 0), 2)
            rows.append(row)
            summary[photo.name][fill] = {
                "seconds": seconds, "seen_fraction": tex.seen_fraction,
                "completed": {k: r["source"] for k, r in tex.regions.items()
                              if r["source"] != "photo"}}
            print(f"{label}: {seconds:.2f} s", flush=True)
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

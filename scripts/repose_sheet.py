"""Render avatars re-posed as a glTF viewer would skin them: one row per GLB, the rest pose
and each pose of :data:`avatar.eval.repose.STANDARD_POSES` chosen, shaded, from the front and
from 45 degrees, with each pose's share of edges stretched over 2x and its worst stretch.

    python scripts/repose_sheet.py OUT.png A.glb [B.glb ...] [--poses "shoulder.L -90,hip.L 45"]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("glbs", nargs="+", type=Path)
    parser.add_argument("--poses", default="shoulder.L -90,shoulder.R -90,elbow.L 90,hip.L 45")
    parser.add_argument("--size", type=int, default=320)
    args = parser.parse_args()

    from avatar.eval.repose import STANDARD_POSES, axis_angle, edge_stretch, posed_vertices
    from avatar.render import get_renderer, look_from
    from avatar.stages.export import read_skinned_glb

    table = {label: (bone, axis, deg) for label, bone, axis, deg in STANDARD_POSES}
    labels = [p.strip() for p in args.poses.split(",") if p.strip()]
    unknown = [p for p in labels if p not in table]
    if unknown:
        parser.error(f"unknown poses {unknown}; known: {', '.join(table)}")
    rows = []
    for path in args.glbs:
        g = read_skinned_glb(path)
        v = g["positions"].astype(np.float64)
        f = g["indices"].astype(np.int64)
        bind = np.linalg.inv(g["inverse_bind"])
        names = list(g["names"])
        tiles = []
        for label in ["rest"] + labels:
            if label == "rest":
                posed, text = v, f"{path.parent.name}/{path.stem}: rest"
            else:
                bone, axis, deg = table[label]
                posed = posed_vertices(v, g["joints"], g["weights"], bind, g["parents"],
                                       names.index(bone), axis_angle(axis, deg))
                s = edge_stretch(v, posed, f)
                text = f"{label}: {100 * (s > 2).mean():.2f}% >2x, max {s.max():.0f}x"
            lo, hi = posed.min(axis=0), posed.max(axis=0)
            centre, half = (lo + hi) / 2, 0.55 * float(np.max(hi - lo))
            views = [(look_from(centre, yaw), half, half, (args.size, args.size))
                     for yaw in (0, 45)]
            imgs = [img for img, _, _ in get_renderer().render_views(
                posed.astype(np.float32), f, views, flat=False, lighting="studio")]
            tile = np.concatenate(imgs, axis=1)
            cv2.putText(tile, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 0), 1)
            tiles.append(tile)
        rows.append(np.concatenate(tiles, axis=1))
    width = max(r.shape[1] for r in rows)
    sheet = np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    print(f"wrote {args.out} ({len(rows)} rows)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

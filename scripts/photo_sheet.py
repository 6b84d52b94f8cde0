"""Build photos and lay out what a reader needs to judge them: the photo, the overlay, and the
front / side / back renders (textured and shaded), one row per photo, with the silhouette IoU.

    python scripts/photo_sheet.py OUT.png PHOTO [PHOTO ...] [--preset balanced] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import cv2
import numpy as np


def _fit(img: np.ndarray, h: int) -> np.ndarray:
    return cv2.resize(img, (max(1, round(img.shape[1] * h / img.shape[0])), h),
                      interpolation=cv2.INTER_AREA)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("photos", nargs="+", type=Path)
    parser.add_argument("--preset", default="balanced")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--height", type=int, default=300)
    args = parser.parse_args()
    import avatar
    from avatar.config import preset
    from avatar.stages.io import load_image

    rows, summary = [], {}
    base = preset(args.preset)
    config = dataclasses.replace(base, render=dataclasses.replace(base.render, level="all"))
    for photo in args.photos:
        result = avatar.build(photo, None, config)
        r = result.report
        rgb = load_image(photo).rgb
        tiles = [rgb] + [result.renders[k] for k in ("overlay", "front", "side", "back",
                                                      "front_shaded", "side_shaded")]
        row = np.concatenate([_fit(t, args.height) for t in tiles], axis=1)
        iou = r["verify"]["silhouette_iou"]
        net = r.get("body_network")
        label = (f"{photo.name}: {r['plan']['framing']}, IoU {iou:.3f}, "
                 f"{'body network' if net else 'fitted body'}, {r['mesh']['faces']} faces, "
                 f"{r['timings_s']['total']:.1f} s")
        cv2.putText(row, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 0), 2)
        rows.append(row)
        summary[photo.name] = {"framing": r["plan"]["framing"], "silhouette_iou": iou,
                               "body_network": net, "mesh": r["mesh"],
                               "keypoints": r["verify"]["keypoints"], "timings_s": r["timings_s"]}
        print(label, flush=True)
    width = max(r.shape[1] for r in rows)
    sheet = np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    if args.json:
        args.json.write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

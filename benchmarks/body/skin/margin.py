"""Re-pose stretch against the skin stage's margin and rounds (a benchmark, not a test).

Builds each avatar once per (``TEAR_MARGIN``, ``rig.tear_rounds``) setting and scores its GLB
at the 12 standard poses (:func:`avatar.eval.repose.glb_repose_stretch`): the worst share of
edges over 2x and 4x, and the worst stretch. Cases: 4 real photos and 6 synthetic
THuman-layout subjects' front views.

    python benchmarks/body/skin/margin.py OUT.json [--photos DIR] [--data DIR]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import avatar.body.rig as rig
from avatar.config import preset, with_settings
from avatar.eval.repose import glb_repose_stretch
from avatar.eval.scans import prepare_scan
from avatar.eval.thuman import detection_input, render_scan
from avatar.pipeline import build

PHOTOS = ("pifu_ryota.png", "skimage_camera_gray_sideview.png", "skimage_astronaut.png",
          "matplotlib_grace_hopper.jpg")
SUBJECTS = (1005, 1006, 1008, 1009, 1011, 1012)
SETTINGS = ((0.9, 100), (0.6, 40), (0.6, 100))  # (margin, rounds)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("out", type=Path)
    parser.add_argument("--photos", type=Path, default=Path("../shared/data/photos"))
    parser.add_argument("--data", type=Path, default=Path("/work/data/thuman30"))
    args = parser.parse_args()
    cases = [(name, args.photos / name) for name in PHOTOS]
    for sid in SUBJECTS:
        scan = prepare_scan(args.data / "scans" / str(sid) / f"{sid}.obj")
        cases.append((str(sid), detection_input(render_scan(scan, 0.0), 0.0)[0]))
    rows = []
    for name, source in cases:
        for margin, rounds in SETTINGS:
            rig.TEAR_MARGIN = margin
            config = with_settings(preset("balanced"), [f"rig.tear_rounds={rounds}"])
            with tempfile.TemporaryDirectory() as folder:
                result = build(source, folder, config, name="a")
                worst = glb_repose_stretch(Path(folder) / "a.glb")["worst"]
            skin = result.report["skin"]
            rows.append({"case": name, "margin": margin, "rounds": rounds,
                         "vertices_changed": skin["vertices_changed"],
                         "skin_s": round(result.report["timings_s"]["skin"], 3),
                         "steep_after": skin["steep_edges_after"], **worst})
            print(json.dumps(rows[-1]), flush=True)
    args.out.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Genus of the body network's surfaces before and after the handle cut (benchmark, not a test).

For each photo (the real full-body photos given, and synthetic people of
``avatar.synth.people`` rendered at 512 px): one balanced build; the report's
``body_network.contacts.handles`` says the genus after the contact parting (before the cut)
and after it, ``body_network.pinches`` the pinched vertices split.

    python benchmarks/body/handles/measure.py OUT.json --seeds 910000:910024 PHOTO...
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from avatar.config import preset
from avatar.pipeline import build
from avatar.synth.people import clothed_mesh, render_sample, sample_person

def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("out")
    parser.add_argument("photos", nargs="*")
    parser.add_argument("--seeds", default="910000:910024")
    args = parser.parse_args()
    a, b = (int(x) for x in args.seeds.split(":"))
    cases = [(Path(p).stem, Path(p)) for p in args.photos]
    cases += [(f"synthetic_{s}", s) for s in range(a, b)]
    rows = []
    for name, source in cases:
        if isinstance(source, int):
            sample = render_sample(clothed_mesh(sample_person(source)), source, size=512)
            source = np.asarray(sample.rgb, np.uint8)
        t = time.perf_counter()
        result = build(source, None, preset("balanced"))
        body = result.report.get("body_network") or {}
        handles = (body.get("contacts") or {}).get("handles")
        rows.append({"case": name, "framing": result.report["plan"]["framing"],
                     "handles": handles, "pinched_vertices_split": (body.get("pinches") or {}).get("split"),
                     "genus": result.report["mesh"]["genus"],
                     "rig_s": result.report["timings_s"].get("rig"),
                     "build_s": round(time.perf_counter() - t, 2)})
        print(json.dumps(rows[-1]), flush=True)
    Path(args.out).write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

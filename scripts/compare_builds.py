"""Record what ``avatar build`` makes of a set of photos, and compare two such records.

A refactor must not change what a user gets: record before, record after, compare.

    python scripts/compare_builds.py record before.json PHOTO ... [--synthetic SEED]
    python scripts/compare_builds.py compare before.json after.json

``record`` builds every photo (balanced preset, no renders) in this process and writes, per
photo, the sha256 of the GLB bytes, the mesh's vertex and face counts, its faces' sha256 and the
vertices themselves (base64 float32), so that ``compare`` can say "identical bytes", or "same
topology, vertices within X m", or "different topology". ``--synthetic SEED`` adds a render of
the synthetic person of that seed (``avatar.synth.people.people``) to the photos.
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import json
import sys
from pathlib import Path

import numpy as np


def _synthetic_photo(seed: int) -> np.ndarray:
    from avatar.synth.people import clothed_mesh, render_sample, sample_person

    person = clothed_mesh(sample_person(seed))
    return render_sample(person, seed, size=512).rgb


def record(out: Path, photos: list[str], synthetic: list[int]) -> int:
    import avatar
    from avatar.config import RenderConfig, preset

    config = preset("balanced", render=RenderConfig(enabled=False))
    rows = {}
    sources = [(p, p) for p in photos] + [(f"synthetic:{s}", _synthetic_photo(s))
                                          for s in synthetic]
    for label, source in sources:
        result = avatar.build(source, None, config)
        glb = next(v for k, v in result.files.items() if k.endswith(".glb"))
        mesh = result.mesh
        rows[label] = {
            "glb_sha256": hashlib.sha256(glb).hexdigest(),
            "vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)),
            "faces_sha256": hashlib.sha256(np.ascontiguousarray(mesh.faces, np.int64)
                                           .tobytes()).hexdigest(),
            "vertex_data": base64.b64encode(np.ascontiguousarray(mesh.vertices, np.float32)
                                            .tobytes()).decode(),
        }
        print(f"{label}: {rows[label]['glb_sha256'][:16]} {rows[label]['faces']} faces")
    out.write_text(json.dumps(rows, indent=1))
    return 0


def compare(a_path: Path, b_path: Path) -> int:
    a, b = json.loads(a_path.read_text()), json.loads(b_path.read_text())
    worst = 0
    for label in sorted(set(a) | set(b)):
        if label not in a or label not in b:
            print(f"{label}: only in {'after' if label in b else 'before'}")
            worst = max(worst, 2)
            continue
        x, y = a[label], b[label]
        if x["glb_sha256"] == y["glb_sha256"]:
            print(f"{label}: identical GLB bytes")
            continue
        if x["faces_sha256"] != y["faces_sha256"] or x["vertices"] != y["vertices"]:
            print(f"{label}: different topology ({x['faces']} vs {y['faces']} faces)")
            worst = max(worst, 2)
            continue
        va = np.frombuffer(base64.b64decode(x["vertex_data"]), np.float32).reshape(-1, 3)
        vb = np.frombuffer(base64.b64decode(y["vertex_data"]), np.float32).reshape(-1, 3)
        d = float(np.abs(va.astype(np.float64) - vb).max())
        print(f"{label}: same topology, GLB bytes differ, vertices within {d:.2e} m")
        worst = max(worst, 1 if d <= 1e-5 else 2)
    return worst


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("record")
    r.add_argument("out", type=Path)
    r.add_argument("photos", nargs="*")
    r.add_argument("--synthetic", type=int, action="append", default=[])
    c = sub.add_parser("compare")
    c.add_argument("before", type=Path)
    c.add_argument("after", type=Path)
    args = parser.parse_args(argv)
    if args.command == "record":
        return record(args.out, args.photos, args.synthetic)
    return compare(args.before, args.after)


if __name__ == "__main__":
    sys.exit(main())

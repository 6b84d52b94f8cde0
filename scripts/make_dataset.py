"""Write a THuman2.0-layout dataset of synthetic clothed people (see DESIGN.md section 6).

    python scripts/make_dataset.py OUT --subjects 30 --seed 1000

Layout (meshes in metres, world frame: +Y up, the body facing +Z before its root yaw)::

    OUT/all.txt                                  subject ids, one a line
    OUT/scans/<id>/<id>.obj                      the clothed watertight surface, textured
    OUT/scans/<id>/material0.mtl, material0.jpeg the material and its palette texture
    OUT/fits/<id>/anny_param.json                Anny phenotypes and pose, the garments, ...
    OUT/fits/<id>/body.obj                       the naked posed Anny body (ground-truth fit)

Subject ``<id>`` is its seed, zero-padded to 4 digits (seed 1000 -> ``1000``). The texture is a
palette: every face's three corners point at the centre of one 8x8 block of the colour of that
face (JPEG-exact, as the blocks line up with JPEG's 8x8 blocks). The OBJ's ``v`` list is the
watertight surface; loaders that split vertices at texture seams (trimesh does) get it back with
``mesh.merge_vertices(merge_tex=True)``. The run is resumable: a subject
whose five files all exist is skipped (files are written under temporary names and renamed;
``anny_param.json`` last).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

BLOCK = 8  # texels per palette colour (a JPEG block)


def subject_id(seed: int) -> str:
    return f"{seed:04d}"


def subject_files(out: Path, sid: str) -> list[Path]:
    scan, fit = out / "scans" / sid, out / "fits" / sid
    return [scan / f"{sid}.obj", scan / "material0.mtl", scan / "material0.jpeg",
            fit / "body.obj", fit / "anny_param.json"]


def is_complete(out: Path, sid: str) -> bool:
    return all(p.is_file() and p.stat().st_size > 0 for p in subject_files(out, sid))


def _write_atomic(path: Path, data: bytes | str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data.encode() if isinstance(data, str) else data)
    os.replace(tmp, path)


def face_colours(faces: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """(F, 3) uint8 colour per face: the one two of its corners share (else corner 0's)."""
    c = colors[faces]  # (F, 3, 3)
    same12 = np.all(c[:, 1] == c[:, 2], axis=1)
    return np.where(same12[:, None], c[:, 1], c[:, 0])


def palette_texture(face_rgb: np.ndarray):
    """Palette of the face colours.

    Returns:
        texture (S, S, 3) uint8, face_uv_index (F,) index into ``uv``, uv (P, 2) OBJ texture
        coordinates (v up) of each palette block's centre.
    """
    palette, index = np.unique(face_rgb, axis=0, return_inverse=True)
    per_row = 1 << max(3, math.ceil(math.log2(math.ceil(math.sqrt(len(palette))))))  # >= 8
    size = per_row * BLOCK
    texture = np.zeros((size, size, 3), np.uint8)
    uv = np.zeros((len(palette), 2))
    for i, colour in enumerate(palette):
        r, c = divmod(i, per_row)
        texture[r * BLOCK:(r + 1) * BLOCK, c * BLOCK:(c + 1) * BLOCK] = colour
        uv[i] = ((c + 0.5) * BLOCK / size, 1.0 - (r + 0.5) * BLOCK / size)
    return texture, index.ravel(), uv


def obj_text(vertices, faces, uv=None, face_uv=None, mtl: str | None = None) -> str:
    """Wavefront OBJ text; faces 0-based in, 1-based out; ``face_uv`` (F,) one uv per face."""
    lines = [f"# avatar.synth.people: metres, +Y up; {len(vertices)} vertices, {len(faces)} faces"]
    if mtl:
        lines += [f"mtllib {mtl}", "usemtl material0"]
    lines += [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in np.asarray(vertices, np.float64)]
    f1 = np.asarray(faces, np.int64) + 1
    if uv is not None:
        lines += [f"vt {u:.6f} {v:.6f}" for u, v in uv]
        t1 = np.asarray(face_uv, np.int64) + 1
        lines += [f"f {a}/{t} {b}/{t} {c}/{t}" for (a, b, c), t in zip(f1.tolist(), t1.tolist())]
    else:
        lines += [f"f {a} {b} {c}" for a, b, c in f1.tolist()]
    return "\n".join(lines) + "\n"


def write_subject(out: Path, sid: str, person) -> dict:
    """Write one subject's five files; returns its anny_param dict."""
    from io import BytesIO

    from PIL import Image

    scan, fit = out / "scans" / sid, out / "fits" / sid
    rgb = face_colours(person.faces, person.colors)
    texture, face_uv, uv = palette_texture(rgb)
    buf = BytesIO()
    Image.fromarray(texture).save(buf, format="JPEG", quality=95, subsampling=0)
    _write_atomic(scan / "material0.jpeg", buf.getvalue())
    _write_atomic(scan / "material0.mtl", "newmtl material0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\n"
                  "illum 1\nmap_Kd material0.jpeg\n")
    _write_atomic(scan / f"{sid}.obj", obj_text(person.vertices, person.faces, uv, face_uv,
                                                mtl="material0.mtl"))
    _write_atomic(fit / "body.obj", obj_text(person.body_vertices, person.body_faces))
    spec = person.spec
    param = {
        "id": sid,
        "seed": spec.seed,
        "model": "anny",
        "units": "metres",
        "frame": "world: +Y up, the unrotated body faces +Z, its left is +X",
        "phenotypes": spec.phenotype_dict,
        "pose": spec.pose_dict,
        "pose_parameterisation": "Anny 'local-ref' rotation vectors (radians) about anny axes "
                                 "(x: body's left, y: back, z: up), see avatar.synth.people.pose_tensor",
        "body_mesh": "body.obj",
        "scan_mesh": f"../../scans/{sid}/{sid}.obj",
        "keypoint_labels": list(person.keypoint_labels),
        "keypoints_3d": np.round(person.keypoints_3d.astype(np.float64), 6).tolist(),
        "garments": spec.summary(),
        "spec": spec.to_json(),
        "mesh_checks": person.checks,
        "grid_spacing_m": person.grid_spacing,
    }
    _write_atomic(fit / "anny_param.json", json.dumps(param, indent=1))
    return param


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", type=Path, help="dataset folder")
    parser.add_argument("--subjects", type=int, default=30)
    parser.add_argument("--seed", type=int, default=1000, help="seed of the first subject")
    parser.add_argument("--resolution", type=int, default=160, help="clothed_mesh grid resolution")
    parser.add_argument("--target-faces", type=int, default=50_000)
    args = parser.parse_args(argv)

    from avatar.body.model import load_body_model
    from avatar.synth.people import clothed_mesh, sample_person

    model = load_body_model()
    args.out.mkdir(parents=True, exist_ok=True)
    ids = [subject_id(args.seed + i) for i in range(args.subjects)]
    start = time.perf_counter()
    made = skipped = 0
    for i, sid in enumerate(ids):
        seed = args.seed + i
        if is_complete(args.out, sid):
            skipped += 1
            print(f"[{i + 1}/{len(ids)}] {sid}: complete, skipped", file=sys.stderr)
            continue
        t = time.perf_counter()
        spec = sample_person(seed)
        person = clothed_mesh(spec, model, resolution=args.resolution,
                              target_faces=args.target_faces)
        write_subject(args.out, sid, person)
        made += 1
        elapsed = time.perf_counter() - start
        eta = elapsed / made * (len(ids) - i - 1)
        print(f"[{i + 1}/{len(ids)}] {sid}: {spec.summary()}; {len(person.faces)} faces, "
              f"{time.perf_counter() - t:.1f} s (ETA {eta:.0f} s)", file=sys.stderr)
    _write_atomic(args.out / "all.txt", "".join(f"{sid}\n" for sid in ids))
    size = sum(p.stat().st_size for sid in ids for p in subject_files(args.out, sid))
    print(f"{args.out}: {len(ids)} subjects ({made} written, {skipped} skipped) in "
          f"{time.perf_counter() - start:.0f} s; {size / len(ids) / 1e6:.2f} MB per subject")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Per-stage time and peak memory of `avatar build` (a benchmark, not a test).

Cases: the bundled full-body sample (ryota, 512 px), an upper-body photo (the astronaut),
a close-up portrait (Grace Hopper) and a synthetic full-body render at 1024 px (a clothed
person of ``avatar.synth.people``, seed 910000). Two ways of running, as users run them:

* ``fresh``: each build in a new process (``python -m avatar.cli build``), imports and model
  loading included: the wall time a user of ``avatar build`` waits;
* ``loaded``: every case built in one process after a first build, as ``avatar batch`` runs
  them (models and graphs loaded once).

One warm-up build first makes sure the body model's one-time cache exists. Prints a table
with the CPU model, and writes JSON and Markdown (``--out``, ``.json`` and ``.md``).

    python scripts/benchmark_build.py [--preset balanced] [--repeat 3] [--out benchmarks/build]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: The per-stage budgets of a build on 2 cores, seconds (the speed issue's goals).
BUDGETS = {"detect": 0.6, "body_fit": 1.5, "face": 0.5, "body_network": 2.0, "verify": 0.5}
#: Wall-time goals per case (fresh process, balanced preset), seconds.
GOALS = {"ryota": 5.0, "synthetic_1024": 5.0, "astronaut": 3.0, "grace_hopper": 2.0}


def photos(folder: Path) -> dict[str, Path]:
    """The benchmark photos, written into ``folder`` where they are made here."""
    import matplotlib.cbook
    import numpy as np
    import skimage.data
    from PIL import Image

    from avatar.synth.people import clothed_mesh, render_sample, sample_person

    folder.mkdir(parents=True, exist_ok=True)
    astronaut = folder / "astronaut.png"
    Image.fromarray(skimage.data.astronaut()).save(astronaut)
    synthetic = folder / "synthetic_1024.png"
    seed = 910000
    sample = render_sample(clothed_mesh(sample_person(seed)), seed, size=1024)
    Image.fromarray(np.asarray(sample.rgb, np.uint8)).save(synthetic)
    return {
        "ryota": ROOT / "avatar" / "data" / "samples" / "ryota.png",
        "astronaut": astronaut,
        "grace_hopper": Path(matplotlib.cbook.get_sample_data("grace_hopper.jpg",
                                                              asfileobj=False)),
        "synthetic_1024": synthetic,
    }


def fresh_build(photo: Path, out: Path, preset: str) -> dict:
    """One build in a child process: its wall time and what its report says."""
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "avatar.cli", "build", str(photo), "-o", str(out),
                           "--preset", preset, "--force", "--quiet", "--name", photo.stem],
                          capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(f"build of {photo} failed ({proc.returncode}): {proc.stderr.strip()}")
    report = json.loads((out / f"{photo.stem}.report.json").read_text())
    return {"wall_s": wall, "peak_rss_mb": report["peak_rss_mb"], "stages_s": report["timings_s"],
            "framing": report["plan"]["framing"],
            "silhouette_iou": report["verify"]["silhouette_iou"]}


LOADED = """
import json, sys, time
from avatar.config import preset
from avatar.pipeline import build
from avatar.system import peak_rss_mb
cases, repeat, name = json.loads(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
config = preset(name)
build(next(iter(cases.values())), None, config)  # models and graphs loaded once
out = {}
for label, path in cases.items():
    runs = []
    for _ in range(repeat):
        t = time.perf_counter()
        r = build(path, None, config)
        runs.append({"wall_s": time.perf_counter() - t, "stages_s": r.report["timings_s"]})
    out[label] = runs
print(json.dumps({"runs": out, "peak_rss_mb": peak_rss_mb()}))
"""


def loaded_builds(cases: dict[str, Path], repeat: int, preset: str) -> dict:
    proc = subprocess.run([sys.executable, "-c", LOADED, json.dumps({k: str(v) for k, v in
                                                                      cases.items()}),
                           str(repeat), preset], capture_output=True, text=True, cwd=ROOT)
    if proc.returncode != 0:
        raise RuntimeError(f"the in-process builds failed: {proc.stderr.strip()[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _median_stages(runs: list[dict]) -> dict:
    names = list(dict.fromkeys(k for r in runs for k in r["stages_s"]))
    return {k: statistics.median(r["stages_s"].get(k, 0.0) for r in runs) for k in names}


def table(results: dict, mode: str) -> list[str]:
    """Markdown rows: wall time and each stage's median, by case."""
    stages = list(dict.fromkeys(k for r in results.values() for k in r[mode]["stages_s"]
                                if k != "total"))
    head = ["case", "framing", "wall s", "goal s"] + stages
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, r in results.items():
        m = r[mode]
        cells = [label, r["framing"], f"{m['wall_s']:.2f}",
                 f"{GOALS[label]:.1f}" if mode == "fresh" and label in GOALS else ""]
        for s in stages:
            v = m["stages_s"].get(s)
            over = v is not None and s in BUDGETS and v > BUDGETS[s]
            cells.append("-" if v is None else f"{v:.2f}" + (" (over)" if over else ""))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def main() -> int:
    from avatar.system import cpu_model

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="balanced")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "build",
                        help="path stem: writes STEM.json and STEM.md")
    args = parser.parse_args()
    cpu = cpu_model()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cases = photos(tmp / "photos")
        fresh_build(cases["ryota"], tmp / "warmup", args.preset)  # cache, page cache
        results = {}
        for label, photo in cases.items():
            runs = [fresh_build(photo, tmp / "out", args.preset) for _ in range(args.repeat)]
            results[label] = {
                "framing": runs[0]["framing"], "silhouette_iou": runs[0]["silhouette_iou"],
                "peak_rss_mb": max(r["peak_rss_mb"] for r in runs),
                "fresh": {"wall_s": statistics.median(r["wall_s"] for r in runs),
                          "wall_s_all": [round(r["wall_s"], 3) for r in runs],
                          "stages_s": _median_stages(runs)},
            }
        loaded = loaded_builds(cases, args.repeat, args.preset)
        for label, runs in loaded["runs"].items():
            results[label]["loaded"] = {"wall_s": statistics.median(r["wall_s"] for r in runs),
                                        "stages_s": _median_stages(runs)}
    meta = {"cpu": cpu, "preset": args.preset, "repeat": args.repeat,
            "python": platform.python_version(), "date": time.strftime("%Y-%m-%d"),
            "loaded_peak_rss_mb": loaded["peak_rss_mb"],
            "git": subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                                  capture_output=True, text=True).stdout.strip()}
    md = [f"# `avatar build` per stage ({args.preset}, median of {args.repeat})", "",
          f"CPU: {cpu}; git {meta['git']}; {meta['date']}. Budgets per stage (s): "
          + ", ".join(f"{k} {v}" for k, v in BUDGETS.items()) + ".", "",
          "## Fresh process (as `avatar build` runs; imports and loading included)", "",
          *table(results, "fresh"), "",
          "## Models loaded (as `avatar batch` runs)", "", *table(results, "loaded"), "",
          "Peak RSS (MB, fresh): " + ", ".join(f"{k} {v['peak_rss_mb']:.0f}"
                                               for k, v in results.items()), ""]
    print("\n".join(md))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps({"meta": meta, "results": results},
                                                        indent=2))
    args.out.with_suffix(".md").write_text("\n".join(md))
    print(f"wrote {args.out.with_suffix('.json')} and .md")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Per-stage time and peak memory of `avatar build` on real photos (a benchmark, not a test).

Each photo is built in a fresh process, as a user runs it (imports included), after one
warm-up build that makes sure the body model's one-time cache exists. Prints a table and
writes JSON.

    python scripts/benchmark_build.py [--preset balanced] [--repeat 3] [--out benchmarks/build.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]


def photos(folder: Path) -> dict[str, Path]:
    """The benchmark photos: the bundled full-body sample and two package-provided portraits."""
    import matplotlib.cbook
    import skimage.data
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    astronaut = folder / "astronaut.png"
    Image.fromarray(skimage.data.astronaut()).save(astronaut)
    return {
        "ryota (full body, 512x512)": ROOT / "avatar" / "data" / "samples" / "ryota.png",
        "astronaut (upper body, 512x512)": astronaut,
        "grace_hopper (upper body, 512x600)": Path(
            matplotlib.cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)),
    }


def run_once(photo: Path, out: Path, preset: str) -> dict:
    """One build in a child process: its wall time and its report (which holds its peak RSS)."""
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "avatar.cli", "build", str(photo), "-o", str(out),
                           "--preset", preset, "--force", "--quiet"],
                          capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(f"build of {photo} failed ({proc.returncode}): {proc.stderr.strip()}")
    report = json.loads((out / f"{photo.stem}.report.json").read_text())
    return {"wall_s": wall, "report_peak_rss_mb": report["peak_rss_mb"], "stages_s": report["timings_s"],
            "silhouette_iou": report["verify"]["silhouette_iou"]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="balanced")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "build.json")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cases = photos(tmp / "photos")
        run_once(next(iter(cases.values())), tmp / "warmup", args.preset)  # cache, page cache
        results = {}
        for label, photo in cases.items():
            runs = [run_once(photo, tmp / "out", args.preset) for _ in range(args.repeat)]
            stages = {k: statistics.median(r["stages_s"][k] for r in runs)
                      for k in runs[0]["stages_s"]}
            results[label] = {
                "wall_s_median": statistics.median(r["wall_s"] for r in runs),
                "wall_s_all": [round(r["wall_s"], 3) for r in runs],
                "peak_rss_mb": max(r["report_peak_rss_mb"] for r in runs),
                "stages_s_median": stages,
                "silhouette_iou": runs[0]["silhouette_iou"],
            }
    stage_names = [k for k in next(iter(results.values()))["stages_s_median"] if k != "total"]
    header = f"{'photo':<36}{'wall s':>8}{'RSS MB':>8}{'IoU':>7}" + "".join(f"{s[:9]:>10}" for s in stage_names)
    print(header)
    for label, r in results.items():
        print(f"{label:<36}{r['wall_s_median']:>8.2f}{r['peak_rss_mb']:>8.0f}{r['silhouette_iou']:>7.3f}"
              + "".join(f"{r['stages_s_median'][s]:>10.2f}" for s in stage_names))
    meta = {"preset": args.preset, "repeat": args.repeat, "python": platform.python_version(),
            "cpus": os.cpu_count(), "machine": platform.machine(),
            "git": subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                                  capture_output=True, text=True).stdout.strip()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "results": results}, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Throughput and memory of `avatar batch` (a benchmark, not a test).

Runs the same photos with 1 and 2 local workers and with Ray on a local single-node cluster
(loopback only), and a long run whose per-item resident memory shows whether a worker leaks.

    python scripts/benchmark_batch.py [--photos 20] [--long 100] [--preset balanced]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def timed_batch(photos: Path, out: Path, config, workers: int, engine: str = "local") -> dict:
    from avatar.batch import run

    start = time.perf_counter()
    summary = run([photos], out, config, workers, engine=engine)
    wall = time.perf_counter() - start
    built = [r for r in summary.results if r.status != "skipped"]
    return {"workers": workers, "engine": engine, "items": summary.total, "ok": summary.ok,
            "failed": summary.failed, "wall_s": round(wall, 1),
            "photos_per_min": round(60.0 * len(built) / wall, 2),
            "rss_mb_max": round(max(r.rss_mb or 0 for r in built), 0)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photos", type=int, default=20)
    parser.add_argument("--long", type=int, default=100, help="items of the memory run (0: skip)")
    parser.add_argument("--preset", default="balanced")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "batch.json")
    args = parser.parse_args()
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # Ray on loopback only
    os.environ.setdefault("RAY_AUTH_MODE", "disabled")
    from avatar.synth import photos as batch_photos
    from avatar.config import preset

    config = preset(args.preset)
    tmp = Path(tempfile.mkdtemp(prefix="avatar-bench-"))
    photos = tmp / "photos"
    n_synth = max(1, args.photos // 4)
    batch_photos.make(photos, good=args.photos - n_synth, synthetic=n_synth, bad=0, seed=0)
    runs = []
    for workers, engine in ((1, "local"), (2, "local"), (2, "ray")):
        out = tmp / f"{engine}{workers}"
        runs.append(timed_batch(photos, out, config, workers, engine))
        print(runs[-1], flush=True)
        shutil.rmtree(out)
    one, two, ray = runs
    result = {"meta": {"preset": args.preset, "photos": args.photos, "cpus": os.cpu_count(),
                       "python": platform.python_version()},
              "runs": runs,
              "speedup_2_workers": round(two["photos_per_min"] / one["photos_per_min"], 2),
              "ray_vs_local_2_workers": round(ray["photos_per_min"] / two["photos_per_min"], 2)}
    if args.long:
        from avatar.batch import run

        long_photos = tmp / "long"
        batch_photos.make(long_photos, good=args.long - args.long // 5, synthetic=args.long // 5,
                          bad=0, seed=1)
        out = tmp / "long_out"
        summary = run([long_photos], out, config, 2)
        by_worker: dict[str, list[float]] = {}
        for r in summary.results:
            by_worker.setdefault(r.worker, []).append(r.rss_mb)
        result["memory"] = {
            "items": summary.total, "ok": summary.ok,
            "per_worker": {w: {"items": len(v), "first10_mean_rss_mb": round(statistics.mean(v[:10]), 1),
                               "last10_mean_rss_mb": round(statistics.mean(v[-10:]), 1),
                               "max_rss_mb": round(max(v), 1)} for w, v in by_worker.items()},
        }
    print(json.dumps(result, indent=2))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Fault test of `avatar batch`: SIGKILL the whole batch at random moments, resume, compare.

1. A reference batch runs uninterrupted.
2. The same batch runs into another folder and is killed with SIGKILL (driver and workers,
   as a power cut would) at ``--kills`` random moments, each time resumed with --resume,
   then left to finish.
3. Checks: every good item has exactly one ``ok`` line in the manifest, its avatar is
   byte-identical to the reference (GLB and renders; the report differs only in timings),
   no partial (``.part``) file is left, and every bad item has its error in the manifest.

    python scripts/batch_fault_test.py [--photos DIR] [--kills 3] [--workers 2] [--seed 0]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def batch_cmd(photos: Path, out: Path, workers: int, preset: str, resume: bool) -> list[str]:
    cmd = [sys.executable, "-m", "avatar.cli", "batch", str(photos), "-o", str(out),
           "--workers", str(workers), "--preset", preset, "--quiet"]
    return cmd + (["--resume"] if resume else [])


def hashes(out: Path) -> dict[str, str]:
    """sha256 of every output but the manifests and the reports (which hold timings)."""
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(out.rglob("*")) if p.is_file()
            and not p.name.startswith("manifest") and not p.name.endswith(".report.json")}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photos", type=Path, default=None)
    parser.add_argument("--kills", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "batch_fault_test.json")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    tmp = Path(tempfile.mkdtemp(prefix="avatar-fault-"))
    photos = args.photos
    if photos is None:
        from avatar.synth import photos as batch_photos

        photos = tmp / "photos"
        batch_photos.make(photos, good=25, synthetic=5, bad=6, seed=args.seed)
    files = sorted(p for p in photos.iterdir() if p.is_file())
    bad = {p.stem for p in files if p.name.startswith("bad")}
    print(f"{len(files)} inputs ({len(bad)} bad) in {photos}")

    t0 = time.perf_counter()
    ref = tmp / "reference"
    subprocess.run(batch_cmd(photos, ref, args.workers, args.preset, False))
    reference_s = time.perf_counter() - t0
    print(f"reference batch: {reference_s:.0f} s")

    test = tmp / "killed"
    kills = []
    for k in range(args.kills + 1):
        proc = subprocess.Popen(batch_cmd(photos, test, args.workers, args.preset, resume=k > 0),
                                start_new_session=True)
        if k == args.kills:
            proc.wait()
            break
        delay = rng.uniform(3.0, 0.8 * reference_s / (args.kills + 1))
        time.sleep(delay)
        lines = len((test / "manifest.jsonl").read_text().splitlines()) \
            if (test / "manifest.jsonl").exists() else 0
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and its workers, at once
        proc.wait()
        kills.append({"after_s": round(delay, 1), "manifest_lines_before": lines})
        print(f"kill {k + 1}: SIGKILL after {delay:.1f} s ({lines} items recorded)")

    records = [json.loads(line) for line in (test / "manifest.jsonl").read_text().splitlines()
               if line.strip().startswith("{")]
    ok_lines = Counter(r["key"] for r in records if r["status"] == "ok")
    failed = {r["key"]: r for r in records if r["status"] == "failed"}
    good = {p.stem for p in files} - bad
    ref_hashes, test_hashes = hashes(ref), hashes(test)
    result = {
        "inputs": len(files), "bad_inputs": len(bad), "kills": kills,
        "reference_seconds": round(reference_s, 1),
        "good_items_done_exactly_once": all(ok_lines[k] == 1 for k in good),
        "good_items_ok_counts": dict(Counter(ok_lines[k] for k in good)),
        "outputs_identical_to_reference": ref_hashes == test_hashes,
        "outputs_compared": len(ref_hashes),
        "partial_files": [str(p) for p in test.rglob("*.part")],
        "bad_items_with_error": sorted(k for k in bad if k in failed and failed[k].get("error")),
        "bad_items_missing_error": sorted(k for k in bad if k not in failed),
        "manifest_lines": len(records),
    }
    diff = sorted(set(ref_hashes.items()) ^ set(test_hashes.items()))
    if diff:
        result["differing_outputs"] = [d[0] for d in diff][:20]
    print(json.dumps(result, indent=2))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    passed = (result["good_items_done_exactly_once"] and result["outputs_identical_to_reference"]
              and not result["partial_files"] and not result["bad_items_missing_error"])
    print("PASS" if passed else "FAIL")
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())

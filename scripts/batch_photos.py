"""Make a folder of test photos for batch benchmarks: real photos, variants, synthetic renders,
and broken files.

Real photos come from the packages (scikit-image's astronaut, matplotlib's Grace Hopper) and
the repository's sample; variants (mirrored, rescaled, re-framed, re-lit) give distinct files
of the same people. Synthetic photos are Anny bodies of random shape and pose, coloured per
body part and rendered with pyrender over a noisy gradient backdrop.

    python scripts/batch_photos.py OUT [--good 25] [--synthetic 5] [--bad 5] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from avatar.synth.photos import make


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--good", type=int, default=25)
    parser.add_argument("--synthetic", type=int, default=5)
    parser.add_argument("--bad", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    make(args.out, args.good, args.synthetic, args.bad, args.seed)
    print(f"wrote {args.good + args.synthetic + args.bad} files to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

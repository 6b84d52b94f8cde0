"""A PNG contact sheet of random synthetic samples: RGB, mask and normal map of each.

    python scripts/contact_sheet.py benchmarks/synth_contact_sheet.png --seed 0 --count 16

Each tile is one sample (seed, seed + 1, ...): its photo-like RGB, its mask and its world normal
map side by side, captioned with the seed and what the person wears.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", type=Path, help="PNG to write")
    parser.add_argument("--seed", type=int, default=0, help="first seed")
    parser.add_argument("--count", type=int, default=16, help="samples")
    parser.add_argument("--columns", type=int, default=4, help="samples per row")
    parser.add_argument("--tile", type=int, default=256, help="pixels per image in the sheet")
    parser.add_argument("--size", type=int, default=512, help="render size")
    parser.add_argument("--camera", default="ortho", choices=("ortho", "persp"))
    args = parser.parse_args(argv)

    import numpy as np
    from PIL import Image, ImageDraw

    from avatar.body.model import load_body_model
    from avatar.synth.people import clothed_mesh, render_sample, sample_person

    model = load_body_model()
    t = args.tile
    cols = max(1, args.columns)
    rows = math.ceil(args.count / cols)
    caption = 28
    sheet = Image.new("RGB", (cols * 3 * t + (cols - 1) * 8, rows * (t + caption)), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    start = time.perf_counter()
    for i in range(args.count):
        seed = args.seed + i
        spec = sample_person(seed)
        sample = render_sample(clothed_mesh(spec, model), seed, size=args.size, camera=args.camera)
        mask = np.repeat(sample.mask[..., None].astype(np.uint8) * 255, 3, axis=2)
        tiles = [sample.rgb, mask, sample.normal]
        r, c = divmod(i, cols)
        x0, y0 = c * (3 * t + 8), r * (t + caption)
        for k, img in enumerate(tiles):
            sheet.paste(Image.fromarray(img).resize((t, t), Image.BILINEAR), (x0 + k * t, y0))
        ph = spec.phenotype_dict
        text = (f"#{seed} {spec.summary()}\n"
                f"g{ph['gender']:.2f} a{ph['age']:.2f} w{ph['weight']:.2f} h{ph['height']:.2f} "
                f"{sample.light['backdrop']}")
        draw.text((x0 + 2, y0 + t + 1), text, fill=(0, 0, 0))
        print(f"[{i + 1}/{args.count}] seed {seed}: {spec.summary()} "
              f"({time.perf_counter() - start:.0f} s)", file=sys.stderr)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(args.out)
    print(f"wrote {args.out} ({sheet.size[0]}x{sheet.size[1]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Folders of test photos for batch benchmarks and fault tests: real photos, variants,
synthetic renders and broken files.

Real photos come from the packages (scikit-image's astronaut, matplotlib's Grace Hopper) and
the package's sample; variants (mirrored, rescaled, re-framed, re-lit) give distinct files
of the same people. Synthetic photos are Anny bodies of random shape and pose, coloured per
body part and rendered with pyrender over a noisy gradient backdrop.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageEnhance

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "samples" / "ryota.png"


def real_photos() -> list[np.ndarray]:
    import matplotlib.cbook
    import skimage.data

    hopper = matplotlib.cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)
    return [np.array(Image.open(SAMPLE).convert("RGB")),
            skimage.data.astronaut(), np.array(Image.open(hopper).convert("RGB"))]


def variant(img: np.ndarray, rng: np.random.Generator) -> Image.Image:
    """A mirrored / rescaled / re-framed / re-lit copy of a photo."""
    im = Image.fromarray(img)
    if rng.uniform() < 0.5:
        im = im.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
    s = rng.uniform(0.75, 1.25)
    im = im.resize((max(96, int(im.width * s)), max(96, int(im.height * s))), Image.LANCZOS)
    pad = int(rng.integers(0, 40))
    canvas = Image.new("RGB", (im.width + 2 * pad, im.height + 2 * pad),
                       tuple(int(c) for c in rng.integers(0, 255, 3)))
    canvas.paste(im, (pad, pad))
    return ImageEnhance.Brightness(canvas).enhance(rng.uniform(0.8, 1.2))


def synthetic_photo(rng: np.random.Generator, size: int = 512) -> Image.Image:
    """An Anny body of random shape and a mild random pose, rendered over a photo-like backdrop."""
    import torch

    from avatar.body.model import load_body_model
    from avatar.render import get_renderer, look_from

    model = load_body_model()
    phen = torch.tensor(rng.uniform(0.15, 0.85, (1, 6)), dtype=torch.float32)
    pose = model.pose_from_rotvecs({
        name: rng.normal(0, scale, 3) for name, scale in (
            ("upperarm01.L", 0.5), ("upperarm01.R", 0.5), ("lowerarm01.L", 0.6),
            ("lowerarm01.R", 0.6), ("upperleg01.L", 0.3), ("upperleg01.R", 0.3), ("head", 0.2))})
    with torch.no_grad():
        verts = model(phen, pose).vertices[0].numpy()
    palette = rng.integers(30, 230, (model.num_bones, 3))
    colours = palette[model.vertex_bone].astype(np.uint8)
    centre = (verts.min(0) + verts.max(0)) / 2
    half = 0.55 * float(np.ptp(verts[:, 1]))
    img, mask, _ = get_renderer().render(verts, model.faces, colors=colours,
                                         view=look_from(centre, float(rng.uniform(-30, 30))),
                                         xmag=half, ymag=half, flat=False, size=(size, size))
    ramp = np.linspace(rng.uniform(90, 200), rng.uniform(60, 160), size)[:, None, None]
    backdrop = np.clip(ramp + rng.normal(0, 12, (size, size, 3)), 0, 255)
    out = np.where(mask[..., None], img, backdrop).astype(np.uint8)
    return Image.fromarray(out)


def bad_files(folder: Path, n: int) -> None:
    import skimage.data

    makers = [
        ("corrupt.jpg", lambda p: p.write_bytes(b"\xff\xd8\xff\xe0" + bytes(200))),
        ("empty.png", lambda p: p.write_bytes(b"")),
        ("notes.jpg", lambda p: p.write_text("this is not a photo")),
        ("coffee.png", lambda p: Image.fromarray(skimage.data.coffee()).save(p)),
        ("tiny.png", lambda p: Image.new("RGB", (20, 20)).save(p)),
        ("truncated.png", lambda p: p.write_bytes(_png_bytes()[:300])),
    ]
    for i in range(n):
        name, make = makers[i % len(makers)]
        make(folder / (f"bad{i}_" + name))


def _png_bytes() -> bytes:
    import io

    import skimage.data

    buf = io.BytesIO()
    Image.fromarray(skimage.data.astronaut()).save(buf, format="PNG")
    return buf.getvalue()


def make(out: Path, good: int, synthetic: int, bad: int, seed: int) -> list[Path]:
    rng = np.random.default_rng(seed)
    out.mkdir(parents=True, exist_ok=True)
    photos = real_photos()
    paths = []
    for i in range(good):
        p = out / f"real{i:03d}.jpg"
        variant(photos[i % len(photos)], rng).save(p, quality=92)
        paths.append(p)
    for i in range(synthetic):
        p = out / f"synthetic{i:03d}.png"
        synthetic_photo(rng).save(p)
        paths.append(p)
    bad_files(out, bad)
    return paths

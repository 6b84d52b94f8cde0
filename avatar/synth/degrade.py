"""What real face photos do to a clean render: occluders, glasses, harsh light, low resolution,
strong JPEG.

The synthetic heads (:mod:`avatar.synth.heads`) are rendered with mild sensor noise, blur and
JPEG. Real portraits also have a hand or a phone over part of the face, glasses, a shadow
across half of it, a small face upscaled, and heavy compression. :func:`degrade` adds those,
drawn from a seeded generator, to train the face regressor for them and to test it under them
(``scripts/train_face.py train --degrade``, ``scripts/evaluate_faces.py --degrade``).

Everything is in the image's pixels: the image is a face crop or a portrait whose face fills
most of it (``face_box`` says where the face is otherwise).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: The ends of the hands' skin tones (RGB).
SKIN_DARK = np.array([85.0, 58.0, 45.0])
SKIN_LIGHT = np.array([240.0, 200.0, 180.0])
#: The degradations, in the order they are applied.
KINDS = ("shadow", "glasses", "occluder", "low_res", "jpeg")


@dataclass(frozen=True)
class Degradation:
    """Which degradations to draw and how often: ``chance[kind]`` in [0, 1] (:data:`KINDS`)."""

    shadow: float = 0.3
    glasses: float = 0.2
    occluder: float = 0.35
    low_res: float = 0.25
    jpeg: float = 0.4


def degrade(image: np.ndarray, rng: np.random.Generator, config: Degradation = Degradation(),
            face_box: tuple[float, float, float, float] | None = None
            ) -> tuple[np.ndarray, tuple[str, ...]]:
    """A copy of ``image`` with degradations drawn from ``rng``.

    Args:
        image: (H, W, 3) uint8 RGB.
        rng: the generator (the same seed gives the same result).
        config: each degradation's chance.
        face_box: (u0, v0, u1, v1) pixels of the face; default: the middle 70% of the image.

    Returns:
        ((H, W, 3) uint8, the names of the degradations applied, in :data:`KINDS` order).
    """
    img = np.array(image, np.uint8, copy=True)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"degrade takes an (H, W, 3) uint8 image, not {img.shape}")
    h, w = img.shape[:2]
    if face_box is None:
        face_box = (0.15 * w, 0.15 * h, 0.85 * w, 0.85 * h)
    u0, v0, u1, v1 = (float(x) for x in face_box)
    fw, fh = max(u1 - u0, 1.0), max(v1 - v0, 1.0)
    cu, cv = 0.5 * (u0 + u1), 0.5 * (v0 + v1)  # the face's centre
    applied = []
    draws = {kind: rng.random() < getattr(config, kind) for kind in KINDS}
    if draws["shadow"]:  # a hard light from one side: the other side darker, a soft edge
        angle = rng.uniform(0, 2 * np.pi)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        along = (xx - cu) * np.cos(angle) + (yy - cv) * np.sin(angle)
        edge = rng.uniform(0.02, 0.12) * fw
        t = 1.0 / (1.0 + np.exp(-along / edge))
        dark = rng.uniform(0.25, 0.6)
        gain = (1.0 - t * (1.0 - dark))[..., None]
        tint = np.array([1.0, rng.uniform(0.9, 1.0), rng.uniform(0.8, 1.0)], np.float32)
        img = np.clip(img.astype(np.float32) * gain * tint, 0, 255).astype(np.uint8)
        applied.append("shadow")
    if draws["glasses"]:  # two rims and a bridge across the eyes' line
        cy = v0 + rng.uniform(0.36, 0.46) * fh
        rx, ry = rng.uniform(0.14, 0.2) * fw, rng.uniform(0.08, 0.13) * fh
        colour = tuple(int(c) for c in rng.integers(0, 90, 3))
        thick = max(1, int(round(rng.uniform(0.01, 0.03) * fw)))
        for side in (-1, 1):
            cx = cu + side * rng.uniform(0.2, 0.25) * fw
            cv2.ellipse(img, (int(cx), int(cy)), (int(rx), int(ry)), 0, 0, 360, colour, thick,
                        cv2.LINE_AA)
        cv2.line(img, (int(cu - 0.07 * fw), int(cy)), (int(cu + 0.07 * fw), int(cy)), colour,
                 thick, cv2.LINE_AA)
        applied.append("glasses")
    if draws["occluder"]:  # a hand (skin-coloured blob) or a phone (dark rectangle) at an edge
        side = int(rng.integers(4))
        reach = rng.uniform(0.15, 0.4)
        if rng.random() < 0.5:
            tone = rng.uniform(0, 1)  # from dark to light skin, a little jitter per channel
            skin = (1 - tone) * SKIN_DARK + tone * SKIN_LIGHT + rng.uniform(-12, 12, 3)
            colour = tuple(int(c) for c in np.clip(skin, 0, 255))
            axes = (int(rng.uniform(0.2, 0.35) * fw), int(rng.uniform(0.15, 0.3) * fh))
        else:
            colour = tuple(int(c) for c in rng.integers(10, 70, 3))
            axes = None
        if side == 0:  # from the left
            centre = (u0 + reach * fw - 0.15 * fw, v0 + rng.uniform(0.4, 0.9) * fh)
        elif side == 1:  # right
            centre = (u1 - reach * fw + 0.15 * fw, v0 + rng.uniform(0.4, 0.9) * fh)
        elif side == 2:  # from below (a hand at the chin, a phone at the mouth)
            centre = (u0 + rng.uniform(0.25, 0.75) * fw, v1 - reach * fh + 0.1 * fh)
        else:  # from above (a hand in the hair, a cap's brim)
            centre = (u0 + rng.uniform(0.25, 0.75) * fw, v0 + reach * 0.6 * fh - 0.1 * fh)
        c = (int(centre[0]), int(centre[1]))
        if axes is not None:
            cv2.ellipse(img, c, axes, float(rng.uniform(0, 180)), 0, 360, colour, -1, cv2.LINE_AA)
        else:
            half = (int(rng.uniform(0.12, 0.2) * fw), int(rng.uniform(0.2, 0.3) * fh))
            box = cv2.boxPoints(((float(c[0]), float(c[1])), (2.0 * half[0], 2.0 * half[1]),
                                 float(rng.uniform(-30, 30))))
            cv2.fillConvexPoly(img, np.round(box).astype(np.int32), colour, cv2.LINE_AA)
        applied.append("occluder")
    if draws["low_res"]:  # a small face, upscaled
        factor = rng.uniform(0.25, 0.5)
        small = cv2.resize(img, (max(8, int(w * factor)), max(8, int(h * factor))),
                           interpolation=cv2.INTER_AREA)
        img = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
        applied.append("low_res")
    if draws["jpeg"]:
        quality = int(rng.integers(10, 40))
        ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            from avatar.errors import DependencyError

            raise DependencyError("OpenCV could not encode a JPEG: reinstall "
                                  "opencv-contrib-python-headless")
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
        applied.append("jpeg")
    return img, tuple(applied)

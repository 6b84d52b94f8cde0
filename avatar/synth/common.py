"""What the synthetic people and heads share: colour tables and draws, phenotype draws, the
camera record of a sample, and photo-like backdrops."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from avatar.geometry.camera import Camera

GARMENT_COLOURS = np.array([
    (30, 30, 32), (235, 235, 230), (128, 128, 128), (190, 190, 190), (30, 40, 80),
    (60, 90, 140), (120, 150, 190), (180, 160, 120), (210, 190, 160), (110, 75, 50),
    (100, 105, 60), (40, 80, 50), (110, 30, 40), (180, 30, 35), (220, 120, 40),
    (225, 190, 60), (230, 150, 170), (100, 60, 120), (40, 120, 130), (130, 180, 220)], float)
SKIN_TONES = np.array([
    (250, 222, 196), (238, 196, 168), (222, 172, 140), (196, 138, 104), (160, 104, 76),
    (122, 78, 56), (88, 58, 42)], float)
HAIR_COLOURS = np.array([
    (25, 20, 18), (55, 38, 28), (95, 65, 40), (140, 100, 60), (200, 170, 110),
    (140, 60, 30), (150, 150, 150), (220, 220, 215)], float)


def pick_colour(rng, table, jitter=12.0) -> tuple[int, int, int]:
    """A colour of ``table`` (N, 3) drawn by ``rng``, brightness and channels jittered: sRGB ints."""
    c = table[rng.integers(len(table))] * rng.uniform(0.85, 1.15) + rng.uniform(-jitter, jitter, 3)
    return tuple(int(x) for x in np.clip(np.round(c), 0, 255))


def sample_phenotypes(rng) -> tuple:
    """The six body phenotypes (gender, age, muscle, weight, height, proportions) in [0, 1]:
    mostly clear genders, mostly adults, 8 % extremes each."""
    r = rng.random()
    gender = rng.uniform(0, 0.2) if r < 0.45 else (
        rng.uniform(0.8, 1.0) if r < 0.9 else rng.random())
    r = rng.random()
    age = rng.uniform(0.12, 0.5) if r < 0.12 else (rng.uniform(0.5, 0.85) if r < 0.85
                                                     else rng.uniform(0.85, 1.0))
    values = [gender, age] + [rng.beta(2.0, 2.0) for _ in range(4)]
    for i in range(6):  # extremes, each phenotype independently
        if rng.random() < 0.08:
            values[i] = float(rng.integers(2))
    return tuple(float(np.clip(v, 0.0, 1.0)) for v in values)


@dataclass(frozen=True, eq=False)
class SynthCamera:
    """The camera of a :class:`Sample`.

    Attributes:
        kind: "ortho" (looks down world -Z; ``u = scale * x + cx``, ``v = -scale * y + cy``,
            as :class:`avatar.fitting.body.Camera`) or "persp" (pinhole, intrinsics fx, fy,
            cx, cy in pixels, pose ``view``).
        width, height: image size, pixels.
        view: (4, 4) camera -> world pose (the camera looks down its -Z, +Y up).
        scale: ortho pixels per metre; fx, fy: persp focal lengths, pixels.
        cx, cy: ortho: pixel of the world origin; persp: principal point.
        xmag, ymag: ortho half-width and half-height of the view, metres.
    """

    kind: str
    width: int
    height: int
    view: np.ndarray
    scale: float = 0.0
    fx: float = 0.0
    fy: float = 0.0
    cx: float = 0.0
    cy: float = 0.0
    xmag: float = 0.0
    ymag: float = 0.0

    @property
    def fit_camera(self) -> Camera:
        """The :class:`avatar.fitting.body.Camera` of an orthographic view."""
        if self.kind != "ortho":
            raise ValueError("only an orthographic SynthCamera is a fit Camera")
        return Camera(self.scale, self.cx, self.cy, self.width, self.height)

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world metres -> (N, 2) float64 pixels (u right, v down)."""
        p = np.asarray(points, np.float64)
        if self.kind == "ortho":
            return np.stack((self.scale * p[:, 0] + self.cx, -self.scale * p[:, 1] + self.cy), 1)
        q = (p - self.view[:3, 3]) @ self.view[:3, :3]  # camera coordinates
        z = np.where(-q[:, 2] > 1e-9, -q[:, 2], 1e-9)
        return np.stack((self.fx * q[:, 0] / z + self.cx, -self.fy * q[:, 1] / z + self.cy), 1)

    def to_json(self) -> dict:
        d = {k: getattr(self, k) for k in ("kind", "width", "height", "scale", "fx", "fy", "cx",
                                            "cy", "xmag", "ymag")}
        d["view"] = np.asarray(self.view).tolist()
        return d


def ortho_depth(depth: np.ndarray) -> np.ndarray:
    """pyrender 0.1.45 linearises an orthographic depth buffer with the perspective formula
    (its values are then ~0.013 for a surface 5 m away). Undo that: metres from the camera."""
    seen = depth > 0
    if not seen.any() or np.median(depth[seen]) > 0.5:  # already metric
        return depth.astype(np.float32)
    n, f = 0.01, 20.0  # avatar.render's znear and depth range
    d = depth[seen].astype(np.float64)
    z_ndc = (f + n - 2.0 * n * f / d) / (f - n)
    out = np.zeros(depth.shape, np.float32)
    out[seen] = n + 0.5 * (z_ndc + 1.0) * (f - n)
    return out


def blur(img, sigma):
    """Gaussian blur of ``sigma`` pixels (none for sigma <= 0)."""
    import cv2

    if sigma <= 0:
        return img
    return cv2.GaussianBlur(img, (0, 0), sigma)


def noise_field(rng, h, w, cells, amplitude):
    """Smooth random field (h, w) in [-amplitude, amplitude]."""
    import cv2

    small = rng.uniform(-1, 1, (cells, cells)).astype(np.float32)
    return amplitude * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def backdrop(rng, h, w, floor_v):
    """(h, w, 3) float sRGB 0..1 photo-like background and its parameters."""
    kind = str(rng.choice(("studio", "room", "outdoor")))

    def muted():
        base = rng.uniform(0.15, 0.85)
        return np.clip(base + rng.uniform(-0.12, 0.12, 3), 0, 1)

    y = np.linspace(0, 1, h)[:, None, None]
    x = np.linspace(0, 1, w)[None, :, None]
    top, bottom = muted(), muted()
    angle = rng.uniform(-0.4, 0.4)
    ramp = np.clip(y * math.cos(angle) + (x - 0.5) * math.sin(angle), 0, 1)
    img = top * (1 - ramp) + bottom * ramp
    horizon = int(np.clip(floor_v + rng.uniform(-0.25, 0.05) * h, 0.3 * h, h))
    if kind in ("room", "outdoor"):
        wall = muted() if kind == "room" else np.array([0.55, 0.7, 0.9]) * rng.uniform(0.7, 1.1)
        ground = muted() if kind == "room" else np.array(
            [(0.35, 0.45, 0.25), (0.45, 0.42, 0.38), (0.6, 0.6, 0.6)][rng.integers(3)])
        img = np.where(np.arange(h)[:, None, None] < horizon, wall * (0.85 + 0.15 * (1 - y)),
                       ground * (0.8 + 0.2 * y))
        for _ in range(rng.integers(0, 5)):  # furniture, windows, trees: blurred boxes
            x0, y0 = rng.integers(0, w), rng.integers(0, max(horizon, 1))
            bw, bh = rng.integers(w // 12, w // 3), rng.integers(h // 12, h // 2)
            box = np.zeros((h, w), np.float32)
            box[y0:y0 + bh, x0:x0 + bw] = 1.0
            box = blur(box, rng.uniform(1, 6))[..., None]
            img = img * (1 - box) + muted() * box
        img = blur(img.astype(np.float32), 1.0)
    img = img * (1 + noise_field(rng, h, w, 6, rng.uniform(0.03, 0.12)))[..., None]
    img = img + rng.normal(0, rng.uniform(0.005, 0.02), img.shape)
    return np.clip(img, 0, 1).astype(np.float32), {"backdrop": kind, "horizon": horizon}

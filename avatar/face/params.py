"""The face's parameters and the crop the face networks see.

Shared by the regressor (:mod:`avatar.face.regressor`), the landmark fit (:mod:`avatar.fitting.face`)
and the fusion into the body (:mod:`avatar.stages.fuse`), so all three speak of the same numbers.

**View frame**: the axes of the image: +X to the image's right, +Y up (the image's v grows
down), +Z towards the viewer. For :class:`avatar.fitting.body.Camera` (orthographic, looking down
world -Z) the view frame's axes *are* the world axes.

**Camera**: weak perspective (scaled orthographic) in the pixels of the image the parameters refer
to (a face crop or the photo): a head-frame point ``p`` (metres, :mod:`avatar.face.model`'s head
frame) lands at ``u = scale * (R p)_x + tu``, ``v = -scale * (R p)_y + tv``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

#: Side of the square face crop the networks see, pixels.
CROP_SIZE = 224
#: The crop's side in units of the landmarks' extent (the larger side of their bounding box).
CROP_EXTENT = 1.4


@dataclass(frozen=True, eq=False)  # arrays inside: compare by identity
class FaceParams:
    """One face: shape, expression, pose, camera, light and albedo.

    Attributes:
        identity: (Ki,) float32 identity coefficients (~N(0, 1)), :class:`FaceModel` order;
            may be shorter than the model's Ki (the rest are 0).
        expression: (Ke,) float32 facial-action weights in [0, 1] (52, Anny's order).
        jaw: (3,) float32 rotation vector of the jaw, radians, head-frame axes.
        eyes: (2, 3) float32 rotation vectors of the left and right eyeball, radians.
        rotation: (3, 3) float32 head frame -> view frame (see the module docstring).
        scale: pixels per metre of the image the parameters refer to.
        translation: (2,) float32 pixels (u, v) where the head frame's origin projects.
        light: (9, 3) float32 second-order spherical-harmonics lighting per linear-RGB
            channel, view-frame normals, basis order of :func:`sh_basis`.
        albedo: (3,) float32 linear RGB skin albedo in [0, 1].
    """

    identity: np.ndarray
    expression: np.ndarray
    jaw: np.ndarray
    eyes: np.ndarray
    rotation: np.ndarray
    scale: float
    translation: np.ndarray
    light: np.ndarray
    albedo: np.ndarray

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) head-frame metres -> (N, 2) float64 pixels (u right, v down)."""
        q = np.asarray(points, np.float64) @ np.asarray(self.rotation, np.float64).T
        return np.stack((self.scale * q[:, 0] + self.translation[0],
                         -self.scale * q[:, 1] + self.translation[1]), axis=1)

    def transformed(self, a: float, b: np.ndarray) -> "FaceParams":
        """The same face in another image whose pixels are ``a * (u, v) + b`` of this one's
        (a scale ``a`` > 0 and a shift ``b`` (2,): e.g. from a crop into the photo)."""
        if not a > 0:
            raise ValueError(f"the image scale must be positive, got {a}")
        return replace(self, scale=float(self.scale * a),
                       translation=(a * np.asarray(self.translation, np.float64)
                                    + np.asarray(b, np.float64)).astype(np.float32))

    def is_finite(self) -> bool:
        """Whether every number is finite."""
        arrays = (self.identity, self.expression, self.jaw, self.eyes, self.rotation,
                  self.translation, self.light, self.albedo, np.float64(self.scale))
        return all(bool(np.isfinite(np.asarray(x)).all()) for x in arrays)


@dataclass(frozen=True, eq=False)
class FaceCrop:
    """A square face crop and where it came from.

    Attributes:
        image: (S, S, 3) uint8 RGB, S = :data:`CROP_SIZE` (black outside the photo).
        scale: crop pixels per photo pixel.
        offset: (2,) float64: ``crop = scale * photo + offset`` (u, v).
        inside: fraction of the crop's pixels that lie inside the photo.
    """

    image: np.ndarray
    scale: float
    offset: np.ndarray
    inside: float

    def to_photo(self, params: FaceParams) -> FaceParams:
        """Parameters of the crop's pixels -> the photo's."""
        return params.transformed(1.0 / self.scale, -np.asarray(self.offset) / self.scale)

    def from_photo(self, params: FaceParams) -> FaceParams:
        """Parameters of the photo's pixels -> the crop's."""
        return params.transformed(self.scale, np.asarray(self.offset))


def crop_window(landmarks_2d: np.ndarray, extent: float = CROP_EXTENT) -> tuple[np.ndarray, float]:
    """The crop's centre (2,) and side (pixels) from face landmarks (N, 2) pixels: the centre
    of their bounding box and ``extent`` times its larger side."""
    pts = np.asarray(landmarks_2d, np.float64)[:, :2]
    if pts.ndim != 2 or len(pts) < 2 or not np.isfinite(pts).all():
        raise ValueError(f"need at least 2 finite (u, v) landmarks, got shape {pts.shape}")
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    side = float(extent * max(hi[0] - lo[0], hi[1] - lo[1]))
    if not side >= 1.0:
        raise ValueError(f"the landmarks span {side / extent:.2f} px: too small to crop a face")
    return (lo + hi) / 2.0, side


def face_crop(rgb: np.ndarray, centre: np.ndarray, side: float, size: int = CROP_SIZE) -> FaceCrop:
    """Cut an axis-aligned square of ``side`` photo pixels centred on ``centre`` (u, v) and
    resample it to ``size`` x ``size`` (area filter when shrinking; black outside the photo)."""
    import cv2

    h, w = rgb.shape[:2]
    s = size / float(side)
    off = np.array([size / 2.0 - s * centre[0], size / 2.0 - s * centre[1]])
    m = np.array([[s, 0.0, off[0]], [0.0, s, off[1]]])
    src = np.ascontiguousarray(rgb)
    if s < 1.0:  # warpAffine does not low-pass: blur the window (and a margin) first
        pad = int(side / 2 + 4)
        u0, v0 = max(0, int(centre[0]) - pad), max(0, int(centre[1]) - pad)
        u1, v1 = min(w, int(centre[0]) + pad + 1), min(h, int(centre[1]) + pad + 1)
        if u1 > u0 and v1 > v0:
            window = cv2.GaussianBlur(src[v0:v1, u0:u1], (0, 0), 0.5 / s)
            src = src.copy()
            src[v0:v1, u0:u1] = window
    img = cv2.warpAffine(src, m, (size, size), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT)
    # Fraction of the crop inside the photo.
    u0, v0 = -off / s
    u1, v1 = (size - off) / s
    iw = max(0.0, min(u1, w) - max(u0, 0.0))
    ih = max(0.0, min(v1, h) - max(v0, 0.0))
    inside = float(iw * ih / ((u1 - u0) * (v1 - v0)))
    return FaceCrop(image=img, scale=s, offset=off, inside=inside)


def sh_basis(normals: np.ndarray) -> np.ndarray:
    """(N, 3) unit normals -> (N, 9) float64 real spherical harmonics up to l = 2 (constant
    factors included): 1, y, z, x, xy, yz, 3z^2 - 1, xz, x^2 - y^2."""
    n = np.asarray(normals, np.float64)
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    c0, c1, c2 = 0.2820948, 0.4886025, 1.0925484
    return np.stack((np.full_like(x, c0), c1 * y, c1 * z, c1 * x, c2 * x * y, c2 * y * z,
                     0.3153916 * (3 * z * z - 1), c2 * x * z, 0.5462742 * (x * x - y * y)), 1)

"""The body's shape from the photo, before the fit: the shape network's phenotype estimate.

One orthographic view of a clothed person leaves the body's shape as ambiguous as its depth:
the fit (:mod:`avatar.fitting.body`) can make a body fill a loose top's silhouette by growing
wider or heavier, and its shape prior only pulls towards the population's middle. The shape
network (:mod:`avatar.models.shape`, ``body_shape`` in the registry), trained on synthetic
people seen by MediaPipe, reads what the detector gave a build that speaks of the body's build
rather than its pose (the silhouette's widths across the torso and every limb, the limbs'
lengths in the world landmarks and in the photo) and estimates the six phenotypes; the fit
starts from that estimate and its shape prior pulls towards it.

Frames and units: 2D landmarks in pixels (u right, v down); the mask (H, W) bool in the same
pixels; widths are divided by the torso's length in pixels (shoulder midpoint to hip
midpoint), so the features do not depend on the photo's resolution or the person's size in it.
"""

from __future__ import annotations

import functools

import numpy as np

from avatar.body.lift import LIMB_LANDMARKS, MIN_VISIBILITY
from avatar.registry import checked_file, installed, onnx_session

#: Points along the torso axis (0: the shoulders' midpoint, 1: the hips') where its width is read.
TORSO_STATIONS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.2)
#: MediaPipe landmark pairs of the limbs whose widths are read: upper arms, forearms, thighs,
#: shins (left, right).
WIDTH_LIMBS = ((11, 13), (12, 14), (13, 15), (14, 16), (23, 25), (24, 26), (25, 27), (26, 28))
#: Points along each limb (0: its first landmark, 1: its second) where its width is read.
LIMB_STATIONS = (0.3, 0.5, 0.7)
#: Silhouette features: torso widths, limb widths, limb seen flags, the mask's area and height.
SILHOUETTE_FEATURES = len(TORSO_STATIONS) + len(WIDTH_LIMBS) * (len(LIMB_STATIONS) + 1) + 2
#: The longest half-width read, in torso lengths.
MAX_HALF_WIDTH = 1.5


def _run_half_widths(mask: np.ndarray, centres: np.ndarray, direction: np.ndarray,
                     limit_px: float) -> np.ndarray:
    """(M,) pixels: for each centre (M, 2) (u, v), how far the mask runs on from it along
    ``direction`` (M, 2) unit vectors, one-pixel steps, up to ``limit_px``; 0 where the centre
    itself is outside the mask or the photo."""
    h, w = mask.shape
    steps = np.arange(int(np.ceil(limit_px)) + 1, dtype=np.float64)
    pts = centres[:, None, :] + steps[None, :, None] * direction[:, None, :]
    u = np.round(pts[..., 0]).astype(np.int64)
    v = np.round(pts[..., 1]).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    on = np.zeros(u.shape, bool)
    on[inside] = mask[v[inside], u[inside]]
    off = ~on
    first_off = np.where(off.any(axis=1), off.argmax(axis=1), len(steps))
    return np.maximum(first_off - 0.5, 0.0)


def _widths(mask: np.ndarray, a: np.ndarray, b: np.ndarray, stations, scale: float
            ) -> np.ndarray:
    """Widths of the mask's run through points of the segment a -> b (pixels, (2,) each),
    across it, at ``stations`` (fractions along it), divided by ``scale`` pixels."""
    d = b - a
    n = float(np.linalg.norm(d))
    if n < 1e-6:
        return np.zeros(len(stations))
    across = np.array([-d[1], d[0]]) / n
    centres = a[None] + np.asarray(stations, np.float64)[:, None] * d[None]
    limit = MAX_HALF_WIDTH * scale
    k = len(centres)
    half = _run_half_widths(mask, np.concatenate((centres, centres)),
                            np.concatenate((np.tile(across, (k, 1)), np.tile(-across, (k, 1)))),
                            limit)
    return (half[:k] + half[k:]) / scale


def silhouette_features(keypoints: np.ndarray, visibility: np.ndarray, mask: np.ndarray
                        ) -> np.ndarray:
    """The silhouette's widths across the torso and the limbs, in torso lengths.

    Args:
        keypoints: (33, 2) MediaPipe pose landmarks, pixels; visibility: (33,).
        mask: (H, W) bool person mask.

    Returns:
        (:data:`SILHOUETTE_FEATURES`,) float32: the torso's widths at
        :data:`TORSO_STATIONS`, then per limb of :data:`WIDTH_LIMBS` its widths at
        :data:`LIMB_STATIONS` and 1 when both its ends are seen (0 and zero widths when not),
        then the mask's area and its height, over the torso length squared and the torso
        length. All zero when the shoulders or hips are not seen.
    """
    kp = np.nan_to_num(np.asarray(keypoints, np.float64))
    vis = np.nan_to_num(np.asarray(visibility, np.float64))
    mask = np.asarray(mask, bool)
    out = np.zeros(SILHOUETTE_FEATURES, np.float32)
    if not (vis[[11, 12, 23, 24]] >= MIN_VISIBILITY).all() or not mask.any():
        return out
    shoulders, hips = 0.5 * (kp[11] + kp[12]), 0.5 * (kp[23] + kp[24])
    torso = float(np.linalg.norm(hips - shoulders))
    if torso < 2.0:
        return out
    at = 0
    out[at:at + len(TORSO_STATIONS)] = _widths(mask, shoulders, hips, TORSO_STATIONS, torso)
    at += len(TORSO_STATIONS)
    for i, j in WIDTH_LIMBS:
        if min(vis[i], vis[j]) >= MIN_VISIBILITY:
            out[at:at + len(LIMB_STATIONS)] = _widths(mask, kp[i], kp[j], LIMB_STATIONS, torso)
            out[at + len(LIMB_STATIONS)] = 1.0
        at += len(LIMB_STATIONS) + 1
    rows = np.flatnonzero(mask.any(axis=1))
    out[at] = mask.sum() / torso ** 2
    out[at + 1] = (rows[-1] - rows[0] + 1) / torso
    return out


def limb_lengths(keypoints: np.ndarray, world: np.ndarray) -> np.ndarray:
    """The 14 limbs of :data:`avatar.body.lift.LIMB_LANDMARKS`: their lengths in MediaPipe's
    world landmarks (metres) and in the photo (over the torso's length in pixels).

    Args:
        keypoints: (N, 33, 2) pixels; world: (N, 33, 3) world landmarks, metres.

    Returns:
        (N, 28) float32: 14 world lengths, then 14 photo lengths (zero where the torso has no
        length in the photo).
    """
    kp = np.nan_to_num(np.asarray(keypoints, np.float64))
    w = np.nan_to_num(np.asarray(world, np.float64))
    a = np.array([i for i, _ in LIMB_LANDMARKS])
    b = np.array([j for _, j in LIMB_LANDMARKS])
    torso = np.linalg.norm(0.5 * (kp[:, 11] + kp[:, 12]) - 0.5 * (kp[:, 23] + kp[:, 24]), axis=1)
    photo = np.linalg.norm(kp[:, b] - kp[:, a], axis=2)
    photo = np.where(torso[:, None] >= 2.0, photo / np.maximum(torso, 2.0)[:, None], 0.0)
    return np.concatenate((np.linalg.norm(w[:, b] - w[:, a], axis=2), photo),
                          axis=1).astype(np.float32)


def network_input(keypoints: np.ndarray, world: np.ndarray, mask_features: np.ndarray
                  ) -> np.ndarray:
    """The shape network's input: what says something of the body's build and not of its pose.

    Args:
        keypoints: (N, 33, 2) pixels; world: (N, 33, 3) world landmarks;
        mask_features: (N, :data:`SILHOUETTE_FEATURES`) of :func:`silhouette_features`.

    Returns:
        (N, :data:`SILHOUETTE_FEATURES` + 28) float32: the silhouette's widths, then
        :func:`limb_lengths`.
    """
    sil = np.asarray(mask_features, np.float32).reshape(len(keypoints), -1)
    return np.concatenate((sil, limb_lengths(keypoints, world)), axis=1).astype(np.float32)


class OnnxShapeNetwork:
    """The shape network through onnxruntime."""

    def __init__(self, path, threads: int = 1):
        self.session = onnx_session(path, threads)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """(N, D) :func:`network_input` -> (N, 6) float32 phenotypes in [0, 1]."""
        return self.session.run(["phenotypes"], {"x": np.asarray(x, np.float32)})[0]


@functools.lru_cache(maxsize=2)
def load_shape_network(name: str = "body_shape", threads: int = 1) -> OnnxShapeNetwork:
    """The installed network ``name``, its checksum checked (DependencyError when damaged)."""
    path, _ = checked_file(name, "body_shape", "onnx")
    return OnnxShapeNetwork(path, threads)


def shape_available(name: str = "body_shape") -> bool:
    """Whether the shape network ``name`` is installed."""
    return installed(name, "body_shape")


def estimate_phenotypes(keypoints: np.ndarray, visibility: np.ndarray,
                        world: np.ndarray | None, mask: np.ndarray,
                        network: str | None = "body_shape") -> np.ndarray | None:
    """The six phenotypes (:data:`avatar.body.model.PHENOTYPES` order) the shape network reads
    from a detection, or None: no network named or installed, no usable world landmarks, or
    the torso not seen (the fit then starts from the population's middle).

    Args:
        keypoints: (33, 2) pixels; visibility: (33,); world: (33, 3) or None; mask: (H, W) bool.

    Returns:
        (6,) float64 in [0, 1], or None.
    """
    if network is None or world is None or not np.isfinite(world).all():
        return None
    if not shape_available(network):
        return None
    feats = silhouette_features(keypoints, visibility, mask)
    if not feats.any():
        return None
    x = network_input(np.asarray(keypoints)[None], np.asarray(world)[None], feats[None])
    return load_shape_network(network)(x)[0].astype(np.float64)

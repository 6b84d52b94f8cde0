"""Limb directions in depth for the body fit, from MediaPipe's pose landmarks.

MediaPipe's ``pose_world_landmarks`` (33 joints in metres, learned from real people) say which
way each limb points in depth, which one orthographic view of 2D keypoints cannot. This module
turns them into the 14 unit limb directions of :data:`avatar.fitting.body.WORLD_LIMBS` and
their weights, either as MediaPipe gives them (depth scaled by a calibration factor) or
corrected by the limb-direction network (:mod:`avatar.models.lift`, ``limb_lift`` in the
registry) when it is installed.

Frames: world axes (x to the photo's right, y up, z towards the camera); 2D landmarks in
pixels (u right, v down).
"""

from __future__ import annotations

import functools

import numpy as np

from avatar.registry import checked_file, installed, onnx_session

#: MediaPipe landmark index pairs of :data:`avatar.fitting.body.WORLD_LIMBS` (same order).
LIMB_LANDMARKS = ((11, 13), (13, 15), (12, 14), (14, 16), (23, 25), (25, 27), (24, 26),
                  (26, 28), (27, 31), (28, 32), (12, 11), (24, 23), (23, 11), (24, 12))
#: Landmarks whose visibility counts for a 2D point to be used in the network's input.
MIN_VISIBILITY = 0.3


def mediapipe_directions(world: np.ndarray, depth_scale: float = 1.0) -> np.ndarray:
    """Unit limb directions of MediaPipe's world landmarks.

    Args:
        world: (..., 33, 3) world landmarks (world axes, metres).
        depth_scale: factor on z before normalising (MediaPipe's depth calibration).

    Returns:
        (..., 14, 3) float32 unit vectors (zero where a limb has no length or is not finite).
    """
    w = np.nan_to_num(np.asarray(world, np.float64))
    a = np.array([i for i, _ in LIMB_LANDMARKS])
    b = np.array([j for _, j in LIMB_LANDMARKS])
    d = (w[..., b, :] - w[..., a, :]) * np.array([1.0, 1.0, depth_scale])
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    return np.where(n > 1e-6, d / np.maximum(n, 1e-6), 0.0).astype(np.float32)


def network_input(keypoints: np.ndarray, visibility: np.ndarray, world: np.ndarray
                  ) -> np.ndarray:
    """The limb-direction network's input.

    The 2D landmarks are centred on the visible ones' mean and divided by their RMS radius,
    with v flipped to point up (world axes); landmarks below :data:`MIN_VISIBILITY` are zeroed.
    The world landmarks stay in metres (hip-centred), followed by MediaPipe's own unit limb
    directions (the network corrects those).

    Args:
        keypoints: (N, 33, 2) pixels; visibility: (N, 33); world: (N, 33, 3).

    Returns:
        (N, 33*2 + 33 + 33*3 + 14*3) float32.
    """
    kp = np.asarray(keypoints, np.float64)
    vis = np.asarray(visibility, np.float64)
    seen = vis >= MIN_VISIBILITY
    count = np.maximum(seen.sum(axis=1, keepdims=True), 1)
    centre = (kp * seen[..., None]).sum(axis=1, keepdims=True) / count[..., None]
    rel = (kp - centre) * np.array([1.0, -1.0])
    radius = np.sqrt(((rel ** 2).sum(-1) * seen).sum(axis=1, keepdims=True) / count)
    rel = np.where(seen[..., None], rel / np.maximum(radius, 1e-6)[..., None], 0.0)
    w = np.nan_to_num(np.asarray(world, np.float64))
    parts = (rel.reshape(len(kp), -1), vis, w.reshape(len(kp), -1),
             mediapipe_directions(w).reshape(len(kp), -1))
    return np.concatenate(parts, axis=1).astype(np.float32)


class OnnxLimbLift:
    """The limb-direction network through onnxruntime."""

    def __init__(self, path, threads: int = 1):
        self.session = onnx_session(path, threads)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """(N, D) :func:`network_input` -> (N, 14, 3) float32 unit limb directions."""
        return self.session.run(["directions"], {"x": np.asarray(x, np.float32)})[0]


@functools.lru_cache(maxsize=2)
def load_limb_lift(name: str = "limb_lift", threads: int = 1) -> OnnxLimbLift:
    """The installed network ``name``, its checksum checked (DependencyError when damaged)."""
    path, _ = checked_file(name, "limb_lift", "onnx")
    return OnnxLimbLift(path, threads)


def lift_available(name: str = "limb_lift") -> bool:
    """Whether the limb-direction network ``name`` is installed."""
    return installed(name, "limb_lift")


def limb_directions(keypoints: np.ndarray, visibility: np.ndarray, world: np.ndarray | None,
                    network: str | None = "limb_lift", depth_scale: float = 0.9
                    ) -> tuple[np.ndarray, str] | tuple[None, str]:
    """The 14 limb directions the body fit aims at, and where they came from.

    Args:
        keypoints: (33, 2) pixels; visibility: (33,); world: (33, 3) world landmarks or None.
        network: the registry name of the limb-direction network, or None: MediaPipe's own.
        depth_scale: the depth calibration of MediaPipe's own directions.

    Returns:
        ((14, 3) float32 unit directions, "network" | "mediapipe"), or (None, "none") without
        world landmarks.
    """
    if world is None or not np.isfinite(world).all():
        return None, "none"
    if network is not None and lift_available(network):
        x = network_input(keypoints[None], visibility[None], world[None])
        return load_limb_lift(network)(x)[0], "network"
    return mediapipe_directions(world, depth_scale), "mediapipe"

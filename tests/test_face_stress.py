"""Stress (slow): 500 synthetic heads with exaggerated expressions and poses, rendered and then
degraded (tiny, blurred, half outside the image, dark and noisy), through detection, the face
stage (crop, regressor, landmark fit, detail, placement) and a fusion.

Every head must end in one of: no face found (the plan's skip), a typed FitError, or finite
parameters and a closed, edge-manifold fused surface. Nothing else, and never NaN or Inf.

    python -m pytest -m slow tests/test_face_stress.py
"""

from __future__ import annotations

import dataclasses
from collections import Counter

import cv2
import numpy as np
import pytest

HEADS = int(__import__("os").environ.get("AVATAR_STRESS_HEADS", 500))
SEED = 700000
CASES = ("clean", "tiny", "blurred", "half_outside", "dark_noisy")


def _exaggerated(spec):
    """The spec with its facial actions doubled (clipped to 1) and its head turned 2.5x."""
    actions = tuple((name, min(1.0, 2.0 * w)) for name, w in spec.facial_actions)
    pose = tuple((bone, tuple(2.5 * np.asarray(rv)) if bone == "head" else rv)
                 for bone, rv in spec.pose)
    return dataclasses.replace(spec, facial_actions=actions, pose=pose)


def _degrade(rgb: np.ndarray, case: str, rng) -> np.ndarray:
    h, w = rgb.shape[:2]
    if case == "tiny":
        side = int(rng.integers(24, 64))
        return cv2.resize(rgb, (side, side), interpolation=cv2.INTER_AREA)
    if case == "blurred":
        return cv2.GaussianBlur(rgb, (0, 0), float(rng.uniform(2.0, 6.0)))
    if case == "half_outside":
        out = np.zeros_like(rgb)
        du, dv = int(rng.integers(-w // 2, w // 2)), int(rng.integers(-h // 2, h // 2))
        m = np.float32([[1, 0, du], [0, 1, dv]])
        return cv2.warpAffine(rgb, m, (w, h), dst=out, borderMode=cv2.BORDER_CONSTANT)
    if case == "dark_noisy":
        noisy = rgb.astype(np.float32) * rng.uniform(0.1, 0.4) + rng.normal(0, 12, rgb.shape)
        return np.clip(noisy, 0, 255).astype(np.uint8)
    return rgb


@pytest.mark.slow
def test_face_stage_on_500_degraded_heads():
    import trimesh

    from avatar.config import DetectConfig, FaceConfig
    from avatar.errors import FitError
    from avatar.stages.face import run_face
    from avatar.face.model import load_face_model
    from avatar.geometry.camera import Camera
    from avatar.fitting.face import similarity_start
    from avatar.records import Surface
    from avatar.stages.fuse import fuse_face
    from avatar.pipeline import get_detector
    from avatar.geometry.grid import is_clean
    from avatar.synth.heads import head_mesh, load_head_model, render_head, sample_head

    heads, fm = load_head_model(), load_face_model()
    detector = get_detector(DetectConfig())
    config = FaceConfig(detail=True)  # the detail path too (off by default)
    outcomes = Counter()
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.12)
    for k in range(HEADS):
        seed = SEED + k
        case = CASES[k % len(CASES)]
        rng = np.random.default_rng(seed)
        spec = _exaggerated(sample_head(seed))
        rgb = _degrade(render_head(head_mesh(spec, heads, levels=1), seed).rgb, case, rng)
        faces = [f for f in detector.detect(rgb).faces if f.landmarks is not None]
        if not faces:
            outcomes[(case, "no face")] += 1
            continue
        lm = faces[0].landmarks
        assert np.isfinite(lm).all()
        camera = Camera(scale=similarity_start(fm, lm).scale, cx=0.0, cy=0.0,
                        width=rgb.shape[1], height=rgb.shape[0])
        try:
            stage = run_face(rgb, lm, camera, np.zeros(3), config, detail=rgb.shape[0] >= 80)
        except FitError as exc:
            assert "face" in str(exc)
            outcomes[(case, "FitError")] += 1
            continue
        p = stage.fit.params
        assert p.is_finite(), (seed, case)
        assert 0 <= p.expression.min() and p.expression.max() <= 1
        placed = stage.placed
        assert np.isfinite(placed.vertices).all() and np.isfinite(placed.morph_basis).all()
        v = np.asarray(sphere.vertices) + placed.vertices.mean(axis=0)
        f = np.asarray(sphere.faces, np.int64)
        weights = np.zeros((len(v), 4), np.float32)
        weights[:, 0] = 1
        fused = fuse_face(Surface(v, f, np.zeros((1, 2), np.float32), np.zeros_like(f),
                                  np.zeros(len(f), np.int64), np.zeros((len(v), 4), np.uint16),
                                  weights), placed, levels=1).surface
        assert is_clean(fused.vertices, fused.faces), (seed, case)
        assert np.isfinite(fused.morph_deltas).all()
        outcomes[(case, "ok")] += 1
    print(dict(outcomes))
    per_case = HEADS / len(CASES)
    for case in CASES:  # a FitError is allowed but rare, on any degradation
        assert outcomes[(case, "FitError")] <= 0.05 * per_case, (case, outcomes)
    assert sum(n for (case, what), n in outcomes.items() if case == "clean" and what == "ok") \
        >= 0.8 * HEADS / len(CASES)  # the clean renders mostly get a face

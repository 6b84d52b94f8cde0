"""fitting.face: the landmark fit recovers known faces, stays bounded, fails clearly."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from avatar.config import FaceConfig
from avatar.errors import FitError
from avatar.face.model import load_face_model
from avatar.face.params import FaceParams, crop_window, face_crop
from avatar.fitting.face import (fit_face, inter_ocular_px, landmark_error_iod,
                                 similarity_start)


@pytest.fixture(scope="module")
def fm():
    return load_face_model()


def _rotation(rx, ry, rz):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec([rx, ry, rz]).as_matrix().astype(np.float32)


def _params(fm, seed=0, identity=0.8, expression=True):
    rng = np.random.default_rng(seed)
    ident = np.zeros(fm.num_identity, np.float32)
    ident[:10] = identity * rng.standard_normal(10)
    expr = np.zeros(fm.num_expression, np.float32)
    if expression:
        expr[fm.expression_labels.index("jawOpen")] = 0.4
        expr[fm.expression_labels.index("mouthSmileLeft")] = 0.5
    return FaceParams(identity=ident, expression=expr, jaw=np.zeros(3, np.float32),
                      eyes=np.zeros((2, 3), np.float32), rotation=_rotation(0.1, -0.3, 0.05),
                      scale=2500.0, translation=np.array([320.0, 240.0], np.float32),
                      light=np.zeros((9, 3), np.float32), albedo=np.full(3, 0.5, np.float32))


def _landmarks(fm, p: FaceParams) -> np.ndarray:
    """(478, 3) MediaPipe-like landmarks of a known face: u, v pixels, z relative pixels."""
    v = fm.vertices(p.identity[None], p.expression[None], p.jaw[None], p.eyes[None])[0]
    lm3 = fm.landmarks(v).astype(np.float64)
    uv = p.project(lm3)
    z = -(p.scale * (lm3 @ np.asarray(p.rotation, np.float64).T)[:, 2])
    return np.column_stack((uv, z - z.mean())).astype(np.float32)


def test_fit_recovers_a_known_face(fm):
    truth = _params(fm)
    lm = _landmarks(fm, truth)
    default = fit_face(fm, lm, None, FaceConfig(), scale=truth.scale)
    assert default.error_iod < 0.02
    # With weak priors and more steps the optimiser reaches the exact landmarks.
    fit = fit_face(fm, lm, None, FaceConfig(w_identity=0.01, w_expression=0.01, iterations=400),
                   scale=truth.scale)
    assert fit.error_iod < 0.003
    r = fit.params.rotation @ truth.rotation.T
    angle = np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
    assert angle < 3.0
    np.testing.assert_allclose(fit.params.translation, truth.translation, atol=0.03 * fit.iod_px)
    assert fit.params.scale == truth.scale  # shared with the body camera
    jaw = fm.expression_labels.index("jawOpen")
    assert fit.params.expression[jaw] > 0.15  # the open mouth is seen


def test_similarity_start_is_exact_for_the_mean_head(fm):
    truth = _params(fm, identity=0.0, expression=False)
    start = similarity_start(fm, _landmarks(fm, truth))
    np.testing.assert_allclose(start.rotation, truth.rotation, atol=1e-4)
    assert start.scale == pytest.approx(truth.scale, rel=1e-4)
    np.testing.assert_allclose(start.translation, truth.translation, atol=1e-2)
    assert landmark_error_iod(fm, start, _landmarks(fm, truth))["mean"] < 1e-4


def test_fit_is_deterministic_and_bounded(fm):
    lm = _landmarks(fm, _params(fm, seed=3))
    noisy = lm + np.random.default_rng(1).normal(0, 8.0, lm.shape).astype(np.float32)
    cfg = FaceConfig(w_identity=0.01, w_expression=0.01)  # weak priors: the bounds must hold
    a = fit_face(fm, noisy, None, cfg)
    b = fit_face(fm, noisy, None, cfg)
    np.testing.assert_array_equal(a.params.identity, b.params.identity)
    assert a.params.is_finite()
    assert a.params.expression.min() >= 0 and a.params.expression.max() <= 1
    assert np.abs(a.params.eyes).max() <= cfg.max_gaze + 1e-6


def test_the_regressor_start_is_used(fm):
    truth = _params(fm, seed=5)
    lm = _landmarks(fm, truth)
    fit = fit_face(fm, lm, truth, FaceConfig(iterations_rigid=0, iterations=0))
    assert fit.start.startswith("regressor") and fit.error_iod < 1e-4


def test_a_strong_prior_holds_the_identity_at_the_regressors(fm):
    """The identity prior is centred on the start's identity, which stays put as the fit moves
    the identity: with a strong prior the identity ends where the regressor put it, though the
    landmarks are another person's."""
    truth, other = _params(fm, seed=5), _params(fm, seed=6, identity=1.5)
    strong = fit_face(fm, _landmarks(fm, other), truth, FaceConfig(w_identity_start=1e6),
                      scale=truth.scale)
    np.testing.assert_allclose(strong.params.identity, truth.identity, atol=0.02)
    free = fit_face(fm, _landmarks(fm, other), truth, FaceConfig(w_identity_start=0.01),
                    scale=truth.scale)
    assert np.abs(free.params.identity - truth.identity).max() > 0.3


@pytest.mark.parametrize("landmarks, message", [
    (np.zeros((68, 2)), "finite (478, 3) array"),
    (np.full((478, 3), np.nan), "finite (478, 3) array"),
    (np.zeros((478, 3)), "too small to fit a face"),
])
def test_bad_landmarks_raise(fm, landmarks, message):
    with pytest.raises(FitError, match=message.replace("(", r"\(").replace(")", r"\)")):
        fit_face(fm, landmarks)


def test_bad_scale_raises(fm):
    lm = _landmarks(fm, _params(fm))
    with pytest.raises(FitError, match="camera scale must be positive"):
        fit_face(fm, lm, scale=float("nan"))


def test_inter_ocular_distance(fm):
    p = _params(fm, identity=0.0, expression=False)
    lm = _landmarks(fm, p)
    iod = inter_ocular_px(lm)
    assert 0.07 * p.scale < iod < 0.12 * p.scale  # adult outer eye corners: ~9-10 cm


def test_crop_round_trip(fm):
    p = dataclasses.replace(_params(fm), translation=np.array([600.0, 500.0], np.float32))
    lm = _landmarks(fm, p)
    rgb = np.zeros((1000, 1200, 3), np.uint8)  # the face (500 px) well inside
    crop = face_crop(rgb, *crop_window(lm[:, :2]))
    back = crop.to_photo(crop.from_photo(p))
    np.testing.assert_allclose(back.project(np.zeros((1, 3))), p.project(np.zeros((1, 3))),
                               atol=1e-3)
    q = crop.from_photo(p)
    pts = q.project(fm.landmarks(fm.vertices(p.identity[None])[0]))
    assert (pts > 0).all() and (pts < crop.image.shape[0]).all()  # the face is in its crop
    assert crop.inside == 1.0
    assert dataclasses.replace(p, scale=float("inf")).is_finite() is False


def test_own_scale_keeps_the_identity_a_wrong_camera_would_bend(fm):
    """A face the body camera sizes 12% wrong: fitted with its own scale it is the face it
    is; held to the camera's scale the identity bends to the wrong size."""
    truth = _params(fm)
    lm = _landmarks(fm, truth)
    cfg = FaceConfig(w_identity=0.01, w_expression=0.01, iterations=400)
    own = fit_face(fm, lm, None, cfg)
    held = fit_face(fm, lm, None, cfg, scale=truth.scale * 1.12)
    assert abs(own.params.scale / truth.scale - 1.0) < 0.02

    def shape_mm(p):  # head-frame vertex error, each head centred and scaled to its size
        def unit(v):
            v = v - v.mean(axis=0)
            return v / np.linalg.norm(v, axis=1).mean()
        head = lambda q: fm.vertices(q.identity[None], q.expression[None], q.jaw[None],  # noqa: E731
                                     q.eyes[None])[0, :fm.num_head_vertices].astype(np.float64)
        size = np.linalg.norm(head(truth) - head(truth).mean(axis=0), axis=1).mean()
        return 1000 * size * np.linalg.norm(unit(head(p)) - unit(head(truth)), axis=1).mean()

    assert shape_mm(own.params) < 0.7 * shape_mm(held.params)  # 1.4 against 2.6 mm


def test_the_fit_is_the_same_whatever_blas_threads_the_process_has(fm):
    """A Ray or batch worker is given other thread counts than a build on its own; the fit
    runs with FaceConfig.threads BLAS threads, so its result is the same bit for bit."""
    from avatar.system import blas_threads

    lm = _landmarks(fm, _params(fm, seed=3))
    fits = []
    for n in (1, 2):
        with blas_threads(n):
            fits.append(fit_face(fm, lm, None, FaceConfig(iterations=40)))
    a, b = (f.params for f in fits)
    for name in ("identity", "expression", "rotation", "translation"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.scale == b.scale

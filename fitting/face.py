"""Fitting the face model to MediaPipe's 478 face-mesh landmarks.

The fit refines a start (the regressor's parameters, or a closed-form similarity alignment of
the mean head) in two stages: the rigid head pose first, then identity, facial actions, gaze and
pose together. Every term is in units of the face's inter-ocular distance (IOD), so the same
settings serve a 60 px face and a 1,000 px one:

* landmarks: Geman-McClure penalty of the 2D reprojection residuals, each landmark weighted by
  how well defined it is on the head (``1 / max(spread, 1 mm)^2``: the face-oval points, which
  slide over the surface as the head turns, count for little), invalid correspondences dropped;
* depth: MediaPipe's relative landmark depths (same pixel units as u, v), weakly;
* priors: Gaussian on identity (~N(0, 1)) and facial actions, on gaze; the facial actions are
  clipped to Anny's [0, 1] and the gaze to ``max_gaze`` after every step; a non-finite loss
  stops the fit with :class:`~avatar.errors.FitError`.

The camera is :class:`~avatar.face.params.FaceParams`' weak perspective in photo pixels. With a
body camera (``scale``) the face shares it (the face's size is then its identity's), else the
scale is fitted too.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from avatar.config import FaceConfig
from avatar.errors import FitError
from avatar.face.model import EYE_LEFT, EYE_RIGHT, MEDIAPIPE_LANDMARKS, NUM_LANDMARKS, FaceModel
from avatar.geometry.rotations import rotvec_to_matrix
from avatar.face.params import FaceParams
from avatar.fitting.losses import gmof
from avatar.fitting.optim import Adam
from avatar.system import torch_threads

#: Landmarks of the inner face (eyes, nose, mouth, brows: MediaPipe's own inner points) have a
#: spread below this (mm); they anchor the closed-form start.
_INNER_SPREAD_MM = 4.0


@dataclass(frozen=True, eq=False)  # arrays inside: compare by identity
class FaceFit:
    """The fitted face.

    Attributes:
        params: :class:`~avatar.face.params.FaceParams` in photo pixels.
        landmarks_2d: (478, 2) float32 pixels, the fitted head's landmarks projected.
        weights: (478,) float32 each landmark's weight in the fit (0: not used).
        iod_px: inter-ocular distance (outer eye corners) of the detected landmarks, pixels.
        error_iod: mean 2D distance of the fitted to the detected landmarks over the used
            landmarks, as a fraction of ``iod_px``; ``error_iod_inner``: the same over the inner
            face (spread < 4 mm), the face-oval points excluded.
        losses: final value of each term; iterations: steps taken; seconds: wall time.
    """

    params: FaceParams
    landmarks_2d: np.ndarray
    weights: np.ndarray
    iod_px: float
    error_iod: float
    error_iod_inner: float
    losses: dict
    iterations: int
    seconds: float
    start: str = "landmarks"
    extra: dict = field(default_factory=dict)

    def report(self) -> dict:
        return {"start": self.start, "iod_px": round(self.iod_px, 2),
                "landmark_error_iod": round(self.error_iod, 5),
                "landmark_error_iod_inner": round(self.error_iod_inner, 5),
                "iterations": self.iterations, "seconds": round(self.seconds, 4),
                "losses": {k: round(v, 6) for k, v in self.losses.items()},
                "identity_norm": round(float(np.linalg.norm(self.params.identity)), 3),
                "expression_max": round(float(np.max(self.params.expression)), 3),
                **self.extra}


@dataclass(frozen=True, eq=False)
class _LandmarkBasis:
    """The face model restricted to its landmarks (identity and expression are linear)."""

    mean: torch.Tensor  # (L, 3)
    identity: torch.Tensor  # (K, L, 3)
    expression: torch.Tensor  # (Ke, L, 3)
    eye_mean: torch.Tensor  # (2, 3) eye joints
    eye_identity: torch.Tensor  # (K, 2, 3)
    eye_expression: torch.Tensor  # (Ke, 2, 3)
    eye_of: torch.Tensor  # (L,) int64: 0 left eye, 1 right eye, -1 not on an eyeball
    weights: np.ndarray  # (L,) float32, sum = number of used landmarks
    inner: np.ndarray  # (L,) bool


@functools.lru_cache(maxsize=4)
def _basis(model: FaceModel, components: int) -> _LandmarkBasis:
    k = min(int(components), model.num_identity)
    f = model.faces[model.landmark_face]  # (L, 3)
    bary = model.landmark_bary.astype(np.float64)

    def at_landmarks(a):  # (..., P, 3) -> (..., L, 3)
        return (a[..., f, :] * bary[..., None]).sum(axis=-2)

    nv = model.num_vertices
    part = model.face_part[model.landmark_face]
    eye_of = np.where(part == EYE_LEFT, 0, np.where(part == EYE_RIGHT, 1, -1))
    spread = np.asarray(model.landmark_spread_mm, np.float64)
    w = np.where(model.landmark_valid, 1.0 / np.maximum(spread, 1.0) ** 2, 0.0)
    w = w * (w > 0).sum() / max(w.sum(), 1e-12)
    t = lambda a: torch.as_tensor(np.asarray(a, np.float32))  # noqa: E731
    return _LandmarkBasis(
        mean=t(at_landmarks(model.mean[:nv])),
        identity=t(at_landmarks(model.identity_basis[:k, :nv])),
        expression=t(at_landmarks(model.expression_basis[:, :nv])),
        eye_mean=t(model.mean[nv + 1:nv + 3]),
        eye_identity=t(model.identity_basis[:k, nv + 1:nv + 3]),
        eye_expression=t(model.expression_basis[:, nv + 1:nv + 3]),
        eye_of=torch.as_tensor(eye_of, dtype=torch.int64),
        weights=w.astype(np.float32),
        inner=(spread < _INNER_SPREAD_MM) & model.landmark_valid)


def _landmark_points(b: _LandmarkBasis, identity, expression, eyes) -> torch.Tensor:
    """(L, 3) head-frame landmarks of one head (torch, differentiable)."""
    p = b.mean + torch.einsum("k,klc->lc", identity, b.identity) \
        + torch.einsum("e,elc->lc", expression, b.expression)
    joints = b.eye_mean + torch.einsum("k,kjc->jc", identity, b.eye_identity) \
        + torch.einsum("e,ejc->jc", expression, b.eye_expression)
    r = rotvec_to_matrix(eyes)  # (2, 3, 3)
    out = p
    for i in range(2):
        on = (b.eye_of == i)[:, None]
        moved = (p - joints[i]) @ r[i].T + joints[i]
        out = torch.where(on, moved, out)
    return out


def inter_ocular_px(landmarks_2d: np.ndarray) -> float:
    """Distance (pixels) between the outer eye corners of (478, >=2) MediaPipe landmarks."""
    a = np.asarray(landmarks_2d, np.float64)
    return float(np.linalg.norm(a[MEDIAPIPE_LANDMARKS["right_eye_outer"], :2]
                                - a[MEDIAPIPE_LANDMARKS["left_eye_outer"], :2]))


def similarity_start(model: FaceModel, landmarks: np.ndarray, scale: float | None = None,
                     shape: FaceParams | None = None) -> FaceParams:
    """A head aligned to MediaPipe's landmarks in closed form (Umeyama, inner face).

    Args:
        model: the face model.
        landmarks: (478, 3) MediaPipe landmarks: u, v pixels and z (pixels, relative, smaller
            is nearer).
        scale: fix the camera scale (pixels per metre), or None: estimate it.
        shape: the identity, facial actions and gaze to align (e.g. the regressor's), or
            None: the mean head, neutral, with unit grey light.

    Returns:
        :class:`FaceParams` (photo pixels): ``shape``'s (or the mean head's) with the pose and
        camera of the alignment.
    """
    if shape is None:
        b = _basis(model, 1)
        src = b.mean.numpy().astype(np.float64)[b.inner]
    else:
        k = min(len(shape.identity), model.num_identity)
        b = _basis(model, k)
        with torch.no_grad():
            src = _landmark_points(b, torch.as_tensor(np.asarray(shape.identity[:k], np.float32)),
                                   torch.as_tensor(np.asarray(shape.expression, np.float32)),
                                   torch.as_tensor(np.asarray(shape.eyes, np.float32))
                                   ).numpy().astype(np.float64)[b.inner]
    lm = np.asarray(landmarks, np.float64)
    dst = np.stack((lm[:, 0], -lm[:, 1], -lm[:, 2]), axis=1)[b.inner]  # view frame, pixels
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, c = src - ms, dst - md
    u, sv, vt = np.linalg.svd(c.T @ a)
    d = np.sign(np.linalg.det(u @ vt))
    fix = np.diag([1.0, 1.0, d])
    rot = u @ fix @ vt
    s = float(scale) if scale is not None else float((sv * np.diag(fix)).sum() / (a ** 2).sum())
    t = md - s * rot @ ms
    if shape is not None:
        return replace(shape, rotation=rot.astype(np.float32), scale=s,
                       translation=np.array([t[0], -t[1]], np.float32))
    ki = model.num_identity
    return FaceParams(identity=np.zeros(ki, np.float32),
                      expression=np.zeros(model.num_expression, np.float32),
                      jaw=np.zeros(3, np.float32), eyes=np.zeros((2, 3), np.float32),
                      rotation=rot.astype(np.float32), scale=s,
                      translation=np.array([t[0], -t[1]], np.float32),
                      light=_grey_light(), albedo=np.full(3, 0.5, np.float32))


def _grey_light() -> np.ndarray:
    light = np.zeros((9, 3), np.float32)
    light[0] = 1.0 / 0.2820948
    return light


def _rotvec(r: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (3,) rotation vector."""
    import cv2

    return cv2.Rodrigues(np.asarray(r, np.float64))[0][:, 0]


def fit_face(model: FaceModel, landmarks: np.ndarray, start: FaceParams | None = None,
             config: FaceConfig = FaceConfig(), scale: float | None = None) -> FaceFit:
    """Fit the face model to one face's landmarks.

    Args:
        model: the face model.
        landmarks: (478, 3) float MediaPipe face-mesh landmarks of the photo (u, v pixels; z
            pixels relative to the face, smaller is nearer), :attr:`avatar.stages.detect.Face.landmarks`.
        start: parameters to start from (photo pixels; e.g. the regressor's), or None: the
            mean head aligned in closed form (:func:`similarity_start`).
        config: :class:`~avatar.config.FaceConfig`.
        scale: the photo's camera scale (pixels per metre) to share, or None: fitted.

    Returns:
        :class:`FaceFit`.

    Raises:
        FitError: the landmarks are not a (478, 3) finite array of a face at least a few
            pixels wide, or the optimisation produced a non-finite value.
    """
    lm = np.asarray(landmarks, np.float64)
    if lm.shape != (NUM_LANDMARKS, 3) or not np.isfinite(lm).all():
        raise FitError(f"the face landmarks must be a finite ({NUM_LANDMARKS}, 3) array, got "
                       f"shape {lm.shape}: pass avatar.stages.detect.Face.landmarks")
    iod = inter_ocular_px(lm)
    if not iod >= 2.0:
        raise FitError(f"the face's eyes are {iod:.2f} px apart: too small to fit a face")
    if scale is not None and not (np.isfinite(scale) and scale > 0):
        raise FitError(f"the camera scale must be positive and finite, got {scale}")
    with torch_threads(config.threads):
        return _fit(model, lm, start, config, scale, iod)


def _fit(model, lm, start, config, scale, iod) -> FaceFit:
    t0 = time.perf_counter()
    kind = "regressor" if start is not None else "landmarks"
    if start is None:
        start = similarity_start(model, lm, scale)
    else:
        # The regressor's pose can be far off (a profile, an occluded face): when the
        # closed-form alignment of its head fits the landmarks better, start from that pose.
        aligned = similarity_start(model, lm, scale, shape=start)
        if landmark_error_iod(model, aligned, lm)["mean"] < \
                landmark_error_iod(model, start, lm)["mean"]:
            start, kind = aligned, "regressor, pose realigned"
    k = min(config.identity_components, model.num_identity)
    b = _basis(model, k)
    w = torch.as_tensor(b.weights)
    used = w > 0
    obs = torch.as_tensor(lm, dtype=torch.float32)
    centre = obs[used, :2].mean(dim=0)
    target = (obs[:, :2] - centre) / iod  # IOD units about the face centre
    target_z = -(obs[:, 2] - obs[used, 2].mean()) / iod  # view frame: +z towards the viewer

    s0 = float(scale) if scale is not None else float(start.scale)
    r0 = torch.as_tensor(np.asarray(start.rotation, np.float32))
    # Unknowns, all O(1): rotation delta (rad), log-scale delta, translation (IOD), shape.
    d_rot = torch.zeros(3, requires_grad=True)
    d_log_s = torch.zeros(1, requires_grad=True)
    trans = torch.as_tensor((np.asarray(start.translation, np.float64) - centre.numpy()) / iod,
                            dtype=torch.float32).clone().requires_grad_(True)
    ident0 = np.zeros(k, np.float32)
    ident0[:min(k, len(start.identity))] = np.asarray(start.identity, np.float32)[:k]
    identity = torch.as_tensor(ident0).clone().requires_grad_(True)
    # The identity prior is centred on the regressor's estimate when there is one (weighted
    # by w_identity_start), on the mean head otherwise.
    from_regressor = kind.startswith("regressor")
    prior_centre = torch.as_tensor(ident0 if from_regressor else np.zeros(k, np.float32))
    w_id = config.w_identity_start if from_regressor else config.w_identity
    expression = torch.as_tensor(np.clip(np.asarray(start.expression, np.float32), 0, 1)
                                 ).clone().requires_grad_(True)
    eyes = torch.as_tensor(np.asarray(start.eyes, np.float32)).clone().requires_grad_(True)
    sigma2 = config.landmark_sigma ** 2
    rho = config.robust_rho
    n_used = float(used.sum())

    def terms():
        rot = rotvec_to_matrix(d_rot[None])[0] @ r0
        s = s0 * torch.exp(d_log_s[0]) / iod  # IOD units per metre
        q = _landmark_points(b, identity, expression, eyes) @ rot.T * s
        uv = torch.stack((q[:, 0], -q[:, 1]), dim=1) + trans
        res2 = (uv - target).pow(2).sum(dim=1)
        data = (w * gmof(res2, rho)).sum() / n_used / sigma2
        z = q[:, 2] - (w * q[:, 2]).sum() / w.sum()
        depth = (w * gmof((z - target_z) ** 2, rho)).sum() / n_used / sigma2
        return {"landmarks": data, "depth": config.w_depth * depth,
                "identity": w_id * (identity - prior_centre).pow(2).sum() / n_used,
                "expression": config.w_expression * expression.pow(2).sum() / n_used,
                "eyes": config.w_eyes * eyes.pow(2).sum() / n_used}, uv

    stages = [([d_rot, trans] + ([] if scale is not None else [d_log_s]), config.iterations_rigid),
              ([d_rot, trans, identity, expression, eyes]
               + ([] if scale is not None else [d_log_s]), config.iterations)]
    steps = 0
    for params, iterations in stages:
        if iterations <= 0:
            continue
        opt = Adam(params, lr=config.learning_rate)
        for i in range(iterations):
            for group in opt.param_groups:  # linear decay to a tenth: the fit settles
                group["lr"] = config.learning_rate * (1.0 - 0.9 * i / iterations)
            opt.zero_grad()
            parts, _ = terms()
            loss = sum(parts.values())
            if not torch.isfinite(loss):
                raise FitError(f"the face fit diverged (loss {float(loss)} at step {steps}): the "
                               "landmarks may not be a face; try another photo")
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            steps += 1
            with torch.no_grad():
                expression.clamp_(0.0, 1.0)
                eyes.clamp_(-config.max_gaze, config.max_gaze)
                d_log_s.clamp_(-1.0, 1.0)
    with torch.no_grad():
        parts, uv = terms()
    uv_px = uv.numpy().astype(np.float64) * iod + centre.numpy()
    rot = (rotvec_to_matrix(d_rot.detach()[None])[0] @ r0).numpy()
    ident = np.zeros(model.num_identity, np.float32)
    ident[:k] = identity.detach().numpy()
    params = replace(start, identity=ident, expression=expression.detach().numpy().copy(),
                     eyes=eyes.detach().numpy().copy(), rotation=rot.astype(np.float32),
                     scale=float(s0 * np.exp(float(d_log_s.detach()[0]))),
                     translation=(trans.detach().numpy() * iod + centre.numpy()).astype(np.float32))
    if not params.is_finite():
        raise FitError("the face fit produced non-finite parameters: the landmarks may not be a "
                       "face; try another photo")
    err = np.linalg.norm(uv_px - lm[:, :2], axis=1) / iod
    used_np = used.numpy()
    return FaceFit(params=params, landmarks_2d=uv_px.astype(np.float32),
                   weights=b.weights.copy(), iod_px=iod,
                   error_iod=float(err[used_np].mean()),
                   error_iod_inner=float(err[b.inner].mean()),
                   losses={k_: float(v) for k_, v in parts.items()}, iterations=steps,
                   seconds=time.perf_counter() - t0, start=kind)


def landmark_error_iod(model: FaceModel, params: FaceParams, landmarks: np.ndarray) -> dict:
    """2D error of a face's landmarks against detected ones, fractions of the IOD.

    Args:
        params: photo-pixel :class:`FaceParams`; landmarks: (478, >=2) detected, pixels.

    Returns:
        {"mean": over the valid correspondences, "inner": inner face only, "median": ...}.
    """
    b = _basis(model, min(len(params.identity), model.num_identity) or 1)
    k = b.identity.shape[0]
    ident = np.zeros(k, np.float32)
    ident[:min(k, len(params.identity))] = np.asarray(params.identity)[:k]
    with torch.no_grad():
        pts = _landmark_points(b, torch.as_tensor(ident), torch.as_tensor(
            np.asarray(params.expression, np.float32)), torch.as_tensor(
            np.asarray(params.eyes, np.float32))).numpy()
    uv = params.project(pts)
    lm = np.asarray(landmarks, np.float64)
    iod = inter_ocular_px(lm)
    err = np.linalg.norm(uv - lm[:, :2], axis=1) / iod
    used = b.weights > 0
    return {"mean": float(err[used].mean()), "median": float(np.median(err[used])),
            "inner": float(err[b.inner].mean())}


def rotation_vector(params: FaceParams) -> np.ndarray:
    """(3,) rotation vector (radians) of the head frame -> view frame rotation."""
    return _rotvec(params.rotation)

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

from avatar.config import FaceConfig
from avatar.errors import FitError
from avatar.face.model import EYE_LEFT, EYE_RIGHT, MEDIAPIPE_LANDMARKS, NUM_LANDMARKS, FaceModel
from avatar.geometry.rotations import rodrigues_with_derivative
from avatar.face.params import FaceParams
from avatar.fitting.losses import gmof_and_slope
from avatar.fitting.optim import ArrayAdam, clip_grad_norm
from avatar.system import blas_threads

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
class LandmarkBasis:
    """The face model restricted to its landmarks (identity and expression are linear), in
    float64 head-frame metres."""

    mean: np.ndarray  # (L, 3)
    identity: np.ndarray  # (K, L, 3)
    expression: np.ndarray  # (Ke, L, 3)
    eye_mean: np.ndarray  # (2, 3) eye joints
    eye_identity: np.ndarray  # (K, 2, 3)
    eye_expression: np.ndarray  # (Ke, 2, 3)
    eye_rows: tuple  # (left, right): (Le,) int64 landmark rows on each eyeball
    weights: np.ndarray  # (L,) float32, sum = number of used landmarks
    inner: np.ndarray  # (L,) bool

    @functools.cached_property
    def flat_mean(self) -> np.ndarray:
        """(3 (L + 2),) the mean landmarks and then the eye joints, flattened."""
        return np.concatenate((self.mean.ravel(), self.eye_mean.ravel()))

    @functools.cached_property
    def flat_identity(self) -> np.ndarray:
        """(K, 3 (L + 2)) the identity basis of :attr:`flat_mean`."""
        return np.concatenate((self.identity.reshape(len(self.identity), -1),
                               self.eye_identity.reshape(len(self.identity), -1)), axis=1)

    @functools.cached_property
    def flat_expression(self) -> np.ndarray:
        """(Ke, 3 (L + 2)) the expression basis of :attr:`flat_mean`."""
        return np.concatenate((self.expression.reshape(len(self.expression), -1),
                               self.eye_expression.reshape(len(self.expression), -1)), axis=1)


@functools.lru_cache(maxsize=4)
def landmark_basis(model: FaceModel, components: int) -> LandmarkBasis:
    """The face model at its 478 landmarks with its first ``components`` identity
    coefficients (cached per model and count), each landmark's weight in the fit and the
    inner face's mask: what the landmark fit and its closed-form start read."""
    k = min(int(components), model.num_identity)
    f = model.faces[model.landmark_face]  # (L, 3)
    bary = model.landmark_bary.astype(np.float64)

    def at_landmarks(a):  # (..., P, 3) -> (..., L, 3)
        return (np.asarray(a, np.float64)[..., f, :] * bary[..., None]).sum(axis=-2)

    nv = model.num_vertices
    part = model.face_part[model.landmark_face]
    spread = np.asarray(model.landmark_spread_mm, np.float64)
    w = np.where(model.landmark_valid, 1.0 / np.maximum(spread, 1.0) ** 2, 0.0)
    w = w * (w > 0).sum() / max(w.sum(), 1e-12)
    f64 = lambda a: np.ascontiguousarray(a, np.float64)  # noqa: E731
    return LandmarkBasis(
        mean=at_landmarks(model.mean[:nv]),
        identity=at_landmarks(model.identity_basis[:k, :nv]),
        expression=at_landmarks(model.expression_basis[:, :nv]),
        eye_mean=f64(model.mean[nv + 1:nv + 3]),
        eye_identity=f64(model.identity_basis[:k, nv + 1:nv + 3]),
        eye_expression=f64(model.expression_basis[:, nv + 1:nv + 3]),
        eye_rows=(np.flatnonzero(part == EYE_LEFT), np.flatnonzero(part == EYE_RIGHT)),
        weights=w.astype(np.float32),
        inner=(spread < _INNER_SPREAD_MM) & model.landmark_valid)


def _landmark_points(b: LandmarkBasis, identity, expression, eyes) -> np.ndarray:
    """(L, 3) float64 head-frame landmarks of one head: identity (K,), expression (Ke,),
    eyes (2, 3) gaze rotation vectors."""
    return _landmark_geometry(b, identity, expression, eyes)[0]


def _landmark_geometry(b: LandmarkBasis, identity, expression, eyes):
    """The landmarks (L, 3) and what their gradient needs: the unrotated points p (L, 3), the
    eye joints (2, 3), each eye's rotation (2, 3, 3) and its derivatives (2, 3, 3, 3)."""
    flat = (b.flat_mean + np.asarray(identity, np.float64) @ b.flat_identity
            + np.asarray(expression, np.float64) @ b.flat_expression).reshape(-1, 3)
    p, joints = flat[:-2], flat[-2:]
    rot, d_rot = rodrigues_with_derivative(np.asarray(eyes, np.float64))
    out = p.copy()
    for i, rows in enumerate(b.eye_rows):
        out[rows] = (p[rows] - joints[i]) @ rot[i].T + joints[i]
    return out, p, joints, rot, d_rot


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
        b = landmark_basis(model, 1)
        src = b.mean[b.inner]
    else:
        k = min(len(shape.identity), model.num_identity)
        b = landmark_basis(model, k)
        src = _landmark_points(b, np.asarray(shape.identity[:k], np.float32),
                               np.asarray(shape.expression, np.float32),
                               np.asarray(shape.eyes, np.float32))[b.inner]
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
    with blas_threads(config.threads):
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
    b = landmark_basis(model, k)
    used = b.weights > 0
    centre = lm[used, :2].mean(axis=0)
    s0 = float(scale) if scale is not None else float(start.scale)
    ident0 = np.zeros(k)
    ident0[:min(k, len(start.identity))] = np.asarray(start.identity, np.float64)[:k]
    # The identity prior is centred on the regressor's estimate when there is one (weighted
    # by w_identity_start), on the mean head otherwise.
    from_regressor = kind.startswith("regressor")
    objective = LandmarkObjective(
        b, config, target=(lm[:, :2] - centre) / iod,  # IOD units about the face centre
        target_z=-(lm[:, 2] - lm[used, 2].mean()) / iod,  # view frame: +z towards the viewer
        r0=np.asarray(start.rotation, np.float64), s_iod=s0 / iod,
        prior_centre=ident0.copy() if from_regressor else np.zeros(k),
        w_identity=config.w_identity_start if from_regressor else config.w_identity)
    # Unknowns, all O(1): rotation delta (rad), log-scale delta, translation (IOD), shape.
    x = {"rotation": np.zeros(3), "log_scale": np.zeros(1),
         "translation": (np.asarray(start.translation, np.float64) - centre) / iod,
         "identity": ident0.copy(),
         "expression": np.clip(np.asarray(start.expression, np.float64), 0, 1),
         "eyes": np.asarray(start.eyes, np.float64).copy()}
    pose = ["rotation", "translation"] + ([] if scale is not None else ["log_scale"])
    stages = [(pose, config.iterations_rigid),
              (pose + ["identity", "expression", "eyes"], config.iterations)]
    steps = 0
    for names, iterations in stages:
        if iterations <= 0:
            continue
        opt = ArrayAdam({n: x[n] for n in names}, lr=config.learning_rate)
        for i in range(iterations):
            opt.lr = config.learning_rate * (1.0 - 0.9 * i / iterations)  # settles to a tenth
            parts, _, grad = objective(x, gradient=True)
            loss = sum(parts.values())
            if not np.isfinite(loss):
                raise FitError(f"the face fit diverged (loss {float(loss)} at step {steps}): the "
                               "landmarks may not be a face; try another photo")
            opt.step(clip_grad_norm({n: grad[n] for n in names}, 1.0))
            steps += 1
            np.clip(x["expression"], 0.0, 1.0, out=x["expression"])
            np.clip(x["eyes"], -config.max_gaze, config.max_gaze, out=x["eyes"])
            np.clip(x["log_scale"], -1.0, 1.0, out=x["log_scale"])
    parts, uv, _ = objective(x, gradient=False)
    uv_px = uv * iod + centre
    rot = rodrigues_with_derivative(x["rotation"][None])[0][0] @ objective.r0
    ident = np.zeros(model.num_identity, np.float32)
    ident[:k] = x["identity"]
    params = replace(start, identity=ident, expression=x["expression"].astype(np.float32),
                     eyes=x["eyes"].astype(np.float32), rotation=rot.astype(np.float32),
                     scale=float(s0 * np.exp(x["log_scale"][0])),
                     translation=(x["translation"] * iod + centre).astype(np.float32))
    if not params.is_finite():
        raise FitError("the face fit produced non-finite parameters: the landmarks may not be a "
                       "face; try another photo")
    err = np.linalg.norm(uv_px - lm[:, :2], axis=1) / iod
    return FaceFit(params=params, landmarks_2d=uv_px.astype(np.float32),
                   weights=b.weights.copy(), iod_px=iod,
                   error_iod=float(err[used].mean()),
                   error_iod_inner=float(err[b.inner].mean()),
                   losses={k_: float(v) for k_, v in parts.items()}, iterations=steps,
                   seconds=time.perf_counter() - t0, start=kind)


class LandmarkObjective:
    """The landmark fit's terms and their analytic gradient (float64 numpy).

    The unknowns ``x`` (a dict of arrays): ``rotation`` (3,) rotation vector of the head's
    turn before ``r0``, ``log_scale`` (1,), ``translation`` (2,) IOD units, ``identity``
    (K,), ``expression`` (Ke,), ``eyes`` (2, 3). Landmarks in IOD units about the face centre;
    every term divided by the number of used landmarks (the landmark terms also by
    ``landmark_sigma^2``). The tests hold the value and gradient to torch's autograd of the
    same terms.
    """

    def __init__(self, b: LandmarkBasis, config: FaceConfig, target, target_z, r0, s_iod,
                 prior_centre, w_identity) -> None:
        self.b, self.target, self.target_z = b, target, target_z
        self.r0, self.s_iod = r0, s_iod
        self.prior_centre, self.w_identity = prior_centre, w_identity
        w = b.weights.astype(np.float64)
        n_used = float((w > 0).sum())
        self.alpha = w / n_used / config.landmark_sigma ** 2  # (L,)
        self.w_share = w / w.sum()
        self.n_used, self.rho = n_used, config.robust_rho
        self.w_depth = config.w_depth
        self.w_expression, self.w_eyes = config.w_expression, config.w_eyes

    def __call__(self, x: dict, gradient: bool = True):
        """Returns ({term: value}, uv (L, 2) the projected landmarks, {unknown: gradient} or
        None)."""
        b = self.b
        turn, d_turn = rodrigues_with_derivative(x["rotation"][None])
        rot = turn[0] @ self.r0
        s = self.s_iod * np.exp(x["log_scale"][0])  # IOD units per metre
        pts, p, joints, eye_rot, d_eye_rot = _landmark_geometry(b, x["identity"],
                                                                x["expression"], x["eyes"])
        q = (pts @ rot.T) * s
        uv = np.stack((q[:, 0], -q[:, 1]), axis=1) + x["translation"]
        diff = uv - self.target
        pen, d_pen = gmof_and_slope((diff * diff).sum(axis=1), self.rho)
        z = q[:, 2] - (self.w_share * q[:, 2]).sum()
        dz = z - self.target_z
        pen_z, d_pen_z = gmof_and_slope(dz * dz, self.rho)
        id_off = x["identity"] - self.prior_centre
        parts = {"landmarks": float((self.alpha * pen).sum()),
                 "depth": float(self.w_depth * (self.alpha * pen_z).sum()),
                 "identity": float(self.w_identity * (id_off ** 2).sum() / self.n_used),
                 "expression": float(self.w_expression * (x["expression"] ** 2).sum()
                                     / self.n_used),
                 "eyes": float(self.w_eyes * (x["eyes"] ** 2).sum() / self.n_used)}
        if not gradient:
            return parts, uv, None
        d_uv = (2.0 * self.alpha * d_pen)[:, None] * diff  # (L, 2)
        gamma = 2.0 * self.w_depth * self.alpha * d_pen_z * dz
        d_q = np.stack((d_uv[:, 0], -d_uv[:, 1], gamma - self.w_share * gamma.sum()), axis=1)
        d_pts = s * d_q @ rot  # q = s * pts @ rot.T
        d_turn_matrix = s * (d_q.T @ pts) @ self.r0.T
        d_flat = np.concatenate((d_pts.ravel(), np.zeros(6)))  # d p, then d joints
        d_p, d_joints = d_flat[:-6].reshape(-1, 3), d_flat[-6:].reshape(2, 3)
        d_eyes = np.zeros((2, 3))
        for i, rows in enumerate(b.eye_rows):  # pts = (p - joint) @ R.T + joint on each eye
            g = d_pts[rows]
            d_p[rows] = g @ eye_rot[i]
            d_joints[i] = (g - g @ eye_rot[i]).sum(axis=0)
            d_eyes[i] = np.einsum("ab,iab->i", g.T @ (p[rows] - joints[i]), d_eye_rot[i])
        n = self.n_used
        grad = {
            "rotation": np.einsum("ab,iab->i", d_turn_matrix, d_turn[0]),
            "log_scale": np.array([(d_q * q).sum()]),
            "translation": d_uv.sum(axis=0),
            "identity": b.flat_identity @ d_flat + 2.0 * self.w_identity * id_off / n,
            "expression": b.flat_expression @ d_flat
            + 2.0 * self.w_expression * x["expression"] / n,
            "eyes": d_eyes + 2.0 * self.w_eyes * x["eyes"] / n}
        return parts, uv, grad


def landmark_error_iod(model: FaceModel, params: FaceParams, landmarks: np.ndarray) -> dict:
    """2D error of a face's landmarks against detected ones, fractions of the IOD.

    Args:
        params: photo-pixel :class:`FaceParams`; landmarks: (478, >=2) detected, pixels.

    Returns:
        {"mean": over the valid correspondences, "inner": inner face only, "median": ...}.
    """
    b = landmark_basis(model, min(len(params.identity), model.num_identity) or 1)
    k = b.identity.shape[0]
    ident = np.zeros(k, np.float32)
    ident[:min(k, len(params.identity))] = np.asarray(params.identity)[:k]
    pts = _landmark_points(b, ident, np.asarray(params.expression, np.float32),
                           np.asarray(params.eyes, np.float32))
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

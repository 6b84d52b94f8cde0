"""Fit Anny's shape, pose and an orthographic camera to 2D keypoints and a silhouette.

The fit works in the world frame (metres, +Y up, facing +Z) and the image frame (pixels) of
:mod:`avatar.geometry.frames`. Parameters are bounded by construction (phenotypes through a sigmoid,
joint rotations through a per-bone ``limit * tanh``), gradients are clipped, and any
non-finite value stops the fit with a :class:`~avatar.errors.FitError`: a broken mesh is never
returned.

Truncation and occlusion: a keypoint outside the photo or below the visibility threshold
constrains nothing; vertices projecting outside the photo are not pulled by the silhouette.

Arithmetic: numpy float64 on the body model's arrays (:mod:`avatar.body.arrays`), every term's
gradient analytic (:class:`FitObjective`; tests hold it to central differences) and Adam as
``torch.optim.Adam``'s (:class:`~avatar.fitting.optim.ArrayAdam`), so a fit imports no torch.
It is the algorithm the fit ran in torch (float32, autograd) until 2026-12-24: the two agree
to float32 rounding over the first steps and then part as Adam amplifies the rounding
(``benchmarks/fit/README.md``).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from avatar.body.arrays import MEDIAPIPE_FOR_KEYPOINT, PHENOTYPES, RestState, as_arrays
from avatar.config import FitConfig
from avatar.errors import FitError
from avatar.geometry.camera import Camera
from avatar.geometry.frames import ANNY_TO_WORLD, project_orthographic
from avatar.geometry.rotations import rodrigues_with_derivative
from avatar.fitting.losses import gmof_and_slope
from avatar.fitting.optim import ArrayAdam, clip_grad_norm
from avatar.system import blas_threads
from avatar.geometry.mesh import vertex_normals

log = logging.getLogger(__name__)

#: Bones whose rotation is fitted, with the bound (radians) on each rotation-vector component
#: and the weight of the pose prior on them.
FITTED_BONES: dict[str, tuple[float, float]] = {
    "spine04": (0.5, 4.0), "spine02": (0.5, 4.0), "neck01": (0.6, 2.0), "head": (0.8, 1.0),
    "clavicle.L": (0.3, 4.0), "clavicle.R": (0.3, 4.0),
    "upperarm01.L": (2.2, 0.5), "upperarm01.R": (2.2, 0.5),
    "lowerarm01.L": (2.5, 0.5), "lowerarm01.R": (2.5, 0.5),
    "upperleg01.L": (1.8, 1.0), "upperleg01.R": (1.8, 1.0),
    "lowerleg01.L": (2.4, 0.5), "lowerleg01.R": (2.4, 0.5),
    "foot.L": (0.7, 2.0), "foot.R": (0.7, 2.0),
}
#: Knees are hinges about the anny +X axis (flexion positive).
HINGES = ("lowerleg01.L", "lowerleg01.R")
#: Limbs (pairs of body keypoints) whose 3D direction the world-landmark term compares with
#: MediaPipe's ``pose_world_landmarks``; the last four (the torso) also set the start's yaw.
WORLD_LIMBS = (("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"),
               ("right_shoulder", "right_elbow"), ("right_elbow", "right_wrist"),
               ("left_hip", "left_knee"), ("left_knee", "left_ankle"),
               ("right_hip", "right_knee"), ("right_knee", "right_ankle"),
               ("left_ankle", "left_big_toe"), ("right_ankle", "right_big_toe"),
               ("right_shoulder", "left_shoulder"), ("right_hip", "left_hip"),
               ("left_hip", "left_shoulder"), ("right_hip", "right_shoulder"))
#: The fitted bones whose rotations set each limb's direction (the spine: the torso's sides).
#: Where the world term directs a limb, their pitch prior is ``depth_prior_factor_world``; the
#: clavicles, neck and head keep ``depth_prior_factor``.
WORLD_LIMB_BONES = (("upperarm01.L",), ("lowerarm01.L",), ("upperarm01.R",), ("lowerarm01.R",),
                    ("upperleg01.L",), ("lowerleg01.L",), ("upperleg01.R",), ("lowerleg01.R",),
                    ("foot.L",), ("foot.R",), (), (), ("spine02", "spine04"),
                    ("spine02", "spine04"))
#: MediaPipe's hand landmarks (pose model indices: the pinky's and the index finger's
#: knuckles) and the bone of the body model whose head stands in for each; the bone heads
#: nearest to where MediaPipe puts them on synthetic renders (benchmarks/fit)
HAND_KEYPOINTS = {17: "finger5-1.L", 18: "finger5-1.R", 19: "finger2-1.L", 20: "finger2-1.R"}
#: The keypoints that show where each limb bone points (the clavicle: its shoulder): a bone
#: none of whose keypoints is detected is held to :data:`RELAXED_POSE` by
#: ``FitConfig.unseen_limb_prior`` times its pose prior.
LIMB_KEYPOINTS = {"clavicle.L": ("left_shoulder",), "clavicle.R": ("right_shoulder",),
                  "upperarm01.L": ("left_elbow",), "upperarm01.R": ("right_elbow",),
                  "lowerarm01.L": ("left_wrist",), "lowerarm01.R": ("right_wrist",),
                  "upperleg01.L": ("left_knee",), "upperleg01.R": ("right_knee",),
                  "lowerleg01.L": ("left_ankle",), "lowerleg01.R": ("right_ankle",),
                  "foot.L": ("left_big_toe", "left_heel"), "foot.R": ("right_big_toe",
                                                                      "right_heel")}
#: The pose an unseen limb bone is held to (rotation vectors, anny axes; other bones: zero):
#: the upper arms hanging at the sides, down from Anny's rest A-pose (the middle of
#: ``avatar.synth.people``'s standing arms and ``avatar.synth.heads``' arms).
RELAXED_POSE = {"upperarm01.L": (0.0, 0.45, 0.0), "upperarm01.R": (0.0, -0.45, 0.0)}
#: Per-keypoint weight of the reprojection term (face and feet points are less reliable).
KEYPOINT_WEIGHT = {"nose": 0.5, "left_eye": 0.3, "right_eye": 0.3, "left_ear": 0.3,
                   "right_ear": 0.3, "left_hip": 0.7, "right_hip": 0.7, "left_big_toe": 0.4,
                   "right_big_toe": 0.4, "left_heel": 0.4, "right_heel": 0.4}


@dataclass(frozen=True)
class BodyFit:
    """The fitted body.

    Attributes:
        vertices: (V, 3) float32 metres, world frame (posed).
        faces: (F, 3) int64.
        bone_transforms: (J, 4, 4) float64 bone-local -> world, posed.
        keypoints_3d: (K, 3) float32 world metres of the model keypoints.
        keypoints_2d: (K, 2) float32 pixels, their projection.
        target_2d: (K, 2) float32 pixels, the detected keypoints (NaN where not detected).
        target_weight: (K,) float32, the weight each detected keypoint had (0: none).
        phenotypes: name -> value in [0, 1].
        pose: bone name -> rotation vector (3,) radians in anny axes, for the fitted bones
            (and "root").
        camera: the fitted :class:`Camera`.
        facing: "front", "back", "left" or "right" (profile, looking towards that side of the
            photo): the initial orientation chosen from the keypoints.
        offsets: (V,) float32 metres, the displacement of each vertex along its normal that
            dresses the body in the silhouette's clothes and hair (0 where unconstrained).
        body_vertices: (V, 3) float32 metres, world: the naked fitted body (``vertices``
            without the offsets).
        losses: final values of each loss term.
        cues: what the fit read from the photo ("keypoints", "silhouette", "world_landmarks",
            "hands", "face_orientation"); a cue that is missing is left out, never an error.
        iterations: iterations run per stage (and ``rest_expansions``: how often the full
            stage expanded the rest body anew, ``FitConfig.shape_linear_tolerance``).
        seconds: wall time of the fit.
        held: the limb bones the photo showed nothing of, held to :data:`RELAXED_POSE`
            (``FitConfig.unseen_limb_prior``; empty when it is 0).
    """

    vertices: np.ndarray
    faces: np.ndarray
    bone_transforms: np.ndarray
    keypoints_3d: np.ndarray
    keypoints_2d: np.ndarray
    target_2d: np.ndarray
    target_weight: np.ndarray
    phenotypes: dict
    pose: dict
    camera: Camera
    facing: str
    losses: dict = field(default_factory=dict)
    iterations: dict = field(default_factory=dict)
    offsets: np.ndarray | None = None
    body_vertices: np.ndarray | None = None
    seconds: float = 0.0
    stage_seconds: dict = field(default_factory=dict)
    cues: tuple = ()
    held: tuple = ()

    def keypoint_error(self) -> dict:
        """Reprojection error over the detected keypoints: pixels and fraction of body height."""
        seen = self.target_weight > 0
        if not seen.any():
            return {"count": 0, "median_px": None, "mean_px": None, "mean_fraction": None}
        err = np.linalg.norm(self.keypoints_2d[seen] - self.target_2d[seen], axis=1)
        height = float(np.ptp(self.keypoints_2d[:, 1])) or 1.0
        return {"count": int(seen.sum()), "median_px": float(np.median(err)),
                "mean_px": float(err.mean()), "mean_fraction": float(err.mean() / height)}


def _facing(target: np.ndarray, weight: np.ndarray, labels) -> str:
    """Which way the person faces, from the detected keypoints (the fit's starting yaw).

    A person facing the camera has the left shoulder on the right of the photo; in profile the
    shoulders are close together compared with the torso, and the nose points the way the
    person looks ("right": towards the right of the photo).
    """
    idx = {n: labels.index(n) for n in ("left_shoulder", "right_shoulder", "left_hip",
                                         "right_hip", "nose")}
    seen = {n: weight[i] > 0 for n, i in idx.items()}
    if not (seen["left_shoulder"] and seen["right_shoulder"]):
        return "front"
    ls, rs = target[idx["left_shoulder"]], target[idx["right_shoulder"]]
    hips = [target[idx[n]] for n in ("left_hip", "right_hip") if seen[n]]
    if hips and seen["nose"]:
        torso = float(np.linalg.norm((ls + rs) / 2 - np.mean(hips, axis=0)))
        if np.linalg.norm(ls - rs) < 0.35 * torso:
            return "right" if target[idx["nose"], 0] > (ls[0] + rs[0]) / 2 else "left"
    return "back" if ls[0] < rs[0] else "front"


class Silhouette:
    """Silhouette terms at a reduced resolution.

    ``outside``: squared distance to the mask of the projected vertices that fall off it.
    ``cover``: squared distance from sampled points of the mask's outline to the nearest
    projected vertex (the outline must be reached), or its Geman-McClure penalty of scale
    ``cover_rho`` (None: squared): an outline far from the body (a mask that bleeds into the
    background beside a portrait's neck) then pulls no harder than one ``cover_rho`` away.
    Distances are fractions of the photo size.
    """

    def __init__(self, mask: np.ndarray, size: int, samples: int, rng: np.random.Generator,
                 cover_rho: float | None = None):
        import cv2

        h, w = mask.shape
        self.factor = size / max(h, w)
        sh, sw = max(1, round(h * self.factor)), max(1, round(w * self.factor))
        small = cv2.resize(mask.astype(np.uint8), (sw, sh), interpolation=cv2.INTER_AREA) > 0
        self.empty = not small.any()
        outside = cv2.distanceTransform((~small).astype(np.uint8), cv2.DIST_L2, 3)
        if self.empty:  # no silhouette: it constrains nothing
            outside = np.zeros_like(outside)
        #: (sh, sw) float64 distance (small pixels) from each pixel to the mask
        self.outside = outside.astype(np.float64)  # cv2's float32 map, exactly
        self.size = (sh, sw)
        # Coverage samples: the mask's outline, except where the photo's border cuts it.
        outline = small & (cv2.erode(small.astype(np.uint8), np.ones((3, 3), np.uint8)) == 0)
        outline[[0, -1], :] = False
        outline[:, [0, -1]] = False
        rows, cols = np.nonzero(outline)
        pick = rng.choice(len(rows), size=min(samples, len(rows)), replace=False) if len(rows) else []
        #: (P, 2) float64 photo pixels of the outline samples
        self.pixels = (np.stack((cols[pick] + 0.5, rows[pick] + 0.5), axis=1).astype(np.float32)
                       / self.factor).astype(np.float32).astype(np.float64)
        self.scale_px = max(h, w)
        self.cover_rho = None if cover_rho is None else float(cover_rho)

    def terms(self, uv: np.ndarray) -> tuple[float, float, np.ndarray]:
        """The two terms and their gradient, in numpy float64.

        ``uv``: (N, 2) projected vertex pixels. Returns (outside, cover, (N, 2) gradient of
        ``outside + cover`` with respect to ``uv``): the same bilinear read of the distance map
        as ``grid_sample`` (border padding, ``align_corners=False``: no gradient where a point
        is clamped to the border) and the same nearest-vertex choice for the outline samples.
        """
        from scipy.spatial import cKDTree

        uv = np.asarray(uv, np.float64)
        sh, sw = self.size
        dist_map = self.outside
        small = uv * self.factor
        inside = ((small[:, 0] >= 0) & (small[:, 0] <= sw) & (small[:, 1] >= 0)
                  & (small[:, 1] <= sh)).astype(np.float64)
        ix, iy = small[:, 0] - 0.5, small[:, 1] - 0.5  # grid_sample's source pixel
        free_x = (ix >= 0) & (ix <= sw - 1)
        free_y = (iy >= 0) & (iy <= sh - 1)
        ix, iy = np.clip(ix, 0, sw - 1), np.clip(iy, 0, sh - 1)
        x0, y0 = np.floor(ix).astype(np.int64), np.floor(iy).astype(np.int64)
        tx, ty = ix - x0, iy - y0
        x1, y1 = np.minimum(x0 + 1, sw - 1), np.minimum(y0 + 1, sh - 1)  # weight 0 when clamped
        v00, v01 = dist_map[y0, x0], dist_map[y0, x1]
        v10, v11 = dist_map[y1, x0], dist_map[y1, x1]
        top, bottom = v00 + tx * (v01 - v00), v10 + tx * (v11 - v10)
        dist = top + ty * (bottom - top)
        d_ix = ((v01 - v00) * (1 - ty) + (v11 - v10) * ty) * free_x
        d_iy = (bottom - top) * free_y
        unit = self.factor * self.scale_px
        norm = inside.sum() + 1.0
        outside = float((inside * (dist / unit) ** 2).sum() / norm)
        g_dist = 2.0 * inside * dist / unit ** 2 / norm
        grad = np.stack((g_dist * d_ix, g_dist * d_iy), axis=1) * self.factor
        if len(self.pixels) == 0:
            return outside, 0.0, grad
        # an unbalanced tree without compacted nodes: built in half the time, the same nearest
        nearest = cKDTree(uv, balanced_tree=False, compact_nodes=False).query(self.pixels)[1]
        diff = self.pixels - uv[nearest]
        pull = -2.0 * diff / (self.scale_px ** 2 * len(nearest))
        if self.cover_rho is None:
            cover = float((diff * diff).sum(axis=1).mean() / self.scale_px ** 2)
        else:
            value, slope = gmof_and_slope((diff * diff).sum(axis=1) / self.scale_px ** 2,
                                          self.cover_rho)
            cover = float(value.mean())
            pull *= slope[:, None]
        for axis in (0, 1):  # summed per vertex (np.add.at's sum, several times faster)
            grad[:, axis] += np.bincount(nearest, weights=pull[:, axis], minlength=len(uv))
        return outside, cover, grad


def fit_body(model, keypoints: np.ndarray, visibility: np.ndarray, mask: np.ndarray,
             config: FitConfig = FitConfig(), limb_directions: np.ndarray | None = None,
             face_landmarks: np.ndarray | None = None,
             phenotypes: np.ndarray | None = None) -> BodyFit:
    """Fit the body model to one detected person.

    Args:
        model: the body model: :class:`~avatar.body.arrays.BodyArrays` (a build's, numpy), or
            a loaded :class:`~avatar.body.model.BodyModel` (its arrays are taken once).
        keypoints: (33, 2) MediaPipe pose landmarks, pixels.
        visibility: (33,) in [0, 1]; values below ``config``'s threshold are ignored.
        mask: (H, W) bool person silhouette.
        config: :class:`~avatar.config.FitConfig`.
        limb_directions: (14, 3) unit directions of :data:`WORLD_LIMBS` in world axes, from
            MediaPipe's world landmarks (:func:`avatar.body.lift.limb_directions`), or None.
            They set the start's yaw and each limb's direction in depth (the world term).
        face_landmarks: (478, 3) face-mesh landmarks in pixels, or None: they set the head's
            orientation (the face-orientation term).
        phenotypes: (6,) values in [0, 1] (:data:`~avatar.body.arrays.PHENOTYPES` order), e.g.
            the shape network's estimate (:func:`avatar.body.shape.estimate_phenotypes`): the
            fit starts from them and its shape prior pulls towards them
            (``config.w_shape_estimate``); non-finite entries take 0.5. None: the population's
            middle (0.5 each, ``config.w_shape_prior``).

    Returns:
        :class:`BodyFit`.

    Raises:
        FitError: too few keypoints to place the body, or the optimisation produced a
            non-finite value.
    """
    with blas_threads(config.threads):
        return _fit_body(model, keypoints, visibility, mask, config, limb_directions,
                         face_landmarks, phenotypes)


def world_limbs(labels, limb_directions, visibility, config: FitConfig):
    """The world term's data: body keypoint index pairs (L, 2), the unit limb directions
    (L, 3), and per-limb weights (L,) (the lower visibility of the two ends; 0 where a
    direction is unusable), or None when no limb is usable."""
    if limb_directions is None:
        return None
    pairs, dirs, weights = [], [], []
    for (a, b), d in zip(WORLD_LIMBS, np.asarray(limb_directions, np.float64)):
        ia, ib = MEDIAPIPE_FOR_KEYPOINT[a], MEDIAPIPE_FOR_KEYPOINT[b]
        n = float(np.linalg.norm(d))
        ok = bool(np.isfinite(d).all()) and n > 0.5
        vis = float(min(visibility[ia], visibility[ib]))
        pairs.append((labels.index(a), labels.index(b)))
        dirs.append(d / n if ok else np.zeros(3))
        weights.append(vis if ok and vis >= config.world_min_visibility else 0.0)
    if sum(weights) == 0:
        return None
    return (np.array(pairs, np.int64), np.array(dirs, np.float64),
            np.array(weights, np.float64))


def pitch_prior_factors(world, config: FitConfig) -> np.ndarray:
    """(len(FITTED_BONES),) the pose prior's multiplier on each fitted bone's pitch (rotation
    about anny X, which swings a limb in depth).

    The world term says where a limb points in depth: the bones of a limb it directs (a
    :data:`WORLD_LIMBS` entry of weight > 0, ``world`` from :func:`world_limbs`) take
    ``config.depth_prior_factor_world``; the others (no usable world direction; always the
    clavicles, neck and head) keep ``config.depth_prior_factor``. Hinges (the knees): 1.
    """
    directed = set() if world is None else \
        {b for bones, w in zip(WORLD_LIMB_BONES, np.asarray(world[2]).tolist()) if w > 0
         for b in bones}
    return np.array([1.0 if n in HINGES else config.depth_prior_factor_world if n in directed
                     else config.depth_prior_factor for n in FITTED_BONES])


def _world_yaw(world) -> float | None:
    """The yaw (radians about the vertical, 0 facing the camera, +pi/2 facing the photo's
    right) of the torso in MediaPipe's world landmarks: the facing direction is
    (left - right) x up, from the shoulders and the hips; None when they are unusable."""
    if world is None:
        return None
    _, dirs, weights = (np.asarray(x, np.float64) for x in world)
    across = np.zeros(3)
    for k in (len(WORLD_LIMBS) - 4, len(WORLD_LIMBS) - 3):  # right->left shoulders, hips
        across += weights[k] * dirs[k]
    if float(np.linalg.norm(across[[0, 2]])) < 0.3:
        return None
    facing = np.cross(across, np.array([0.0, 1.0, 0.0]))
    return float(math.atan2(facing[0], facing[2]))


def world_lean(world) -> float:
    """The torso's lean in the world landmarks: sin squared of the angle between the vertical
    and the mean of its sides' directions (hip to shoulder, each weighted); 0 without them."""
    if world is None:
        return 0.0
    _, dirs, weights = (np.asarray(x, np.float64) for x in world)
    sides = range(len(WORLD_LIMBS) - 2, len(WORLD_LIMBS))  # left and right hip -> shoulder
    total = sum(float(weights[k]) for k in sides)
    if total <= 0:
        return 0.0
    mean = sum(weights[k] * dirs[k] for k in sides) / total
    n = float(np.linalg.norm(mean))
    if n < 0.5:
        return 0.0
    return float((mean[0] ** 2 + mean[2] ** 2) / n ** 2)  # world x and z: the horizontal


def face_rotation(face_landmarks: np.ndarray | None) -> np.ndarray | None:
    """(3, 3) the head frame -> world rotation that aligns the face model's mean face to the
    face mesh's 478 landmarks (closed form, :func:`avatar.fitting.face.similarity_start`), or
    None without landmarks (or with non-finite ones)."""
    if face_landmarks is None or not np.isfinite(face_landmarks).all():
        return None
    from avatar.face.model import MODEL_PATH, load_face_model
    from avatar.fitting.face import similarity_start

    if not MODEL_PATH.is_file():
        return None
    return np.asarray(similarity_start(load_face_model(), face_landmarks).rotation, np.float64)


def _fit_body(model, keypoints: np.ndarray, visibility: np.ndarray, mask: np.ndarray,
              config: FitConfig, limb_directions=None, face_landmarks=None,
              phenotypes=None) -> BodyFit:
    """The fit itself: numpy float64, analytic gradients (:class:`FitObjective`)."""
    start = time.perf_counter()
    h, w = mask.shape
    rng = np.random.default_rng(config.seed)
    arrays = as_arrays(model)
    labels = arrays.keypoint_labels
    target = np.full((len(labels), 2), np.nan, np.float32)
    weight = np.zeros(len(labels), np.float32)
    for k, name in enumerate(labels):
        idx = MEDIAPIPE_FOR_KEYPOINT.get(name)
        if idx is not None and visibility[idx] >= 0.5:
            target[k] = keypoints[idx]
            weight[k] = KEYPOINT_WEIGHT.get(name, 1.0)
    if (weight > 0).sum() < 3:
        raise FitError(f"only {(weight > 0).sum()} body keypoints are visible; at least 3 are "
                       "needed to place the body: use a photo showing the head and shoulders")
    seen = np.flatnonzero(weight > 0)
    hand_target = np.zeros((len(HAND_KEYPOINTS), 2), np.float32)
    hand_weight = np.zeros(len(HAND_KEYPOINTS), np.float32)
    for k, idx in enumerate(HAND_KEYPOINTS):
        if config.w_hands > 0 and visibility[idx] >= 0.5 and np.isfinite(keypoints[idx]).all():
            hand_target[k], hand_weight[k] = keypoints[idx], config.w_hands
    size_px = float(max(np.ptp(target[seen, 1]), np.ptp(target[seen, 0]), 1.0))
    if mask.any():
        rows = np.flatnonzero(mask.any(axis=1))
        size_px = max(size_px, float(rows[-1] - rows[0]))

    facing = _facing(target, weight, labels)
    yaw = {"front": 0.0, "back": math.pi, "right": math.pi / 2, "left": -math.pi / 2}[facing]
    world = world_limbs(labels, limb_directions, visibility, config) if config.w_world > 0 \
        else None
    cues = ["keypoints", "silhouette"] + (["world_landmarks"] if world is not None else [])
    if hand_weight.any():
        cues.append("hands")
    world_yaw = _world_yaw(world)
    if world_yaw is not None:
        yaw = world_yaw
    head_rot = face_rotation(face_landmarks) if config.w_face_head > 0 else None
    if head_rot is not None:
        cues.append("face_orientation")

    centre = np.full(len(PHENOTYPES), 0.5)
    if phenotypes is not None:
        given = np.asarray(phenotypes, np.float64).reshape(-1)
        if given.shape != centre.shape:
            raise ValueError(f"phenotypes has {given.size} values; one per phenotype "
                             f"({', '.join(PHENOTYPES)}) was expected")
        centre = np.where(np.isfinite(given), np.clip(given, 0.02, 0.98), 0.5)
        cues.append("phenotypes")

    silhouette = Silhouette(mask, config.silhouette_size, config.silhouette_samples, rng,
                            config.silhouette_cover_rho)
    vsub = np.sort(rng.choice(arrays.num_vertices, size=min(config.vertex_samples,
                                                           arrays.num_vertices), replace=False))
    objective = FitObjective(
        arrays, arrays.sampled(vsub), config, silhouette, target, weight, hand_target,
        hand_weight, size_px, max(h, w), world, head_rot, centre,
        config.w_shape_prior if phenotypes is None else config.w_shape_estimate)
    params = {"camera": np.zeros(3), "root": np.array([0.0, 0.0, yaw]),
              # Zero (Anny's rest pose) but the unseen limbs, which start where they are held.
              "joints": objective.limits * np.arctanh(objective.prior_target / objective.limits),
              "phenotypes": np.log(centre / (1.0 - centre))}

    # Camera initialisation: least squares of the rest body's keypoints onto the detections.
    kp0 = objective.turned(*objective.root_rotation(params))[0]
    a = np.zeros((2 * len(seen), 3))
    a[0::2, 0], a[0::2, 1] = kp0[seen, 0], 1.0
    a[1::2, 0], a[1::2, 2] = -kp0[seen, 1], 1.0
    b = target[seen].reshape(-1)
    sol, *_ = np.linalg.lstsq(a * np.repeat(weight[seen], 2)[:, None], b * np.repeat(weight[seen], 2),
                              rcond=None)
    scale0 = float(sol[0])
    if not np.isfinite(scale0) or scale0 <= 1e-3:
        scale0 = size_px / 1.7  # keypoints degenerate (e.g. all on one point): use the body size
        sol[1:] = target[seen].mean(axis=0)
    params["camera"][:] = [math.log(scale0), sol[1] / max(h, w), sol[2] / max(h, w)]

    stages = (("camera", ("camera", "root"), config.iterations_camera, False),
              ("full", ("camera", "root", "joints", "phenotypes"), config.iterations_full, True))
    stage_seconds, losses = {}, {}
    for stage, names, iterations, full in stages:
        t_stage = time.perf_counter()
        pose_names = [n for n in names if n != "phenotypes"]
        optimisers = [ArrayAdam({n: params[n] for n in pose_names}, lr=config.learning_rate)]
        if "phenotypes" in names:
            optimisers.append(ArrayAdam({"phenotypes": params["phenotypes"]},
                                        lr=config.learning_rate * config.shape_lr_factor))
        for it in range(iterations):
            # The limb directions choose each limb's side in depth early; their weight then
            # falls to config.world_final (x its start) so that the last steps fit the 2D
            # keypoints, which are more precise, within that choice.
            frac = it / max(iterations - 1, 1) if full else 0.0
            terms, grads = objective(params, full, 1.0 - (1.0 - config.world_final) * frac)
            loss = sum(terms.values())
            if not np.isfinite(loss):
                raise FitError(f"the body fit diverged in stage {stage!r} at iteration {it} "
                               f"(terms: {terms}); this is a bug or a degenerate detection: "
                               "please report the photo")
            grads = clip_grad_norm({n: grads[n] for n in names}, config.grad_clip)
            for optimiser in optimisers:
                optimiser.step({n: grads[n] for n in optimiser.params})
        losses = dict(terms) if iterations else losses
        stage_seconds[stage] = time.perf_counter() - t_stage

    full_body = arrays.sampled(None)
    phen = _sigmoid(params["phenotypes"])
    rest = full_body.rest(phen[None])
    out, _ = full_body.posed(RestState(*(x[0] for x in rest.fields())),
                             objective.deltas(params, objective.root_rotation(params)[0])[0])
    s, cx, cy = objective.camera(params["camera"])
    vertices = out.vertices
    kp3 = out.keypoints
    cam = Camera(s, cx, cy, w, h)
    naked = vertices.astype(np.float32)
    offsets = np.zeros(len(vertices), np.float32)
    if config.iterations_offsets > 0:
        t_stage = time.perf_counter()
        offsets = fit_offsets(vertices, arrays.faces, cam, silhouette, config)
        stage_seconds["offsets"] = time.perf_counter() - t_stage
        normals = vertex_normals(vertices, arrays.faces)
        vertices = vertices + offsets[:, None] * normals
    if not (np.isfinite(vertices).all() and np.isfinite([s, cx, cy]).all()):
        raise FitError("the body fit produced non-finite vertices; refusing to write a broken mesh")
    rv = objective.rotations(params["joints"])
    pose = {"root": params["root"].tolist()}
    pose.update({name: rv[i].tolist() for i, name in enumerate(FITTED_BONES)})
    return BodyFit(
        vertices=vertices.astype(np.float32), faces=arrays.faces,
        bone_transforms=out.bone_transforms.astype(np.float64),
        keypoints_3d=kp3.astype(np.float32), keypoints_2d=cam.project(kp3).astype(np.float32),
        target_2d=target, target_weight=weight,
        phenotypes={n: float(v) for n, v in zip(PHENOTYPES, phen)},
        pose=pose, camera=cam, facing=facing, losses=losses, cues=tuple(cues),
        held=tuple(n for n, h in zip(FITTED_BONES, objective.unseen) if h),
        iterations={"camera": config.iterations_camera, "full": config.iterations_full,
                    "offsets": config.iterations_offsets,
                    "rest_expansions": objective.expansions},
        offsets=offsets, body_vertices=naked,
        seconds=time.perf_counter() - start, stage_seconds=stage_seconds)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


class FitObjective:
    """The body fit's loss terms and their gradients with respect to the parameters.

    Parameters (a dict of float64 arrays): ``camera`` (3,) log scale and the image centre as
    shares of the photo's larger side; ``root`` (3,) the root's rotation vector (anny axes);
    ``joints`` (len(FITTED_BONES), 3) unbounded, mapped to rotation vectors by
    ``limit * tanh(raw / limit)``; ``phenotypes`` (6,) logits.

    The camera stage (``full=False``) moves only the camera and the root, over the rest body's
    keypoints at the start's shape; the full stage poses the sampled body from the rest
    state's first-order expansion in the phenotypes, made again whenever they have moved
    ``config.shape_linear_tolerance`` from where it was made (every step when it is 0).
    """

    def __init__(self, arrays, sampled, config: FitConfig, silhouette: Silhouette,
                 target, weight, hand_target, hand_weight, size_px: float, side_px: int,
                 world, head_rot, centre: np.ndarray, shape_weight: float):
        self.arrays, self.sampled, self.config, self.silhouette = arrays, sampled, config, silhouette
        self.target = np.nan_to_num(np.asarray(target, np.float64))
        self.weight = np.asarray(weight, np.float64)
        self.hand_target = np.asarray(hand_target, np.float64)
        self.hand_weight = np.asarray(hand_weight, np.float64)
        self.hand_bones = [arrays.bone(b) for b in HAND_KEYPOINTS.values()]
        self.size_px, self.side_px = size_px, side_px
        self.world, self.head_rot = world, head_rot
        self.head_bone = arrays.bone("head")
        self.centre, self.shape_weight = centre, shape_weight
        self.bones = [arrays.bone(name) for name in FITTED_BONES]
        self.limits = np.array([FITTED_BONES[n][0] for n in FITTED_BONES])[:, None]
        labels = arrays.keypoint_labels
        #: (len(FITTED_BONES),) the limb bones none of whose keypoints is detected, held to
        #: RELAXED_POSE by ``config.unseen_limb_prior`` times their prior (0: not held)
        self.unseen = np.array([config.unseen_limb_prior > 0 and n in LIMB_KEYPOINTS and not any(
            self.weight[labels.index(k)] > 0 for k in LIMB_KEYPOINTS[n]) for n in FITTED_BONES])
        self.prior_w = np.array([FITTED_BONES[n][1] for n in FITTED_BONES]) * np.where(
            self.unseen, config.unseen_limb_prior, 1.0)
        self.prior_target = np.array([RELAXED_POSE.get(n, (0.0, 0.0, 0.0)) if held else
                                      (0.0, 0.0, 0.0) for n, held in zip(FITTED_BONES,
                                                                        self.unseen)])
        self.hinge = np.array([n in HINGES for n in FITTED_BONES])
        self.axis_w = np.ones((len(FITTED_BONES), 3))
        self.axis_w[:, 0] = pitch_prior_factors(world, config)
        self.lean_free = config.upright_world_lean * world_lean(world)
        self.linear = None
        self.expansions = 0
        # The camera stage's body: anny's reference pose (identity deltas) at the start's
        # shape, turned by the root.
        still_rest = sampled.rest(centre[None])
        still, _ = sampled.posed(RestState(*(x[0] for x in still_rest.fields())),
                                 np.broadcast_to(np.eye(3), (arrays.num_bones, 3, 3)).copy())
        self.still_kp = still.keypoints
        self.pivot = still.bone_transforms[0, :3, 3]

    def camera(self, raw: np.ndarray) -> tuple[float, float, float]:
        """(scale px per metre, cx, cy) of the camera parameters."""
        return float(math.exp(raw[0])), float(raw[1] * self.side_px), float(raw[2] * self.side_px)

    def rotations(self, raw: np.ndarray) -> np.ndarray:
        """(len(FITTED_BONES), 3) the fitted bones' rotation vectors of their parameters."""
        return self.limits * np.tanh(raw / self.limits)

    @staticmethod
    def root_rotation(params: dict) -> tuple[np.ndarray, np.ndarray]:
        """The root's rotation (3, 3, anny axes) and its derivative (3, 3, 3) per
        rotation-vector component."""
        r, d = rodrigues_with_derivative(np.asarray(params["root"])[None])
        return r[0], d[0]

    def deltas(self, params: dict, root_rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pose's per-bone rotations (J, 3, 3), the root's being ``root_rotation``
        (:meth:`root_rotation`), and the fitted bones' derivatives (len(FITTED_BONES), 3, 3, 3)
        per rotation-vector component."""
        r_joints, d_joints = rodrigues_with_derivative(self.rotations(params["joints"]))
        deltas = np.broadcast_to(np.eye(3), (self.arrays.num_bones, 3, 3)).copy()
        deltas[0] = root_rotation
        deltas[self.bones] = r_joints
        return deltas, d_joints

    def turned(self, root_rotation: np.ndarray, root_derivative: np.ndarray):
        """The camera stage's keypoints (K, 3) at the root's rotation (:meth:`root_rotation`)
        and the function that takes their gradient (K, 3) to the root's rotation vector's (3,)."""
        a2w = ANNY_TO_WORLD
        r = a2w @ root_rotation @ a2w.T
        rel = self.still_kp - self.pivot
        kp = rel @ r.T + self.pivot

        def backward(g_kp: np.ndarray) -> np.ndarray:
            g_r = g_kp.T @ rel  # d kp / d r: kp_i = r rel_i
            g_anny = a2w.T @ g_r @ a2w
            return np.einsum("ab,iab->i", g_anny, root_derivative)
        return kp, backward

    def __call__(self, params: dict, full: bool, world_scale: float = 1.0):
        """(terms {name: float}, gradients {parameter: array}) at ``params``."""
        config = self.config
        grads = {n: np.zeros_like(v) for n, v in params.items()}
        s, cx, cy = self.camera(params["camera"])
        g_cam = np.zeros(3)  # d / d (s, cx, cy)
        r_root, d_root = self.root_rotation(params)
        if full:
            phen = _sigmoid(params["phenotypes"])
            tol = config.shape_linear_tolerance
            if self.linear is None or tol <= 0 or \
                    float(np.abs(phen - self.linear.origin).max()) > tol:
                self.linear = self.sampled.linearised(phen)
                self.expansions += 1
            deltas, d_joints = self.deltas(params, r_root)
            out, saved = self.sampled.posed(self.linear(phen), deltas)
            kp = out.keypoints
            g_vertices = np.zeros_like(out.vertices)
            g_bones = np.zeros_like(out.bone_transforms)
            g_rest_bones = None
        else:
            kp, turned_backward = self.turned(r_root, d_root)
        g_kp = np.zeros_like(kp)

        def pixels(points):
            return project_orthographic(points, s, cx, cy)

        def pixel_backward(points, g_pix, g_points):
            """Accumulate a gradient on pixels into the points' and the camera's."""
            g_points[:, 0] += s * g_pix[:, 0]
            g_points[:, 1] -= s * g_pix[:, 1]
            g_cam[0] += float((g_pix[:, 0] * points[:, 0] - g_pix[:, 1] * points[:, 1]).sum())
            g_cam[1] += float(g_pix[:, 0].sum())
            g_cam[2] += float(g_pix[:, 1].sum())

        def reprojection(points, target, weight, g_points):
            # robust squared distance in the image, a share of the body's size; every point
            # set is normalised by the body keypoints' total weight
            diff = (pixels(points) - target) / self.size_px
            res = (diff * diff).sum(axis=1)
            value, slope = gmof_and_slope(res, 0.05)
            coef = config.w_keypoints / self.weight.sum() * 100.0
            g_pix = (coef * weight * slope)[:, None] * 2.0 * diff / self.size_px
            pixel_backward(points, g_pix, g_points)
            return coef * float((weight * value).sum())

        terms = {"keypoints": reprojection(kp, self.target, self.weight, g_kp)}
        if full and self.hand_weight.any():
            g_heads = np.zeros((len(self.hand_bones), 3))
            terms["hands"] = reprojection(out.bone_transforms[self.hand_bones, :3, 3],
                                          self.hand_target, self.hand_weight, g_heads)
            g_bones[self.hand_bones, :3, 3] += g_heads
        if full:
            v = out.vertices
            outside, cover, g_uv = self.silhouette.terms(pixels(v))
            w_sil = config.w_silhouette * 100.0
            terms["silhouette"] = w_sil * (outside + cover)
            pixel_backward(v, w_sil * g_uv, g_vertices)
            rv = self.rotations(params["joints"])
            prior = config.w_pose_prior * self.prior_w[:, None] * self.axis_w
            # Rotations about anny X (pitch) move points in depth in a frontal photo, where the
            # keypoints barely see them: the prior holds them harder.
            off = rv - self.prior_target
            terms["pose_prior"] = float((prior * off * off).sum())
            g_rv = 2.0 * prior * off
            hw = 10.0 * config.w_pose_prior
            bent = np.maximum(-rv[self.hinge, 0], 0.0)
            terms["hinge"] = hw * float((rv[self.hinge, 1:] ** 2).sum() + (bent ** 2).sum())
            g_rv[self.hinge, 1:] += 2.0 * hw * rv[self.hinge, 1:]
            g_rv[self.hinge, 0] -= 2.0 * hw * bent
            dp = phen - self.centre
            terms["shape_prior"] = self.shape_weight * float((dp * dp).sum())
            g_phen = 2.0 * self.shape_weight * dp
        if self.world is not None:
            pairs, dirs, lw = self.world
            if not full:  # the limbs are not fitted yet: the torso sets the orientation
                lw = lw * np.array([0.0] * (len(WORLD_LIMBS) - 4) + [1.0] * 4)
            d = kp[pairs[:, 1]] - kp[pairs[:, 0]]
            norm = np.linalg.norm(d, axis=1)
            n = np.maximum(norm, 1e-6)
            unit = d / n[:, None]
            # The image-plane part of a limb's direction is the 2D keypoints' to set: only its
            # depth (the unit direction's z) is compared (config.world_depth_only).
            if config.world_depth_only:
                res = (unit[:, 2] - dirs[:, 2]) ** 2
                g_unit = np.zeros_like(unit)
                g_unit[:, 2] = 2.0 * (unit[:, 2] - dirs[:, 2])
            else:
                res = ((unit - dirs) ** 2).sum(axis=1)
                g_unit = 2.0 * (unit - dirs)
            value, slope = gmof_and_slope(res, config.world_rho)
            coef = world_scale * config.w_world * 100.0 / max(float(lw.sum()), 1e-6)
            terms["world_landmarks"] = coef * float((lw * value).sum())
            g_unit *= (coef * lw * slope)[:, None]
            # d unit / d d = (I - unit unit^T) / n where the norm is not clamped
            g_d = (g_unit - unit * (g_unit * unit).sum(axis=1, keepdims=True)) / n[:, None]
            g_d[norm < 1e-6] = g_unit[norm < 1e-6] / 1e-6
            np.add.at(g_kp, pairs[:, 1], g_d)
            np.add.at(g_kp, pairs[:, 0], -g_d)
        if self.head_rot is not None and full:
            posed = out.bone_transforms[self.head_bone, :3, :3]
            rest = out.rest_bone_transforms[self.head_bone, :3, :3]
            diff = posed @ rest.T - self.head_rot
            value, slope = gmof_and_slope(float((diff * diff).sum()), 0.5)
            terms["face_orientation"] = config.w_face_head * value * 100.0
            g = config.w_face_head * 100.0 * slope * 2.0 * diff
            g_bones[self.head_bone, :3, :3] += g @ rest
            g_rest_bones = np.zeros_like(out.rest_bone_transforms)
            g_rest_bones[self.head_bone, :3, :3] = g.T @ posed
        # Orthographic keypoints barely constrain a forward/backward tilt: prefer upright.
        up = r_root[:, 2]  # the body's up axis, anny frame
        tilt = up[0] ** 2 + up[1] ** 2 - self.lean_free
        terms["upright"] = config.w_upright * max(float(tilt), 0.0)
        if tilt > 0:
            g_up = np.zeros((3, 3))
            g_up[0, 2], g_up[1, 2] = 2.0 * up[0], 2.0 * up[1]
            grads["root"] += config.w_upright * np.einsum("ab,iab->i", g_up, d_root)

        grads["camera"] = g_cam * np.array([s, self.side_px, self.side_px])
        if full:
            g_deltas, g_rest = self.sampled.posed_backward(saved, g_vertices, g_kp, g_bones,
                                                           g_rest_bones)
            grads["root"] += np.einsum("ab,iab->i", g_deltas[0], d_root)
            g_rv += np.einsum("jab,jiab->ji", g_deltas[self.bones], d_joints)
            th = np.tanh(params["joints"] / self.limits)
            grads["joints"] = g_rv * (1.0 - th * th)
            g_phen += self.linear.backward(g_rest)
            grads["phenotypes"] = g_phen * phen * (1.0 - phen)
        else:
            grads["root"] += turned_backward(g_kp)
        return {k: float(v) for k, v in terms.items()}, grads


def uniform_laplacian(faces: np.ndarray, n: int):
    """The uniform graph Laplacian ``I - D^-1 A`` of the mesh edges: (n, n) scipy CSR
    (:func:`avatar.geometry.mesh.neighbour_average` is ``D^-1 A``)."""
    import scipy.sparse

    from avatar.geometry.mesh import neighbour_average

    return (scipy.sparse.eye(n) - neighbour_average(faces, n)).tocsr()


def _offsets_of(raw: np.ndarray, config: FitConfig) -> tuple[np.ndarray, np.ndarray]:
    """(offsets (V,) metres, sigmoid(raw) (V,)): ``raw`` mapped into
    [-``config.max_inset``, ``config.max_offset``]."""
    lo, hi = -config.max_inset, config.max_offset
    sig = _sigmoid(raw)
    return lo + (hi - lo) * sig, sig


def offsets_objective(raw: np.ndarray, base: np.ndarray, normals: np.ndarray, rim: np.ndarray,
                      camera: Camera, silhouette: Silhouette, lap, config: FitConfig):
    """The offset fit's loss and its gradient with respect to ``raw``.

    Args:
        raw: (V,) float64 unbounded parameters; the offsets are
            ``lo + (hi - lo) * sigmoid(raw)`` with ``lo = -config.max_inset``,
            ``hi = config.max_offset`` (metres along the outward normals).
        base, normals: (V, 3) the posed body and its unit vertex normals (world).
        rim: (R,) int the vertices that can move the outline (normal near the image plane).
        camera: the fitted orthographic camera. silhouette: the fit's silhouette terms.
        lap: (V, V) sparse uniform Laplacian (:func:`uniform_laplacian`).
        config: the weights.

    Returns:
        (loss float, gradient (V,) float64, offsets (V,) metres).
    """
    off, sig = _offsets_of(raw, config)
    n = len(off)
    v = base[rim] + off[rim, None] * normals[rim]
    uv = np.stack((camera.scale * v[:, 0] + camera.cx, -camera.scale * v[:, 1] + camera.cy), 1)
    outside, cover, g_uv = silhouette.terms(uv)
    lo_off = lap @ off
    smooth = float((lo_off * lo_off).mean()) / 0.002 ** 2
    size = float(((off / 0.01) ** 2).mean())
    w_sil = config.w_offset_silhouette * 100.0
    loss = w_sil * (outside + cover) + config.w_offset_smooth * smooth + config.w_offset_size * size
    g_off = (2.0 * config.w_offset_smooth / (n * 0.002 ** 2)) * (lap.T @ lo_off)
    g_off += (2.0 * config.w_offset_size / (n * 0.01 ** 2)) * off
    g_off[rim] += w_sil * camera.scale * (g_uv[:, 0] * normals[rim, 0]
                                          - g_uv[:, 1] * normals[rim, 1])
    return loss, g_off * (config.max_offset + config.max_inset) * sig * (1.0 - sig), off


def fit_offsets(vertices: np.ndarray, faces: np.ndarray, camera: Camera,
                silhouette: Silhouette, config: FitConfig) -> np.ndarray:
    """Displace the posed body along its normals to fill the silhouette (clothes, hair).

    Only vertices on the silhouette's outline move the outline, so offsets elsewhere are set by
    the smoothness term (a sleeve grows all around). Offsets are bounded to
    [-``max_inset``, ``max_offset``] metres. The objective (:func:`offsets_objective`) and its
    analytic gradient are numpy float64; Adam (:class:`~avatar.fitting.optim.ArrayAdam`, lr
    0.1) with the gradient's norm clipped, as the other fits.

    Args:
        vertices: (V, 3) posed body, world metres. faces: (F, 3).
        camera: the fitted camera. silhouette: the silhouette terms of the fit.
        config: iterations, bounds and weights.

    Returns:
        (V,) float32 offsets in metres along the outward vertex normals.

    Raises:
        FitError: the objective became non-finite.
    """

    base = np.asarray(vertices, np.float32).astype(np.float64)
    normals = np.asarray(vertex_normals(vertices, faces), np.float32).astype(np.float64)
    lap = uniform_laplacian(np.asarray(faces), len(base))
    raw = np.full(len(base), math.log(config.max_inset / config.max_offset))  # offset 0
    optimiser = ArrayAdam({"raw": raw}, lr=0.1)
    # Only vertices whose normal is near the image plane can move the outline.
    rim = np.flatnonzero(np.abs(normals[:, 2]) < 0.5)
    for it in range(config.iterations_offsets):
        loss, grad, _ = offsets_objective(raw, base, normals, rim, camera, silhouette, lap,
                                          config)
        if not np.isfinite(loss):
            raise FitError(f"the offset fit diverged at iteration {it}; refusing to write a "
                           "broken mesh: please report the photo")
        optimiser.step(clip_grad_norm({"raw": grad}, config.grad_clip * 10))
    return _offsets_of(raw, config)[0].astype(np.float32)

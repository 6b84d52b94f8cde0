"""Fit Anny's shape, pose and an orthographic camera to 2D keypoints and a silhouette.

The fit works in the world frame (metres, +Y up, facing +Z) and the image frame (pixels) of
:mod:`avatar.geometry.frames`. Parameters are bounded by construction (phenotypes through a sigmoid,
joint rotations through a per-bone ``limit * tanh``), gradients are clipped, and any
non-finite value stops the fit with a :class:`~avatar.errors.FitError`: a broken mesh is never
returned.

Truncation and occlusion: a keypoint outside the photo or below the visibility threshold
constrains nothing; vertices projecting outside the photo are not pulled by the silhouette.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from avatar.body.model import MEDIAPIPE_FOR_KEYPOINT, PHENOTYPES, BodyModel
from avatar.config import FitConfig
from avatar.errors import FitError
from avatar.geometry.camera import Camera
from avatar.geometry.frames import ANNY_TO_WORLD
from avatar.geometry.rotations import rotvec_to_matrix
from avatar.fitting.losses import gmof
from avatar.fitting.optim import Adam
from avatar.system import torch_threads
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
    projected vertex (the outline must be reached). Distances are fractions of the photo size.
    """

    def __init__(self, mask: np.ndarray, size: int, samples: int, rng: np.random.Generator):
        import cv2

        h, w = mask.shape
        self.factor = size / max(h, w)
        sh, sw = max(1, round(h * self.factor)), max(1, round(w * self.factor))
        small = cv2.resize(mask.astype(np.uint8), (sw, sh), interpolation=cv2.INTER_AREA) > 0
        self.empty = not small.any()
        outside = cv2.distanceTransform((~small).astype(np.uint8), cv2.DIST_L2, 3)
        if self.empty:  # no silhouette: it constrains nothing
            outside = np.zeros_like(outside)
        self.outside = torch.from_numpy(outside.astype(np.float32))[None, None]
        self.size = (sh, sw)
        # Coverage samples: the mask's outline, except where the photo's border cuts it.
        outline = small & (cv2.erode(small.astype(np.uint8), np.ones((3, 3), np.uint8)) == 0)
        outline[[0, -1], :] = False
        outline[:, [0, -1]] = False
        rows, cols = np.nonzero(outline)
        pick = rng.choice(len(rows), size=min(samples, len(rows)), replace=False) if len(rows) else []
        self.pixels = torch.from_numpy(
            np.stack((cols[pick] + 0.5, rows[pick] + 0.5), axis=1).astype(np.float32) / self.factor)
        self.scale_px = max(h, w)
        self._outside_np = outside.astype(np.float32).astype(np.float64)
        self._pixels_np = self.pixels.numpy().astype(np.float64)

    def terms(self, uv: np.ndarray) -> tuple[float, float, np.ndarray]:
        """:meth:`__call__`'s two terms and their gradient, in numpy float64.

        ``uv``: (N, 2) projected vertex pixels. Returns (outside, cover, (N, 2) gradient of
        ``outside + cover`` with respect to ``uv``): the same bilinear read of the distance map
        as ``grid_sample`` (border padding, ``align_corners=False``: no gradient where a point
        is clamped to the border) and the same nearest-vertex choice for the outline samples.
        """
        from scipy.spatial import cKDTree

        uv = np.asarray(uv, np.float64)
        sh, sw = self.size
        dist_map = self._outside_np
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
        if len(self._pixels_np) == 0:
            return outside, 0.0, grad
        nearest = cKDTree(uv).query(self._pixels_np)[1]
        diff = self._pixels_np - uv[nearest]
        cover = float((diff * diff).sum(axis=1).mean() / self.scale_px ** 2)
        np.add.at(grad, nearest, -2.0 * diff / (self.scale_px ** 2 * len(nearest)))
        return outside, cover, grad

    def __call__(self, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """uv: (N, 2) projected vertex pixels -> (outside term, coverage term), normalised."""
        sh, sw = self.size
        small = uv * self.factor
        inside_frame = ((small[:, 0] >= 0) & (small[:, 0] <= sw) & (small[:, 1] >= 0)
                        & (small[:, 1] <= sh)).float()
        grid = torch.stack((small[:, 0] / sw * 2 - 1, small[:, 1] / sh * 2 - 1), dim=1)
        dist = F.grid_sample(self.outside, grid[None, None], mode="bilinear",
                             padding_mode="border", align_corners=False)[0, 0, 0]
        outside = (inside_frame * (dist / (self.factor * self.scale_px)) ** 2).sum() / (
            inside_frame.sum() + 1.0)
        if len(self.pixels) == 0:
            return outside, torch.zeros(())
        from scipy.spatial import cKDTree

        # Nearest projected vertex of each outline sample (a choice, not differentiated).
        nearest = cKDTree(uv.detach().numpy()).query(self.pixels.numpy())[1]
        d2 = (self.pixels - uv[torch.from_numpy(nearest)]).pow(2).sum(dim=1) / self.scale_px ** 2
        return outside, d2.mean()


def fit_body(model: BodyModel, keypoints: np.ndarray, visibility: np.ndarray, mask: np.ndarray,
             config: FitConfig = FitConfig(), limb_directions: np.ndarray | None = None,
             face_landmarks: np.ndarray | None = None,
             phenotypes: np.ndarray | None = None) -> BodyFit:
    """Fit the body model to one detected person.

    Args:
        model: the loaded :class:`~avatar.body.model.BodyModel`.
        keypoints: (33, 2) MediaPipe pose landmarks, pixels.
        visibility: (33,) in [0, 1]; values below ``config``'s threshold are ignored.
        mask: (H, W) bool person silhouette.
        config: :class:`~avatar.config.FitConfig`.
        limb_directions: (14, 3) unit directions of :data:`WORLD_LIMBS` in world axes, from
            MediaPipe's world landmarks (:func:`avatar.body.lift.limb_directions`), or None.
            They set the start's yaw and each limb's direction in depth (the world term).
        face_landmarks: (478, 3) face-mesh landmarks in pixels, or None: they set the head's
            orientation (the face-orientation term).
        phenotypes: (6,) values in [0, 1] (:data:`~avatar.body.model.PHENOTYPES` order), e.g.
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
    with torch_threads(config.threads):
        return _fit_body(model, keypoints, visibility, mask, config, limb_directions,
                         face_landmarks, phenotypes)


def _world_limbs(labels, limb_directions, visibility, config: FitConfig):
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
    return (torch.tensor(pairs), torch.tensor(np.array(dirs), dtype=torch.float32),
            torch.tensor(weights, dtype=torch.float32))


def pitch_prior_factors(world, config: FitConfig) -> np.ndarray:
    """(len(FITTED_BONES),) the pose prior's multiplier on each fitted bone's pitch (rotation
    about anny X, which swings a limb in depth).

    The world term says where a limb points in depth: the bones of a limb it directs (a
    :data:`WORLD_LIMBS` entry of weight > 0, ``world`` from :func:`_world_limbs`) take
    ``config.depth_prior_factor_world``; the others (no usable world direction; always the
    clavicles, neck and head) keep ``config.depth_prior_factor``. Hinges (the knees): 1.
    """
    directed = set() if world is None else \
        {b for bones, w in zip(WORLD_LIMB_BONES, world[2].tolist()) if w > 0 for b in bones}
    return np.array([1.0 if n in HINGES else config.depth_prior_factor_world if n in directed
                     else config.depth_prior_factor for n in FITTED_BONES])


def _world_yaw(world) -> float | None:
    """The yaw (radians about the vertical, 0 facing the camera, +pi/2 facing the photo's
    right) of the torso in MediaPipe's world landmarks: the facing direction is
    (left - right) x up, from the shoulders and the hips; None when they are unusable."""
    if world is None:
        return None
    pairs, dirs, weights = world
    across = torch.zeros(3)
    for k in (len(WORLD_LIMBS) - 4, len(WORLD_LIMBS) - 3):  # right->left shoulders, hips
        across += weights[k] * dirs[k]
    if float(across[[0, 2]].norm()) < 0.3:
        return None
    facing = torch.linalg.cross(across, torch.tensor([0.0, 1.0, 0.0]))
    return float(torch.atan2(facing[0], facing[2]))


def world_lean(world) -> float:
    """The torso's lean in the world landmarks: sin squared of the angle between the vertical
    and the mean of its sides' directions (hip to shoulder, each weighted); 0 without them."""
    if world is None:
        return 0.0
    _, dirs, weights = world
    sides = range(len(WORLD_LIMBS) - 2, len(WORLD_LIMBS))  # left and right hip -> shoulder
    total = sum(float(weights[k]) for k in sides)
    if total <= 0:
        return 0.0
    mean = sum(weights[k] * dirs[k] for k in sides) / total
    n = float(mean.norm())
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


def _fit_body(model: BodyModel, keypoints: np.ndarray, visibility: np.ndarray, mask: np.ndarray,
              config: FitConfig, limb_directions=None, face_landmarks=None,
              phenotypes=None) -> BodyFit:
    """The fit itself, run under :func:`torch_threads`."""
    start = time.perf_counter()
    h, w = mask.shape
    rng = np.random.default_rng(config.seed)
    torch.manual_seed(config.seed)
    labels = model.keypoint_labels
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
    hand_bones = [model.bone(b) for b in HAND_KEYPOINTS.values()]
    hand_target = np.zeros((len(HAND_KEYPOINTS), 2), np.float32)
    hand_weight = np.zeros(len(HAND_KEYPOINTS), np.float32)
    for k, idx in enumerate(HAND_KEYPOINTS):
        if config.w_hands > 0 and visibility[idx] >= 0.5 and np.isfinite(keypoints[idx]).all():
            hand_target[k], hand_weight[k] = keypoints[idx], config.w_hands
    t_hand_target, t_hand_weight = torch.from_numpy(hand_target), torch.from_numpy(hand_weight)
    size_px = float(max(np.ptp(target[seen, 1]), np.ptp(target[seen, 0]), 1.0))
    if mask.any():
        rows = np.flatnonzero(mask.any(axis=1))
        size_px = max(size_px, float(rows[-1] - rows[0]))
    t_target = torch.from_numpy(np.nan_to_num(target))
    t_weight = torch.from_numpy(weight)

    facing = _facing(target, weight, labels)
    yaw = {"front": 0.0, "back": math.pi, "right": math.pi / 2, "left": -math.pi / 2}[facing]
    world = _world_limbs(labels, limb_directions, visibility, config) if config.w_world > 0 \
        else None
    cues = ["keypoints", "silhouette"] + (["world_landmarks"] if world is not None else [])
    if hand_weight.any():
        cues.append("hands")
    world_yaw = _world_yaw(world)
    lean_free = config.upright_world_lean * world_lean(world)
    if world_yaw is not None:
        yaw = world_yaw
    head_rot = face_rotation(face_landmarks) if config.w_face_head > 0 else None
    if head_rot is not None:
        cues.append("face_orientation")
        head_rot = torch.from_numpy(head_rot.astype(np.float32))
        head_bone = model.bone("head")

    bones = [model.bone(name) for name in FITTED_BONES]
    limits = torch.tensor([FITTED_BONES[n][0] for n in FITTED_BONES])[:, None]
    prior_w = torch.tensor([FITTED_BONES[n][1] for n in FITTED_BONES])
    hinge = torch.tensor([n in HINGES for n in FITTED_BONES])
    axis_w = torch.ones(len(FITTED_BONES), 3)
    axis_w[:, 0] = torch.from_numpy(pitch_prior_factors(world, config)).float()

    centre = np.full(len(PHENOTYPES), 0.5)
    if phenotypes is not None:
        given = np.asarray(phenotypes, np.float64).reshape(-1)
        if given.shape != centre.shape:
            raise ValueError(f"phenotypes has {given.size} values; one per phenotype "
                             f"({', '.join(PHENOTYPES)}) was expected")
        centre = np.where(np.isfinite(given), np.clip(given, 0.02, 0.98), 0.5)
        cues.append("phenotypes")
    shape_centre = torch.tensor(centre[None], dtype=torch.float32)
    shape_weight = config.w_shape_prior if phenotypes is None else config.w_shape_estimate
    phen_raw = torch.logit(shape_centre).clone().requires_grad_(True)
    root = torch.tensor([[0.0, 0.0, yaw]], requires_grad=True)  # yaw about the vertical axis
    joints_raw = torch.zeros(len(bones), 3, requires_grad=True)

    silhouette = Silhouette(mask, config.silhouette_size, config.silhouette_samples, rng)
    vsub = np.sort(rng.choice(model.num_vertices, size=min(config.vertex_samples,
                                                          model.num_vertices), replace=False))
    # The steps see only the keypoints and these vertices (BodyModel.sampled: ~22 ms a
    # step instead of ~30, forward and backward).
    sampled = model.sampled(vsub)

    # The full stage's steps take the rest body (phenotypes -> rest vertices, bones and
    # keypoint rows, half of a step's time) from its first-order expansion, made again
    # whenever the phenotypes have moved config.shape_linear_tolerance from where it was made.
    linear: list = [None]

    def forward(phen_raw, root, joints_raw, body=sampled):
        rot = rotvec_to_matrix(torch.cat((root, limits * torch.tanh(joints_raw / limits))))
        pose = model.identity_pose().clone()
        pose[0, [0] + bones, :3, :3] = rot
        if body is sampled and linear[0] is not None:
            return sampled.posed(linear[0](torch.sigmoid(phen_raw)), pose)
        return body(torch.sigmoid(phen_raw), pose)

    a2w = torch.from_numpy(ANNY_TO_WORLD.astype(np.float32))

    def turned(points, pivot, root):
        """Points of the body at root rotation 0 as the root rotation ``root`` places them:
        the root bone turns the whole body about its joint, in anny's axes."""
        r = a2w @ rotvec_to_matrix(root)[0] @ a2w.T
        return (points - pivot) @ r.T + pivot

    # Camera initialisation: least squares of the rest body's keypoints onto the detections.
    # The camera stage moves only the root and the camera: its body is computed once.
    with torch.no_grad():
        still = forward(phen_raw, torch.zeros(1, 3), joints_raw)
        still_kp, pivot = still.keypoints[0], still.bone_transforms[0, 0, :3, 3]
        kp0 = turned(still_kp, pivot, root).numpy()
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
    cam_raw = torch.tensor([math.log(scale0), sol[1] / max(h, w), sol[2] / max(h, w)],
                           dtype=torch.float32, requires_grad=True)

    def camera(cam_raw):
        return torch.exp(cam_raw[0]), cam_raw[1] * max(h, w), cam_raw[2] * max(h, w)

    losses: dict = {}

    def objective(full: bool, world_scale: float = 1.0):
        if full:
            out = forward(phen_raw, root, joints_raw)
            kp = out.keypoints[0]
        else:
            kp = turned(still_kp, pivot, root)
        s, cx, cy = camera(cam_raw)

        def pixels(points):
            return torch.stack((s * points[:, 0] + cx, -s * points[:, 1] + cy), dim=1)

        def reprojection(points, target, weight):
            # robust squared distance in the image, a share of the body's size; every point
            # set is normalised by the body keypoints' total weight
            res = ((pixels(points) - target) / size_px).pow(2).sum(dim=1)
            return config.w_keypoints * (weight * gmof(res, 0.05)).sum() / t_weight.sum() * 100.0

        terms = {"keypoints": reprojection(kp, t_target, t_weight)}
        if full and hand_weight.any():
            terms["hands"] = reprojection(out.bone_transforms[0, hand_bones, :3, 3],
                                          t_hand_target, t_hand_weight)
        if full:
            v = out.vertices[0]
            outside, cover = silhouette(pixels(v))
            terms["silhouette"] = config.w_silhouette * (outside + cover) * 100.0
            rv = limits * torch.tanh(joints_raw / limits)
            # Rotations about anny X (pitch) move points in depth in a frontal photo, where the
            # keypoints barely see them: the prior holds them harder.
            terms["pose_prior"] = config.w_pose_prior * (
                prior_w[:, None] * axis_w * rv.pow(2)).sum()
            terms["hinge"] = 10.0 * config.w_pose_prior * (
                rv[hinge, 1:].pow(2).sum() + F.relu(-rv[hinge, 0]).pow(2).sum())
            terms["shape_prior"] = shape_weight * (
                torch.sigmoid(phen_raw) - shape_centre).pow(2).sum()
        if world is not None:
            pairs, dirs, lw = world
            if not full:  # the limbs are not fitted yet: the torso sets the orientation
                lw = lw * torch.tensor([0.0] * (len(WORLD_LIMBS) - 4) + [1.0] * 4)
            d = kp[pairs[:, 1]] - kp[pairs[:, 0]]
            d = d / d.norm(dim=1, keepdim=True).clamp_min(1e-6)
            # The image-plane part of a limb's direction is the 2D keypoints' to set: only its
            # depth (the unit direction's z) is compared (config.world_depth_only).
            res_w = (d[:, 2] - dirs[:, 2]).pow(2) if config.world_depth_only else \
                (d - dirs).pow(2).sum(dim=1)
            terms["world_landmarks"] = world_scale * config.w_world * (
                lw * gmof(res_w, config.world_rho)).sum() / lw.sum().clamp_min(1e-6) * 100.0
        if head_rot is not None and full:
            posed = out.bone_transforms[0, head_bone, :3, :3]
            rest = out.rest_bone_transforms[0, head_bone, :3, :3]
            res_h = (posed @ rest.T - head_rot).pow(2).sum()
            terms["face_orientation"] = config.w_face_head * gmof(res_h, 0.5) * 100.0
        # Orthographic keypoints barely constrain a forward/backward tilt: prefer upright.
        up = rotvec_to_matrix(root)[0, :, 2]  # the body's up axis, anny frame
        terms["upright"] = config.w_upright * F.relu(up[0] ** 2 + up[1] ** 2 - lean_free)
        return terms

    stages = (("camera", [cam_raw, root], config.iterations_camera, False),
              ("full", [cam_raw, root, joints_raw, phen_raw], config.iterations_full, True))
    stage_seconds = {}
    linearisations = 0
    for stage, params, iterations, full in stages:
        t_stage = time.perf_counter()
        optimiser = Adam(
            [{"params": [q for q in params if q is not phen_raw]},
             {"params": [q for q in params if q is phen_raw],
              "lr": config.learning_rate * config.shape_lr_factor}], lr=config.learning_rate)
        for it in range(iterations):
            optimiser.zero_grad()
            if full and config.shape_linear_tolerance > 0:
                p = torch.sigmoid(phen_raw.detach())
                if linear[0] is None or float((p - linear[0].origin).abs().max()) \
                        > config.shape_linear_tolerance:
                    linear[0] = sampled.linearised(p)
                    linearisations += 1
            # The limb directions choose each limb's side in depth early; their weight then
            # falls to config.world_final (x its start) so that the last steps fit the 2D
            # keypoints, which are more precise, within that choice.
            frac = it / max(iterations - 1, 1) if full else 0.0
            terms = objective(full, 1.0 - (1.0 - config.world_final) * frac)
            loss = sum(terms.values())
            if not torch.isfinite(loss):
                raise FitError(f"the body fit diverged in stage {stage!r} at iteration {it} "
                               f"(terms: { {k: float(v.detach()) for k, v in terms.items()} }); "
                               "this is a bug or a degenerate detection: please report the photo")
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
            optimiser.step()
        losses = {k: float(v.detach()) for k, v in terms.items()} if iterations else losses
        stage_seconds[stage] = time.perf_counter() - t_stage

    with torch.no_grad():
        out = forward(phen_raw, root, joints_raw, body=model)
        s, cx, cy = (float(x) for x in camera(cam_raw))
        vertices = out.vertices[0].numpy()
        kp3 = out.keypoints[0].numpy()
        rv = (limits * torch.tanh(joints_raw / limits)).numpy()
    cam = Camera(s, cx, cy, w, h)
    naked = vertices.astype(np.float32)
    offsets = np.zeros(len(vertices), np.float32)
    if config.iterations_offsets > 0:
        t_stage = time.perf_counter()
        offsets = fit_offsets(vertices, model.faces, cam, silhouette, config)
        stage_seconds["offsets"] = time.perf_counter() - t_stage
        normals = vertex_normals(vertices, model.faces)
        vertices = vertices + offsets[:, None] * normals
    if not (np.isfinite(vertices).all() and np.isfinite([s, cx, cy]).all()):
        raise FitError("the body fit produced non-finite vertices; refusing to write a broken mesh")
    pose = {"root": root.detach().numpy()[0].tolist()}
    pose.update({name: rv[i].tolist() for i, name in enumerate(FITTED_BONES)})
    return BodyFit(
        vertices=vertices.astype(np.float32), faces=model.faces,
        bone_transforms=out.bone_transforms[0].numpy().astype(np.float64),
        keypoints_3d=kp3.astype(np.float32), keypoints_2d=cam.project(kp3).astype(np.float32),
        target_2d=target, target_weight=weight,
        phenotypes={n: float(v) for n, v in zip(PHENOTYPES, torch.sigmoid(phen_raw).detach()[0])},
        pose=pose, camera=cam, facing=facing, losses=losses, cues=tuple(cues),
        iterations={"camera": config.iterations_camera, "full": config.iterations_full,
                    "offsets": config.iterations_offsets,
                    "rest_expansions": linearisations},
        offsets=offsets, body_vertices=naked,
        seconds=time.perf_counter() - start, stage_seconds=stage_seconds)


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
    sig = 1.0 / (1.0 + np.exp(-raw))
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
    from avatar.fitting.optim import ArrayAdam, clip_grad_norm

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

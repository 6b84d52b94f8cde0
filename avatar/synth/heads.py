"""Synthetic heads at face-crop scale, for training and judging a DECA-style face regressor.

Three steps, each a pure function of its inputs and deterministic for an integer seed:

* :func:`sample_head` (seed) -> :class:`HeadSpec`: identity (Anny's 11 phenotypes, race
  included, and :data:`FACE_LOCAL_CHANGES`: nose, mouth, eyes, chin, cheeks, ears, forehead),
  expression (weights of Anny's ARKit-named facial actions, from a preset such as smile or
  surprise plus random extras; neutral, mild, strong and extreme ones), head, neck, body and
  eye (gaze) rotations, appearance (skin, hair, brows, eyes, lips, stubble, top), light, and
  the fine detail amplitudes (pores, wrinkles).
* :func:`head_mesh` (spec) -> :class:`HeadMesh`: the head cut out of Anny's body surface
  (faces Anny labels ``head``, ``eye_cavity`` and ``mouth_cavity``: one edge-manifold
  component, open only at a cut round the neck), midpoint-subdivided ``levels`` times (4.1 mm
  median edge at 0, ~1 mm at 2), with a fine displacement field along the normals (pores,
  forehead lines, crow's feet, nasolabial folds) as detail ground truth, per-vertex colours,
  and the 7 NoW landmarks (eye corners, nose tip, mouth corners) with their vertex indices on
  both the head and on :class:`avatar.body.model.BodyModel`'s body mesh (which
  ``avatar.build`` returns), so predictions can be aligned NoW-style. The rest of the body
  (neck, shoulders), the eyeballs and the tongue come along for rendering.
* :func:`render_head` (head, seed) -> :class:`HeadSample`: a photo-like face crop (default
  224 x 224): key light with a shadow map, fill, rim and sky light, wrapped diffuse and a
  faint red bleed for skin, specular for skin, lips and wet eyes, over a blurred backdrop of
  :func:`avatar.synth.people._backdrop`, with sensor noise, blur and JPEG; plus mask, world normal
  map, depth, albedo, camera (:class:`avatar.synth.people.SynthCamera`, orthographic or perspective)
  and the 2D landmarks.

``python -m avatar.synth.heads --bench 20`` prints the throughput.

Frames: world (metres, +Y up, the body faces +Z before its rotations; :mod:`avatar.geometry.frames`).
Rotations in a spec are rotation vectors about anny axes (x: the body's left, y: its back,
z: up), Anny's 'local-ref' parameterisation, as in :mod:`avatar.synth.people`.

Known limits: hair is a coloured cap offset from the scalp (no strands, no long hair); no
teeth (Anny has none: the open mouth shows a dark cavity with a pale band where teeth would
be); eyelashes are not modelled; colours are per vertex (~1 mm at ``levels=2``); shadows
come from the key light only; no hands, glasses or other occluders.
"""

from __future__ import annotations

import argparse
import functools
import logging
import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from avatar.body.model import PHENOTYPES, BodyModel
from avatar.errors import DependencyError
from avatar.geometry.sampling import smoothstep
from avatar.geometry.subdivide import subdivide
from avatar.synth.common import (GARMENT_COLOURS, HAIR_COLOURS, SKIN_TONES, SynthCamera, backdrop,
                                 blur, ortho_depth, pick_colour, sample_phenotypes)

log = logging.getLogger(__name__)

#: Anny's local changes that shape the head and face (the identity's local shape).
FACE_LOCAL_CHANGES = tuple(
    f"{side}-{name}" for side in ("l", "r") for name in (
        "cheek-trans-up", "cheek-volume-incr", "cheek-inner-incr", "cheek-bones-incr",
        "ear-lobe-incr", "ear-shape-round", "ear-trans-forward", "ear-rot-forward",
        "ear-trans-up", "ear-scale-vert-incr", "ear-flap-incr", "ear-shape-triangle",
        "ear-scale-incr", "ear-scale-depth-incr", "ear-wing-incr", "eye-corner1-up",
        "eye-height1-incr", "eye-scale-incr", "eye-push1-out", "eye-eyefold-up",
        "eye-height3-incr", "eye-height2-incr", "eye-bag-incr", "eye-push2-out", "eye-trans-up",
        "eye-bag-height-incr", "eye-epicanthus-out", "eye-eyefold-angle-up", "eye-bag-out",
        "eye-corner2-up", "eye-trans-out")
) + tuple(f"chin-{n}" for n in (
    "jaw-drop-incr", "height-incr", "prominent-incr", "bones-incr", "width-incr", "cleft-incr",
    "prognathism-incr")
) + ("eyebrows-angle-up", "eyebrows-trans-up", "eyebrows-trans-forward") + tuple(
    f"forehead-{n}" for n in ("temple-incr", "trans-forward", "scale-vert-incr", "nubian-incr")
) + tuple(f"head-{n}" for n in (
    "angle-out", "scale-vert-incr", "trans-forward", "trans-up", "fat-incr", "trans-out",
    "back-scale-depth-incr", "age-incr", "scale-depth-incr", "scale-horiz-incr")
) + tuple(f"mouth-{n}" for n in (
    "lowerlip-height-incr", "scale-horiz-incr", "cupidsbow-incr", "laugh-lines-out",
    "scale-depth-incr", "lowerlip-volume-incr", "angles-up", "upperlip-ext-up",
    "lowerlip-width-incr", "trans-forward", "upperlip-width-incr", "scale-vert-incr",
    "dimples-out", "upperlip-height-incr", "upperlip-volume-incr", "cupidsbow-width-incr",
    "lowerlip-ext-up", "upperlip-middle-up", "trans-up", "trans-out", "lowerlip-middle-up",
    "philtrum-volume-incr")
) + tuple(f"neck-{n}" for n in (
    "scale-depth-incr", "trans-forward", "double-incr", "trans-out", "back-scale-depth-incr",
    "scale-horiz-incr", "scale-vert-incr", "trans-up")
) + tuple(f"nose-{n}" for n in (
    "nostrils-angle-up", "flaring-incr", "curve-convex", "scale-depth-incr", "scale-vert-incr",
    "point-width-incr", "scale-horiz-incr", "width1-incr", "trans-forward", "trans-up",
    "hump-incr", "nostrils-width-incr", "trans-out", "greek-incr", "point-up", "width2-incr",
    "width3-incr", "septumangle-incr", "base-up", "compression-uncompress", "volume-incr"))

#: The NoW landmarks, in NoW's order (the person's right and left).
LANDMARKS = ("right_eye_outer", "right_eye_inner", "left_eye_inner", "left_eye_outer",
             "nose_tip", "right_mouth_corner", "left_mouth_corner")
#: Expression presets :func:`sample_head` starts from (action -> weight at full strength).
EXPRESSIONS = {
    "neutral": {},
    "smile": {"mouthSmileLeft": 1.0, "mouthSmileRight": 1.0, "cheekSquintLeft": 0.5,
              "cheekSquintRight": 0.5, "eyeSquintLeft": 0.3, "eyeSquintRight": 0.3},
    "laugh": {"mouthSmileLeft": 1.0, "mouthSmileRight": 1.0, "jawOpen": 0.6,
              "cheekSquintLeft": 0.8, "cheekSquintRight": 0.8, "eyeSquintLeft": 0.6,
              "eyeSquintRight": 0.6, "mouthUpperUpLeft": 0.4, "mouthUpperUpRight": 0.4},
    "surprise": {"browInnerUp": 1.0, "browOuterUpLeft": 0.9, "browOuterUpRight": 0.9,
                 "eyeWideLeft": 0.9, "eyeWideRight": 0.9, "jawOpen": 0.7},
    "anger": {"browDownLeft": 1.0, "browDownRight": 1.0, "noseSneerLeft": 0.6,
              "noseSneerRight": 0.6, "mouthPressLeft": 0.6, "mouthPressRight": 0.6,
              "eyeSquintLeft": 0.5, "eyeSquintRight": 0.5},
    "sad": {"browInnerUp": 0.8, "mouthFrownLeft": 0.9, "mouthFrownRight": 0.9,
            "mouthShrugLower": 0.5, "eyeSquintLeft": 0.2, "eyeSquintRight": 0.2},
    "disgust": {"noseSneerLeft": 1.0, "noseSneerRight": 1.0, "mouthUpperUpLeft": 0.8,
                "mouthUpperUpRight": 0.8, "browDownLeft": 0.5, "browDownRight": 0.5},
    "kiss": {"mouthPucker": 1.0, "mouthFunnel": 0.5},
    "open": {"jawOpen": 1.0, "mouthLowerDownLeft": 0.4, "mouthLowerDownRight": 0.4},
    "blink": {"eyeBlinkLeft": 1.0, "eyeBlinkRight": 1.0},
    "wink": {"eyeBlinkLeft": 1.0, "mouthSmileLeft": 0.5, "cheekSquintLeft": 0.5},
    "puff": {"cheekPuff": 1.0, "mouthClose": 0.3},
}
#: Expression strengths :func:`sample_head` draws (with their probabilities).
STRENGTHS = {"neutral": 0.2, "mild": 0.35, "strong": 0.33, "extreme": 0.12}
HAIRS = ("none", "buzz", "short", "thick")
#: Vertex region labels of a :class:`HeadMesh` (index = label value).
REGIONS = ("skin", "lips", "brows", "hair", "eye_cavity", "mouth_cavity", "teeth")
SKIN, LIPS, BROWS, HAIR, EYE_CAVITY, MOUTH_CAVITY, TEETH = range(len(REGIONS))

_EYE_COLOURS = np.array([(60, 38, 25), (95, 62, 35), (120, 90, 50), (85, 110, 60),
                         (70, 105, 140), (110, 140, 170), (40, 30, 25)], float)
# Gaze comes from the eye bones; the eyeLook actions would move the eyelids with no eyeball.
_SAMPLED_ACTIONS_EXCLUDED = ("eyeLook", "tongueOut")


# ----------------------------------------------------------------------------------------------
# The head model


@dataclass(frozen=True)
class HeadOutput:
    """One forward pass of :class:`HeadModel` (batch size B); world frame, metres.

    Attributes:
        vertices: (B, V, 3) the body surface, :class:`~avatar.body.model.BodyModel`'s compact
            indexing (V = ``BodyModel.num_vertices``).
        eyes: (B, 2, E, 3) the eyeballs (left, right); tongue: (B, T, 3).
        bone_transforms: (B, J, 4, 4) bone-local -> world of the posed bones.
    """

    vertices: torch.Tensor
    eyes: torch.Tensor
    tongue: torch.Tensor
    bone_transforms: torch.Tensor


class HeadModel:
    """Anny with its 52 facial actions and :data:`FACE_LOCAL_CHANGES`, on the topology of
    :class:`~avatar.body.model.BodyModel` (same vertices, faces and rig), so a head made here
    is indexed like every avatar the pipeline builds.

    Attributes:
        body: the :class:`~avatar.body.model.BodyModel` whose topology and rig are shared.
        phenotype_labels: Anny's 11 phenotypes (:data:`avatar.body.model.PHENOTYPES` first,
            then cupsize, firmness, african, asian, caucasian).
        local_change_labels: :data:`FACE_LOCAL_CHANGES`; facial_action_labels: 52 names.
        face_label: (F,) uint8 per body face: 0 body, 1 head, 2 eye cavity, 3 mouth cavity.
        eye_faces: (2, Fe, 3) int64 faces of each eyeball (indices into ``HeadOutput.eyes``);
            tongue_faces: (Ft, 3) int64.
    """

    def __init__(self, body: BodyModel | None = None) -> None:
        try:
            import anny
            from anny.face_segmentation import get_face_segmentation_mask
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise DependencyError(f"the body model package 'anny' cannot be imported ({exc}): "
                                  "run `make setup`") from exc
        from avatar.geometry.mesh import face_components, largest_component

        if body is None:
            from avatar.body.model import load_body_model

            body = load_body_model()
        self.body = body
        model = anny.Anny(skinning_method="lbs", facial_actions="all",
                          local_changes=list(FACE_LOCAL_CHANGES), phenotypes="all")
        self.anny = model.to(dtype=torch.float32)
        self.phenotype_labels = tuple(model.phenotype_labels)
        self.local_change_labels = tuple(model.local_change_labels)
        self.facial_action_labels = tuple(model.facial_action_labels)
        if self.phenotype_labels[:len(PHENOTYPES)] != PHENOTYPES:
            raise DependencyError(f"anny's phenotypes {self.phenotype_labels} do not start with "
                                  f"{PHENOTYPES}: this anny version is not supported")
        faces_all = model.faces.numpy().astype(np.int64)
        body_faces = largest_component(faces_all)
        full_index = body.vertex_index.numpy()
        remap = np.full(len(model.template_vertices), -1, np.int64)
        remap[full_index] = np.arange(len(full_index))
        if (tuple(model.bone_labels) != body.bone_labels
                or not np.array_equal(remap[faces_all[body_faces]], body.faces)):
            raise DependencyError("anny's model with facial actions has another topology or rig "
                                  "than the body model: this anny version is not supported")
        self.face_label = np.zeros(len(body_faces), np.uint8)
        for value, labels in ((1, ["head"]), (2, ["eye_cavity.L", "eye_cavity.R"]),
                              (3, ["mouth_cavity"])):
            mask = get_face_segmentation_mask(model, labels).numpy()[body_faces]
            self.face_label[mask] = value
        comp = face_components(faces_all)
        others = [c for c in range(comp.max() + 1) if c != comp[body_faces[0]]]
        parts = []
        for c in others:
            f = faces_all[comp == c]
            used = np.unique(f)
            local = np.full(len(remap), -1, np.int64)
            local[used] = np.arange(len(used))
            parts.append((used, local[f]))
        # Eyeballs: the two smallest components (left: +x); the tongue: the other one.
        parts.sort(key=lambda p: len(p[0]))
        template = model.template_vertices.numpy()
        eyes = sorted(parts[:2], key=lambda p: -template[p[0], 0].mean())
        if len(parts) != 3 or len(eyes[0][0]) != len(eyes[1][0]):
            raise DependencyError("anny's mesh does not have two eyeballs and a tongue beside the "
                                  "body: this anny version is not supported")
        self.eye_index = torch.from_numpy(np.stack([e[0] for e in eyes]))
        self.eye_faces = np.stack([e[1] for e in eyes])
        self.tongue_index = torch.from_numpy(parts[2][0])
        self.tongue_faces = parts[2][1]

    def neutral_inputs(self, batch: int = 1):
        """Default inputs: phenotypes 0.5, no local change, no facial action; (B, .) float32."""
        return (torch.full((batch, len(self.phenotype_labels)), 0.5),
                torch.zeros(batch, len(self.local_change_labels)),
                torch.zeros(batch, len(self.facial_action_labels)))

    def forward(self, phenotypes: torch.Tensor, local_changes: torch.Tensor,
                facial_actions: torch.Tensor, pose: torch.Tensor) -> HeadOutput:
        """Shape, pose and animate the body.

        Args:
            phenotypes: (B, 11) in [0, 1], :attr:`phenotype_labels` order.
            local_changes: (B, L) in [-1, 1], :attr:`local_change_labels` order.
            facial_actions: (B, 52) in [0, 1], :attr:`facial_action_labels` order.
            pose: (B, J, 4, 4) 'local-ref' local transforms, e.g. from
                ``body.pose_from_rotvecs``.

        Returns:
            :class:`HeadOutput`, world frame.
        """
        from avatar.geometry.frames import anny_to_world_points, anny_to_world_transforms

        out = self.anny(pose_parameters=pose, phenotype_kwargs=phenotypes,
                         local_changes_kwargs=local_changes, facial_actions=facial_actions)
        v = anny_to_world_points(out["vertices"])
        return HeadOutput(vertices=v[:, self.body.vertex_index], eyes=v[:, self.eye_index],
                          tongue=v[:, self.tongue_index],
                          bone_transforms=anny_to_world_transforms(out["bone_poses"]))

    __call__ = forward


@functools.lru_cache(maxsize=1)
def load_head_model() -> HeadModel:
    """The process-wide head model (loaded on first use; shares :func:`load_body_model`'s)."""
    return HeadModel()


# ----------------------------------------------------------------------------------------------
# Specifications


@dataclass(frozen=True)
class HeadLight:
    """Lighting of a head, in the camera's frame (azimuth 0: from the camera, + to its right).

    Attributes:
        key_azimuth, key_elevation: degrees; key: (r, g, b) linear intensity of the key light.
        fill_azimuth, fill_elevation, fill: the fill light; rim: intensity of a light from
            behind (0: none) at ``rim_azimuth`` degrees.
        sky, ground: (r, g, b) hemispheric ambient from above and below.
        shadow_softness: pixels of blur of the key light's shadow; exposure: linear gain.
    """

    key_azimuth: float
    key_elevation: float
    key: tuple
    fill_azimuth: float
    fill_elevation: float
    fill: tuple
    rim_azimuth: float
    rim: tuple
    sky: tuple
    ground: tuple
    shadow_softness: float
    exposure: float


@dataclass(frozen=True)
class HeadSpec:
    """Everything that defines a synthetic head, drawn by :func:`sample_head`.

    Attributes:
        seed: the seed it was drawn from.
        phenotypes: 11 values in [0, 1], :attr:`HeadModel.phenotype_labels` order.
        local_changes: ((label, value in [-1, 1]), ...) of :data:`FACE_LOCAL_CHANGES`, nonzero
            ones only.
        expression: the preset's name (:data:`EXPRESSIONS`); strength: a :data:`STRENGTHS` key.
        facial_actions: ((action, weight in [0, 1]), ...) nonzero ones only.
        pose: ((bone, (rx, ry, rz)), ...) rotation vectors, radians, anny axes: root (the
            body's turn), neck01, neck02, head (the head pose), eye.L, eye.R (the gaze),
            upper arms (hanging down).
        skin, hair_colour, eye_colour, top_colour: sRGB (r, g, b) 0..255.
        hair: one of :data:`HAIRS`; hair_offset: metres above the scalp; hairline: metres
            above the eyes at the forehead.
        brow_thickness: metres; stubble: 0..1 darkening of the beard area; lip_tint: 0..1.
        pores, wrinkles: metres, amplitude of the pore noise and depth of the wrinkles of
            the displacement field (0 and 0: no displacement).
        light: :class:`HeadLight`.
    """

    seed: int
    phenotypes: tuple
    local_changes: tuple
    expression: str
    strength: str
    facial_actions: tuple
    pose: tuple
    skin: tuple
    hair: str
    hair_colour: tuple
    hair_offset: float
    hairline: float
    brow_thickness: float
    eye_colour: tuple
    lip_tint: float
    stubble: float
    top_colour: tuple
    pores: float
    wrinkles: float
    light: HeadLight

    @property
    def pose_dict(self) -> dict:
        """bone -> (3,) rotation vector (list), radians, anny axes."""
        return {b: list(rv) for b, rv in self.pose}

    def summary(self) -> str:
        """A short text, e.g. ``'smile (strong), short hair, detail 0.08/0.40 mm'``."""
        return (f"{self.expression} ({self.strength}), {self.hair} hair, detail "
                f"{self.pores * 1000:.2f}/{self.wrinkles * 1000:.2f} mm")

    def to_json(self) -> dict:
        """A JSON-serialisable dict of the spec."""
        d = asdict(self)
        d["pose"] = self.pose_dict
        d["local_changes"] = dict(self.local_changes)
        d["facial_actions"] = dict(self.facial_actions)
        return d


def _sample_identity(rng) -> tuple[tuple, tuple]:
    """11 phenotypes (race, cup size and firmness after the 6 of avatar.synth.people) and local
    changes (mostly symmetric left/right, a few identities extreme)."""
    phen = list(sample_phenotypes(rng))
    # Ages (Anny: 1/3 child, 2/3 young adult, 1 old): mostly adults, some children.
    phen[1] = rng.uniform(0.35, 0.6) if rng.random() < 0.12 else 0.6 + 0.4 * rng.beta(1.3, 2.0)
    phen += [rng.beta(2, 2), rng.beta(2, 2)]
    race = rng.dirichlet((0.5, 0.5, 0.5))
    if rng.random() < 0.6:  # mostly one dominant ancestry
        race = 0.15 * race + 0.85 * np.eye(3)[rng.integers(3)]
    phen += [float(x) for x in race]
    sigma = 0.7 if rng.random() < 0.1 else 0.3
    values: dict[str, float] = {}
    for label in FACE_LOCAL_CHANGES:
        if label.startswith("r-"):
            continue
        if rng.random() < 0.35:
            v = float(np.clip(rng.normal(0, sigma), -1, 1))
            if label.startswith("l-"):
                values[label] = v
                values["r-" + label[2:]] = float(np.clip(v + rng.normal(0, 0.08), -1, 1))
            else:
                values[label] = v
    local = tuple((k, round(v, 4)) for k, v in values.items() if abs(v) > 1e-3)
    return tuple(float(np.clip(p, 0, 1)) for p in phen), local


def _sample_expression(rng, actions) -> tuple[str, str, tuple]:
    strength = str(rng.choice(list(STRENGTHS), p=list(STRENGTHS.values())))
    weights: dict[str, float] = {}
    if strength == "neutral":
        return "neutral", strength, ()
    name = str(rng.choice([k for k in EXPRESSIONS if k != "neutral"]))
    scale = {"mild": rng.uniform(0.15, 0.5), "strong": rng.uniform(0.5, 1.0),
             "extreme": 1.0}[strength]
    for k, w in EXPRESSIONS[name].items():
        weights[k] = w * scale * rng.uniform(0.8, 1.2)
    free = [a for a in actions if not a.startswith(_SAMPLED_ACTIONS_EXCLUDED)]
    extras = {"mild": rng.integers(0, 3), "strong": rng.integers(1, 5),
              "extreme": rng.integers(4, 11)}[strength]
    for a in rng.choice(free, size=int(extras), replace=False):
        hi = 1.0 if strength == "extreme" else 0.6
        weights[str(a)] = max(weights.get(str(a), 0.0), rng.uniform(0.1, hi))
    if strength == "extreme":  # some actions saturate, a few conflict
        for a in rng.choice(list(weights), size=max(1, len(weights) // 2), replace=False):
            weights[str(a)] = 1.0
    return name, strength, tuple((k, round(float(np.clip(w, 0, 1)), 4))
                                 for k, w in sorted(weights.items()) if w > 1e-3)


def _sample_pose(rng) -> tuple:
    """Body turn, head pose split over the neck and head bones, gaze, arms down."""
    u = rng.uniform
    r = rng.random()
    yaw = u(-0.35, 0.35) if r < 0.6 else (u(-0.8, 0.8) if r < 0.9 else u(-1.2, 1.2))
    pitch, roll = u(-0.4, 0.35), u(-0.25, 0.25)
    body_yaw = u(-0.6, 0.6) if rng.random() < 0.5 else 0.0
    head_yaw = yaw - body_yaw
    pose = [("root", (0.0, 0.0, body_yaw))]
    for bone, share in (("neck01", 0.3), ("neck02", 0.2), ("head", 0.5)):
        pose.append((bone, (pitch * share, roll * share, head_yaw * share)))
    gaze = (u(-0.25, 0.25), 0.0, u(-0.35, 0.35)) if rng.random() < 0.5 else (0.0, 0.0, 0.0)
    verge = u(0.0, 0.05)
    pose += [("eye.L", (gaze[0], 0.0, gaze[2] - verge)), ("eye.R", (gaze[0], 0.0, gaze[2] + verge))]
    arm = u(0.3, 0.6)  # from Anny's rest A-pose down to the sides (as avatar.synth.people's standing)
    pose += [("upperarm01.L", (0.0, arm, 0.0)), ("upperarm01.R", (0.0, -arm, 0.0))]
    return tuple((b, tuple(round(float(x), 5) for x in rv)) for b, rv in pose)


def _sample_light(rng) -> HeadLight:
    u = rng.uniform
    warm, cool = np.array([1.0, 0.88, 0.74]), np.array([0.82, 0.92, 1.0])

    def tint(scale):
        return tuple(float(x) for x in np.round(scale * (warm + (cool - warm) * u(0, 1)), 4))

    key_az = u(-80, 80)
    return HeadLight(
        key_azimuth=key_az, key_elevation=u(-5, 60), key=tint(u(0.7, 1.4)),
        fill_azimuth=-key_az * u(0.4, 1.3), fill_elevation=u(-15, 30), fill=tint(u(0.05, 0.45)),
        rim_azimuth=u(130, 230), rim=tint(u(0.3, 1.0) if rng.random() < 0.35 else 0.0),
        sky=tint(u(0.12, 0.4)), ground=tint(u(0.04, 0.2)), shadow_softness=u(0.5, 4.0),
        exposure=u(0.8, 1.25))


def sample_head(seed: int) -> HeadSpec:
    """Draw a head: identity, expression, pose, appearance, light, detail. Deterministic."""
    rng = np.random.default_rng([int(seed), 0x4EAD])
    u = rng.uniform
    phen, local = _sample_identity(rng)
    from anny.models.facial_actions import FACIAL_ACTION_LABELS

    name, strength, actions = _sample_expression(rng, FACIAL_ACTION_LABELS)
    pose = _sample_pose(rng)
    female, age = phen[0], phen[1]
    african = phen[8]
    # Skin tone: darker with African ancestry, jittered (avatar.synth.people's palette).
    tone = SKIN_TONES[int(np.clip(round(african * 5 + rng.normal(0.8, 1.0)), 0, 6))]
    skin = pick_colour(rng, tone[None], 8)
    w = np.array([0.08 + 0.3 * (1 - female) * (age > 0.8), 0.15 + 0.2 * (1 - female), 0.45,
                  0.2 + 0.4 * female])
    hair = str(rng.choice(HAIRS, p=w / w.sum()))
    grey = age > 0.85 and rng.random() < 0.6
    hair_colour = pick_colour(rng, HAIR_COLOURS[6:] if grey else HAIR_COLOURS[:6], 8)
    hair_offset = {"none": 0.0, "buzz": u(0.001, 0.003), "short": u(0.004, 0.012),
                   "thick": u(0.012, 0.025)}[hair]
    recede = (1 - female) * max(0.0, age - 0.6) * u(0.0, 0.05)
    stubble = u(0.2, 0.9) * (rng.random() < 0.45) if female < 0.3 and age > 0.55 else 0.0
    detail = rng.random()
    pores = 0.0 if detail < 0.25 else u(0.00003, 0.00015)
    wrinkles = 0.0 if detail < 0.25 else u(0.0001, 0.0004) * (0.5 + 2.0 * max(0.0, age - 0.55))
    return HeadSpec(
        seed=int(seed), phenotypes=phen, local_changes=local, expression=name,
        strength=strength, facial_actions=actions, pose=pose, skin=skin, hair=hair,
        hair_colour=hair_colour, hair_offset=float(hair_offset),
        hairline=float(u(0.045, 0.065) + recede), brow_thickness=float(u(0.006, 0.012)),
        eye_colour=pick_colour(rng, _EYE_COLOURS, 10), lip_tint=float(u(0.2, 1.0)),
        stubble=float(stubble), top_colour=pick_colour(rng, GARMENT_COLOURS),
        pores=float(pores), wrinkles=float(wrinkles), light=_sample_light(rng))


# ----------------------------------------------------------------------------------------------
# Topology of the head (per model and subdivision level, computed once)


def _rim(faces_a: np.ndarray, faces_b: np.ndarray) -> np.ndarray:
    """Vertices shared by two face sets (the rim between two regions)."""
    return np.intersect1d(np.unique(faces_a), np.unique(faces_b))


@dataclass(frozen=True, eq=False)
class _HeadTopology:
    region: np.ndarray        # (R,) body vertex index of each head vertex (level 0)
    faces: np.ndarray         # (F, 3) subdivided head faces
    op: object                # (V, R) sparse subdivision operator
    face_label: np.ndarray    # (F,) 1 head, 2 eye cavity, 3 mouth cavity
    vertex_label: np.ndarray  # (V,) the same per vertex (cavity wins only if all its faces are)
    boundary: np.ndarray      # (V,) bool, on the neck cut
    body_faces: np.ndarray    # (Fb, 3) the rest of the body (body vertex indices)
    eye_faces: np.ndarray     # (2, Fe, 3) the subdivided eyeballs
    eye_op: tuple             # 2 x (E', E) sparse
    landmarks: np.ndarray     # (7,) head vertex index (level 0 = also < R)
    eye_rims: tuple           # (left, right) head vertex indices of the eyelid rims
    mouth_rim: np.ndarray     # head vertex indices of the lips' inner rim
    fade: np.ndarray          # (V,) 0 on the neck cut .. 1 from 3 cm away (offsets fade out)


@functools.lru_cache(maxsize=4)
def _topology(model: HeadModel, levels: int) -> _HeadTopology:
    body_faces = model.body.faces
    label = model.face_label
    in_head = label > 0
    region = np.unique(body_faces[in_head])
    local = np.full(model.body.num_vertices, -1, np.int64)
    local[region] = np.arange(len(region))
    hf = local[body_faces[in_head]]
    faces, op = subdivide(hf, len(region), levels)
    face_label = np.tile(label[in_head], 4 ** levels)
    vlabel = np.full(op.shape[0], 9, np.uint8)
    for k in (3, 2, 1):  # the smallest label of the faces around a vertex
        np.minimum.at(vlabel, faces[face_label == k].ravel(), k)
    e = np.sort(np.concatenate((faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]])), axis=1)
    key, counts = np.unique(e, axis=0, return_counts=True)
    boundary = np.zeros(op.shape[0], bool)
    boundary[key[counts == 1].ravel()] = True
    # Landmarks on the neutral mean head (rest pose, facing +Z).
    with torch.no_grad():
        out = model(*model.neutral_inputs(), model.body.identity_pose())
    rest = out.vertices[0].numpy()[region].astype(np.float64)
    skin = hf[label[in_head] == 1]
    rims = []
    for k in (2, 3):
        rim = _rim(skin, hf[label[in_head] == k])
        if k == 2:  # both eyes' cavities carry label 2: split them by side
            rims += [rim[rest[rim, 0] > 0], rim[rest[rim, 0] < 0]]
        else:
            rims.append(rim)
    left, right, mouth = rims
    pts = {"left_eye_inner": left[np.argmin(rest[left, 0])],
           "left_eye_outer": left[np.argmax(rest[left, 0])],
           "right_eye_inner": right[np.argmax(rest[right, 0])],
           "right_eye_outer": right[np.argmin(rest[right, 0])],
           "left_mouth_corner": mouth[np.argmax(rest[mouth, 0])],
           "right_mouth_corner": mouth[np.argmin(rest[mouth, 0])]}
    sub = op @ rest
    fade = smoothstep(_nearest_distance(sub, sub[boundary]), 0.005, 0.03)
    skin_v = np.unique(skin)
    mid = skin_v[np.abs(rest[skin_v, 0]) < 0.004]
    mid = mid[(rest[mid, 1] < rest[left, 1].mean()) & (rest[mid, 1] > rest[mouth, 1].mean())]
    pts["nose_tip"] = mid[np.argmax(rest[mid, 2])]
    eyes = [subdivide(ef, int(ef.max()) + 1, 2) for ef in model.eye_faces]
    eye_faces, eye_op = np.stack([e[0] for e in eyes]), (eyes[0][1], eyes[1][1])
    return _HeadTopology(
        region=region, faces=faces, op=op, face_label=face_label, vertex_label=vlabel,
        boundary=boundary, body_faces=body_faces[~in_head], eye_faces=eye_faces, eye_op=eye_op,
        landmarks=np.array([pts[n] for n in LANDMARKS], np.int64), eye_rims=(left, right),
        mouth_rim=mouth, fade=fade)


def body_landmark_vertices(model: HeadModel | None = None) -> np.ndarray:
    """(7,) int64 indices of :data:`LANDMARKS` into the body mesh of
    :class:`~avatar.body.model.BodyModel` (every avatar ``avatar.build`` makes has it): the
    same points on every identity, expression and pose."""
    topo = _topology(model or load_head_model(), 0)
    return topo.region[topo.landmarks]


# ----------------------------------------------------------------------------------------------
# The head mesh


@dataclass(frozen=True, eq=False)  # arrays inside: compare by identity
class HeadMesh:
    """A posed, animated head with its detail, colours and landmarks (world frame, metres).

    The surface is the head cut out of Anny's body surface (one edge-manifold component with
    one boundary loop round the neck; the mouth and eye cavities are pockets of it, the eyeballs
    separate meshes), midpoint-subdivided ``levels`` times.

    Attributes:
        spec: the :class:`HeadSpec`.
        vertices: (V, 3) float32 the head surface, displacement applied; faces: (F, 3) int64.
        base_vertices: (V, 3) float32 the same before the displacement (hair offset applied).
        displacement: (V,) float32 metres along the outward normal (the fine detail ground
            truth: pores and wrinkles; negative inwards; 0 on hair, lips and cavities).
        normals: (V, 3) float32 unit outward normals of ``vertices`` (blending into the
            body's normals within 3 cm of the neck cut).
        colors: (V, 3) uint8 sRGB albedo; labels: (V,) uint8 :data:`REGIONS` index.
        scan_faces: (S,) int64 indices of the faces a face scanner sees (skin, lips and brows:
            no hair, no cavity); the NoW ground truth is their vertices.
        landmarks_3d: (7, 3) float32 :data:`LANDMARKS` (on ``vertices``);
            landmark_vertices: (7,) int64 their indices into ``vertices``;
            body_landmark_vertices: (7,) int64 the same points' indices into the body mesh of
            :class:`~avatar.body.model.BodyModel` (as ``avatar.build`` returns it).
        body_vertex: (R,) int64 body-mesh index of head vertices 0..R-1 (subdivision keeps the
            original vertices first; vertices R.. are new).
        body_vertices: (Vb, 3) float32 the whole posed body surface without detail
            (``BodyModel`` indexing); body_faces: (Fb, 3) int64 the faces not in the head;
            body_normals: (Vb, 3) float32 its unit normals (over all its faces);
            body_colors: (Vb, 3) uint8.
        eye_vertices: (2, E, 3) float32 the eyeballs (left, right; subdivided, spherical);
            eye_faces: (2, Fe, 3) int64 (each eye's, into its own vertices);
            eye_colors: (2, E, 3) uint8.
        tongue_vertices: (T, 3) float32; tongue_faces: (Ft, 3) int64.
        head_transform: (4, 4) float32 head bone -> world (the head pose).
        levels: subdivision levels; seconds: wall time per stage.
    """

    spec: HeadSpec
    vertices: np.ndarray
    faces: np.ndarray
    base_vertices: np.ndarray
    displacement: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    labels: np.ndarray
    scan_faces: np.ndarray
    landmarks_3d: np.ndarray
    landmark_vertices: np.ndarray
    body_landmark_vertices: np.ndarray
    body_vertex: np.ndarray
    body_vertices: np.ndarray
    body_faces: np.ndarray
    body_normals: np.ndarray
    body_colors: np.ndarray
    eye_vertices: np.ndarray
    eye_faces: np.ndarray
    eye_colors: np.ndarray
    tongue_vertices: np.ndarray
    tongue_faces: np.ndarray
    head_transform: np.ndarray
    levels: int
    seconds: dict = field(default_factory=dict)

    @property
    def landmark_labels(self) -> tuple:
        return LANDMARKS

    def surface(self):
        """The whole person as one mesh, the head (detail applied) and the rest of the posed
        body: (vertices (V + Vb, 3) float64, faces (F + Fb, 3) int64), without eyeballs or
        tongue."""
        v = np.concatenate((self.vertices, self.body_vertices)).astype(np.float64)
        f = np.concatenate((self.faces, self.body_faces + len(self.vertices))).astype(np.int64)
        return v, f

    def scan(self, detail: bool = True, hair: bool = False):
        """The face scanner's view: (vertices (N, 3) float64, faces (S, 3) int64) of the
        :attr:`scan_faces`, compacted; ``detail=False``: without the displacement;
        ``hair=True``: the head's outer surface, the hair cap's faces as well (still no
        cavity)."""
        faces = self.scan_faces
        if hair:
            faces = np.flatnonzero(np.isin(self.labels[self.faces], (SKIN, LIPS, BROWS, HAIR))
                                   .all(axis=1))
        f = self.faces[faces]
        used = np.unique(f)
        remap = np.full(len(self.vertices), -1, np.int64)
        remap[used] = np.arange(len(used))
        v = self.vertices if detail else self.base_vertices
        return v[used].astype(np.float64), remap[f]


def _wave_noise(rng, points: np.ndarray, wavelength: tuple, count: int = 48,
                where: np.ndarray | None = None) -> np.ndarray:
    """Band-limited isotropic noise (N,) ~unit variance: a sum of random plane waves of
    wavelengths (metres) in ``wavelength``; evaluated only ``where`` (bool (N,); 0 elsewhere)."""
    d = rng.normal(size=(count, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    k = 2 * np.pi / rng.uniform(*wavelength, count)
    phase = rng.uniform(0, 2 * np.pi, count).astype(np.float32)
    out = np.zeros(len(points))
    sel = slice(None) if where is None else where
    arg = np.asarray(points[sel], np.float32) @ (d * k[:, None]).T.astype(np.float32) + phase
    out[sel] = np.sqrt(2.0 / count) * np.sin(arg).sum(axis=1)
    return out


def _smooth_noise(rng, rest: np.ndarray, topo, wavelength: tuple, count: int = 24):
    """:func:`_wave_noise` of wavelengths well above the subdivided edges: evaluated on the
    original vertices and interpolated (16 times cheaper at ``levels=2``)."""
    n = len(topo.region)
    return topo.op @ _wave_noise(rng, rest[:n], wavelength, count)


def _groove(distance: np.ndarray, width: float) -> np.ndarray:
    """A crease profile: 1 on the line, falling off as a Gaussian of ``width`` metres."""
    return np.exp(-(distance / width) ** 2)


def _segment_distance(p2: np.ndarray, a, b) -> tuple[np.ndarray, np.ndarray]:
    """2D distance of points (N, 2) to the segment a-b, and the position t in [0, 1] along it."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a
    t = np.clip((p2 - a) @ ab / (ab @ ab), 0, 1)
    return np.linalg.norm(p2 - (a + t[:, None] * ab), axis=1), t


@dataclass(frozen=True)
class _FaceFrame:
    """Landmark geometry of an identity's neutral rest head (world metres, facing +Z)."""

    eye_mid: np.ndarray
    eyes: dict          # "L"/"R" -> (inner, outer, rim top y, rim bottom y)
    mouth: tuple        # (centre (3,), half width)
    nose: np.ndarray
    ears_z: float


def _face_frame(rest: np.ndarray, topo: _HeadTopology) -> _FaceFrame:
    lm = dict(zip(LANDMARKS, rest[topo.landmarks]))
    eyes = {}
    for side, rim, name in (("L", topo.eye_rims[0], "left"), ("R", topo.eye_rims[1], "right")):
        eyes[side] = (lm[f"{name}_eye_inner"], lm[f"{name}_eye_outer"], rest[rim, 1].max(),
                      rest[rim, 1].min())
    centre = rest[topo.mouth_rim].mean(axis=0)
    half = 0.5 * abs(lm["left_mouth_corner"][0] - lm["right_mouth_corner"][0])
    eye_mid = 0.25 * sum(lm[k] for k in LANDMARKS[:4])
    head = rest[topo.vertex_label == 1]
    side = head[np.abs(head[:, 1] - eye_mid[1]) < 0.02]
    ears_z = float(side[np.argmax(np.abs(side[:, 0])), 2]) if len(side) else eye_mid[2] - 0.09
    return _FaceFrame(eye_mid=eye_mid, eyes=eyes, mouth=(centre, half), nose=lm["nose_tip"],
                      ears_z=ears_z)


def _regions(spec: HeadSpec, rest: np.ndarray, topo: _HeadTopology, fr: _FaceFrame):
    """Per head vertex: labels (V,) uint8 and soft weights in [0, 1] (lips, brows, hair
    colour, hair offset, stubble), from the identity's neutral rest positions (V, 3)."""
    vl = topo.vertex_label
    skin = vl == 1
    rel = rest - fr.eye_mid
    front = rest[:, 2] > fr.ears_z + 0.02
    # Lips: an ellipse round the mouth's inner rim, lower lip a little fuller, cupid's bow.
    centre, half = fr.mouth
    dx = (rest[:, 0] - centre[0]) / (1.08 * half)
    dy = rest[:, 1] - centre[1]
    bow = 0.0085 * (1.0 - 0.25 * np.exp(-(dx / 0.2) ** 2)
                    + 0.15 * np.exp(-((np.abs(dx) - 0.35) / 0.2) ** 2))
    reach = np.where(dy > 0, bow, 0.0105) * np.sqrt(np.clip(1 - dx ** 2, 0, 1))
    lips = skin & front & (np.abs(dx) < 1) & (rest[:, 2] > centre[2] - 0.02)
    lip_w = np.where(lips, smoothstep(np.abs(dy) / np.maximum(reach, 1e-4), 1.25, 0.7), 0.0)
    lip_w *= smoothstep(np.abs(dx), 1.0, 0.8)
    # Brows: an arc over each eye, peaking two thirds of the way out.
    brow_w = np.zeros(len(rest))
    for side, sign in (("L", 1.0), ("R", -1.0)):
        inner, outer, top, _ = fr.eyes[side]
        x0, x1 = inner[0] - sign * 0.004, outer[0] + sign * 0.008
        t = (rest[:, 0] - x0) / (x1 - x0)
        arc = top + 0.011 + 0.004 * np.sin(np.pi * np.clip(t, 0, 1) * 0.75) - 0.004 * t ** 2
        thick = spec.brow_thickness * (1.0 - 0.5 * np.clip(t, 0, 1))
        inside = (t > -0.05) & (t < 1.05) & front & skin
        w = smoothstep(np.abs(rest[:, 1] - arc - 0.3 * thick) / (0.5 * thick + 1e-4), 1.1, 0.5)
        brow_w = np.maximum(brow_w, np.where(inside, w * smoothstep(t, -0.05, 0.05)
                                             * smoothstep(t, 1.05, 0.9), 0.0))
    # Hair: above a hairline high at the forehead, over the ears, down to the nape behind.
    hair_w = np.zeros(len(rest))
    hair_off = np.zeros(len(rest))
    if spec.hair != "none":
        z = rest[:, 2] - fr.ears_z
        line = np.interp(z, [-0.11, -0.05, 0.0, 0.03, 0.06], [-0.075, -0.035, 0.02,
                                                              spec.hairline - 0.01, spec.hairline])
        hair_w = np.where(skin, smoothstep(rel[:, 1] - line, -0.003, 0.004), 0.0)
        hair_off = np.where(skin, smoothstep(rel[:, 1] - line, -0.002, 0.015), 0.0)
        ear = (np.abs(rest[:, 0]) > np.abs(rest[:, 0]).max() - 0.022) & (np.abs(z) < 0.03) & (
            rel[:, 1] < 0.01)
        hair_w[ear] = 0.0
        hair_off[ear] = 0.0
    # Stubble: the beard area (below the cheekbones and round the mouth, not on the lips).
    nose_bottom = fr.nose[1] - 0.012
    beard = smoothstep(rest[:, 1], nose_bottom + 0.005, nose_bottom - 0.01) * front
    beard = np.maximum(beard, smoothstep(rest[:, 1], fr.nose[1] - 0.005, fr.nose[1] - 0.03)
                       * (rest[:, 2] > fr.ears_z - 0.02))
    stubble_w = np.where(skin, beard * (1 - lip_w), 0.0) * (1 - hair_w)
    labels = np.full(len(rest), SKIN, np.uint8)
    labels[lip_w > 0.5] = LIPS
    labels[brow_w > 0.5] = BROWS
    labels[hair_w > 0.5] = HAIR
    labels[vl == 2] = EYE_CAVITY
    labels[vl == 3] = MOUTH_CAVITY
    # Teeth: a pale band just inside the lips, where the mouth opens.
    cavity = np.flatnonzero(vl == 3)
    dist_rim = _nearest_distance(rest[cavity], rest[topo.mouth_rim])
    teeth = cavity[(dist_rim > 0.002) & (dist_rim < 0.009) & (np.abs(dx[cavity]) < 0.8)]
    labels[teeth] = TEETH
    return labels, lip_w, brow_w, hair_w, hair_off, stubble_w


def _nearest_distance(points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(N,) distance from each point to the nearest target point."""
    from scipy.spatial import cKDTree

    return cKDTree(targets).query(points)[0]


def _displacement(spec: HeadSpec, rest: np.ndarray, labels: np.ndarray, topo: _HeadTopology,
                  fr: _FaceFrame) -> np.ndarray:
    """(V,) metres along the normal: pores and wrinkles on the skin, fading out at the neck
    cut, in the identity's neutral rest coordinates (so they move with the expression)."""
    if spec.pores <= 0 and spec.wrinkles <= 0:
        return np.zeros(len(rest))
    rng = np.random.default_rng([spec.seed, 0xDE7A])
    rel = rest - fr.eye_mid
    p2 = rest[:, :2]
    d = np.zeros(len(rest))
    # Pores: pits of a band-limited noise, stronger on the nose and the cheeks.
    keep = (labels == SKIN) | (labels == BROWS)
    n = _wave_noise(rng, rest, (0.0016, 0.0032), where=keep)
    cheeks = np.exp(-((np.abs(rel[:, 0]) - 0.035) ** 2 + (rel[:, 1] + 0.03) ** 2) / 0.03 ** 2)
    nose = np.exp(-(rel[:, 0] ** 2 + (rest[:, 1] - fr.nose[1]) ** 2) / 0.02 ** 2)
    d -= spec.pores * (0.6 + 0.6 * cheeks + 0.6 * nose) * np.clip(n - 0.8, 0, 2.0) / 2.0
    d += 0.25 * spec.pores * _smooth_noise(rng, rest, topo, (0.006, 0.015))
    w = spec.wrinkles
    if w > 0:
        # Forehead lines: 2-5 shallow arcs between the brows and the hairline.
        top = max(fr.eyes["L"][2], fr.eyes["R"][2])
        lines = int(rng.integers(2, 6))
        gap = rng.uniform(0.006, 0.011)
        bend = rng.uniform(-8.0, 4.0)
        for k in range(lines):
            y0 = top + 0.02 + k * gap + rng.normal(0, 0.0008)
            yl = y0 + bend * rel[:, 0] ** 2 + 0.0015 * np.sin(rel[:, 0] * rng.uniform(60, 120))
            span = smoothstep(np.abs(rel[:, 0] + rng.normal(0, 0.005)), 0.05, 0.03)
            d -= w * rng.uniform(0.5, 1.0) * span * _groove(rest[:, 1] - yl, 0.0009)
        # Crow's feet: a fan of short creases from each outer eye corner.
        for side, sign in (("L", 1.0), ("R", -1.0)):
            outer = fr.eyes[side][1]
            for angle in rng.uniform(-0.6, 0.6, int(rng.integers(2, 5))):
                direction = np.array([sign * math.cos(angle), math.sin(angle)])
                a = outer[:2] + 0.004 * direction
                dist, t = _segment_distance(p2, a, a + rng.uniform(0.01, 0.02) * direction)
                near = (rest[:, 2] > outer[2] - 0.03) & (t > 0) & (t < 1)
                d -= near * 0.7 * w * _groove(dist, 0.0007) * np.sin(np.pi * t)
        # Nasolabial folds: from beside the nose's wing to beyond the mouth corner.
        centre, half = fr.mouth
        for sign in (1.0, -1.0):
            a = (fr.nose[0] + sign * 0.02, fr.nose[1] - 0.004)
            b = (centre[0] + sign * (half + 0.012), centre[1] - 0.012)
            dist, t = _segment_distance(p2, a, b)
            near = rest[:, 2] > centre[2] - 0.04
            d -= near * 1.5 * w * _groove(dist, 0.0022) * np.sin(np.pi * np.clip(t, 0, 1)) ** 0.5
        # Lines under the eyes.
        for side in ("L", "R"):
            inner, outer, _, bottom = fr.eyes[side]
            a, b = (inner[0], bottom - 0.006), (outer[0], bottom - 0.005)
            dist, t = _segment_distance(p2, a, b)
            near = rest[:, 2] > inner[2] - 0.02
            d -= near * 0.5 * w * _groove(dist, 0.0008) * np.sin(np.pi * t)
    return np.where(keep, d * topo.fade, 0.0)


def _colours(spec: HeadSpec, rest: np.ndarray, topo: _HeadTopology, labels, lip_w, brow_w,
             hair_w, stubble_w, fr: _FaceFrame) -> np.ndarray:
    """(V, 3) uint8 sRGB albedo of the head."""
    rng = np.random.default_rng([spec.seed, 0xC010])
    skin = np.asarray(spec.skin, float)
    rel = rest - fr.eye_mid
    out = np.tile(skin, (len(rest), 1))
    # Blotchy variation, redder cheeks and nose, darker round the eyes.
    out *= 1.0 + 0.04 * _smooth_noise(rng, rest, topo, (0.01, 0.04))[:, None]
    flush = np.exp(-((np.abs(rel[:, 0]) - 0.035) ** 2 + (rel[:, 1] + 0.03) ** 2) / 0.025 ** 2)
    flush += 0.6 * np.exp(-(rel[:, 0] ** 2 + (rest[:, 1] - fr.nose[1]) ** 2) / 0.012 ** 2)
    out *= 1.0 - rng.uniform(0.0, 0.12) * flush[:, None] * np.array([0.0, 0.6, 0.5])
    sockets = sum(np.exp(-np.sum((rest[:, :2] - 0.5 * (fr.eyes[s][0][:2] + fr.eyes[s][1][:2])) ** 2,
                                 axis=1) / 0.014 ** 2) for s in "LR")
    out *= 1.0 - rng.uniform(0.03, 0.12) * sockets[:, None]
    if rng.random() < 0.2 and spec.skin[0] > 200:  # freckles on fair skin
        dots = _wave_noise(rng, rest, (0.003, 0.006), where=labels == SKIN) > 1.8
        out[dots] *= np.array([0.85, 0.75, 0.7])
    lip = skin * np.array([0.84, 0.66, 0.66]) + np.array([22, 0, 6]) * spec.lip_tint
    out = out * (1 - lip_w[:, None]) + lip * lip_w[:, None]
    hair = np.asarray(spec.hair_colour, float)
    brow = 0.7 * np.minimum(hair, 120) + 0.3 * skin * 0.5
    hairs = np.clip(0.8 + 0.2 * _wave_noise(rng, rest, (0.0015, 0.004), where=brow_w > 0), 0, 1)
    bw = (brow_w * hairs * rng.uniform(0.7, 1.0))[:, None]
    out = out * (1 - bw) + brow * bw
    if spec.stubble > 0:
        grain = np.clip(0.6 + 0.5 * _wave_noise(rng, rest, (0.001, 0.002), where=stubble_w > 0),
                        0, 1)
        s = (spec.stubble * stubble_w * grain)[:, None] * 0.5
        out = out * (1 - s) + hair * 0.6 * s
    hair_tex = hair * (1.0 + 0.12 * _wave_noise(rng, rest, (0.002, 0.008), 32,
                                                where=hair_w > 0))[:, None]
    out = out * (1 - hair_w[:, None]) + hair_tex * hair_w[:, None]
    out[labels == EYE_CAVITY] = skin * 0.35
    out[labels == MOUTH_CAVITY] = np.array([95, 35, 40])
    out[labels == TEETH] = np.array([215, 205, 185])
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def _eye_colours(spec: HeadSpec, rest_eyes: np.ndarray, fwd: np.ndarray) -> np.ndarray:
    """(2, E, 3) uint8: sclera, iris (with a darker limbal ring) and pupil by angle from the
    eyeball's forward axis (rest_eyes: (2, E, 3) neutral rest positions)."""
    out = []
    iris = np.asarray(spec.eye_colour, float)
    for eye in rest_eyes:
        c = eye.mean(axis=0)
        ray = eye - c
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        angle = np.degrees(np.arccos(np.clip(ray @ fwd, -1, 1)))
        col = np.tile([232.0, 226.0, 218.0], (len(eye), 1))
        col[angle < 34] = iris * 0.6
        col[angle < 30] = iris
        col[angle < 12] = (12, 10, 10)
        out.append(col)
    return np.clip(np.stack(out), 0, 255).astype(np.uint8)


def _body_colours(spec: HeadSpec, model: HeadModel, rest_body: np.ndarray, neck_y: float):
    """(Vb, 3) uint8: skin, and a top from below the neck (a round or scooped neckline,
    blended over 2 cm so the ~1 cm faces do not zigzag it) with sleeves to the elbows."""
    rng = np.random.default_rng([spec.seed, 0xB0D7])
    names = [model.body.bone_labels[b] for b in model.body.vertex_bone]
    bare = np.array([n.startswith(("wrist", "finger", "metacarpal", "lowerarm")) for n in names])
    x, y, z = rest_body[:, 0], rest_body[:, 1], rest_body[:, 2]
    front = z > np.median(z[np.abs(y - neck_y + 0.1) < 0.03])
    scoop = rng.uniform(0.0, 0.09) * np.clip(1 - (x / 0.1) ** 2, 0, 1) * front
    collar = neck_y - rng.uniform(0.035, 0.06) - scoop
    w = smoothstep(y - collar, 0.01, -0.01) * ~bare
    col = np.asarray(spec.skin, float) * (1 - w[:, None]) + np.asarray(spec.top_colour) * w[:, None]
    return np.clip(np.round(col), 0, 255).astype(np.uint8)


def head_mesh(spec: HeadSpec, model: HeadModel | None = None, levels: int = 2) -> HeadMesh:
    """The posed, animated head of ``spec``, with its detail, colours and landmarks.

    Args:
        spec: from :func:`sample_head`.
        model: the head model (default :func:`load_head_model`).
        levels: midpoint subdivisions of the head (0: Anny's 4.1 mm median edge, 8,356 faces;
            2: ~1 mm, 133,696 faces).

    Returns:
        :class:`HeadMesh`.

    Raises:
        ValueError: a spec value outside its range (unknown label, non-finite number).
    """
    from avatar.geometry.mesh import vertex_normals

    model = model or load_head_model()
    seconds = {}
    t0 = time.perf_counter()
    topo = _topology(model, int(levels))
    phen = torch.tensor([spec.phenotypes], dtype=torch.float32)
    local = torch.zeros(1, len(model.local_change_labels))
    for label, value in spec.local_changes:
        local[0, model.local_change_labels.index(label)] = float(value)
    actions = torch.zeros(1, len(model.facial_action_labels))
    for label, value in spec.facial_actions:
        actions[0, model.facial_action_labels.index(label)] = float(value)
    if not (torch.isfinite(phen).all() and torch.isfinite(local).all()
            and torch.isfinite(actions).all()):
        raise ValueError(f"head spec {spec.seed} has non-finite parameters")
    pose = model.body.pose_from_rotvecs(spec.pose)
    # Batch: [the posed, animated head; the identity's neutral rest head (for the colours)].
    with torch.no_grad():
        out = model(phen.expand(2, -1), local.expand(2, -1),
                    torch.cat((actions, torch.zeros_like(actions))),
                    torch.cat((pose, model.body.identity_pose())))
    body_v = out.vertices.numpy().astype(np.float64)
    seconds["model"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    posed = topo.op @ body_v[0, topo.region]
    rest = topo.op @ body_v[1, topo.region]
    fr = _face_frame(rest, topo)
    labels, lip_w, brow_w, hair_w, hair_off, stubble_w = _regions(spec, rest, topo, fr)
    colors = _colours(spec, rest, topo, labels, lip_w, brow_w, hair_w, stubble_w, fr)
    # Normals: the head's own, blending into the whole body's at the neck cut (no seam).
    body_normals = vertex_normals(body_v[0], model.body.faces).astype(np.float64)
    coarse = topo.op @ body_normals[topo.region]
    fade = topo.fade

    def blended(vertices):
        n = vertex_normals(vertices, topo.faces) * fade[:, None] + coarse * (1 - fade[:, None])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    normals = blended(posed)
    base = posed + (spec.hair_offset * hair_off * fade)[:, None] * normals
    disp = _displacement(spec, rest, labels, topo, fr)
    vertices = base + disp[:, None] * normals
    seconds["detail"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    eyes = np.stack([op @ e for op, e in zip(topo.eye_op, out.eyes[0].numpy().astype(np.float64))])
    rest_eyes = np.stack([op @ e for op, e in zip(topo.eye_op,
                                                   out.eyes[1].numpy().astype(np.float64))])
    for arr in (eyes, rest_eyes):  # onto each eyeball's sphere
        for e in arr:
            c = e.mean(axis=0)
            r = np.linalg.norm(e - c, axis=1)
            e[:] = c + (e - c) * (r.mean() / r)[:, None]
    eye_colors = _eye_colours(spec, rest_eyes, np.array([0.0, 0.0, 1.0]))
    body_colors = _body_colours(spec, model, body_v[1], float(rest[topo.boundary, 1].mean()))
    body_colors[topo.region] = colors[:len(topo.region)]
    scan = np.isin(labels[topo.faces], (SKIN, LIPS, BROWS)).all(axis=1)
    lm = topo.landmarks
    head_t = out.bone_transforms[0, model.body.bone("head")].numpy()
    seconds["rest"] = time.perf_counter() - t0
    return HeadMesh(
        spec=spec, vertices=vertices.astype(np.float32), faces=topo.faces,
        base_vertices=base.astype(np.float32), displacement=disp.astype(np.float32),
        normals=blended(vertices).astype(np.float32), colors=colors, labels=labels,
        scan_faces=np.flatnonzero(scan), landmarks_3d=vertices[lm].astype(np.float32),
        landmark_vertices=lm, body_landmark_vertices=topo.region[lm],
        body_vertex=topo.region, body_vertices=body_v[0].astype(np.float32),
        body_faces=topo.body_faces, body_normals=body_normals.astype(np.float32),
        body_colors=body_colors,
        eye_vertices=eyes.astype(np.float32), eye_faces=topo.eye_faces, eye_colors=eye_colors,
        tongue_vertices=out.tongue[0].numpy().astype(np.float32),
        tongue_faces=model.tongue_faces, head_transform=head_t.astype(np.float32),
        levels=int(levels), seconds=seconds)


# ----------------------------------------------------------------------------------------------
# Rendering


@dataclass(frozen=True, eq=False)  # arrays inside: compare by identity
class HeadSample:
    """One rendered face crop.

    Attributes:
        rgb: (H, W, 3) uint8 sRGB photo-like image (the head over a blurred backdrop).
        mask: (H, W) bool, the person's pixels (head, eyes, neck, shoulders).
        head_mask: (H, W) bool, the pixels of the head surface (:attr:`HeadMesh.vertices`) and
            the eyeballs.
        normal: (H, W, 3) uint8 world normals as (n + 1) / 2 * 255; 0 outside the mask.
        depth: (H, W) float32 metres from the camera along its view axis; 0 outside the mask.
        albedo: (H, W, 3) uint8 unlit sRGB colours; 0 outside the mask.
        camera: :class:`avatar.synth.people.SynthCamera` ("ortho" looks down world -Z).
        landmarks_2d: (7, 2) float32 pixels (u right, v down) of :data:`LANDMARKS`;
        landmarks_visible: (7,) bool, in the frame and not hidden (depth test: within 15 mm
            of the nearest surface in its 3 x 3 pixels; corners sit in folds).
        head: the :class:`HeadMesh`.
        light: the camera, crop, backdrop and sensor parameters drawn (the lights are the
            spec's :class:`HeadLight`).
        seed: the render seed.
    """

    rgb: np.ndarray
    mask: np.ndarray
    head_mask: np.ndarray
    normal: np.ndarray
    depth: np.ndarray
    albedo: np.ndarray
    camera: SynthCamera
    landmarks_2d: np.ndarray
    landmarks_visible: np.ndarray
    head: HeadMesh
    light: dict
    seed: int


#: Per-region material: (specular strength, Blinn-Phong exponent, diffuse wrap).
_MATERIALS = {"skin": (0.05, 24.0, 0.3), "lips": (0.1, 40.0, 0.3), "hair": (0.06, 10.0, 0.0),
              "eye": (0.8, 300.0, 0.0), "cavity": (0.02, 10.0, 0.0), "teeth": (0.15, 40.0, 0.1),
              "cloth": (0.01, 5.0, 0.05)}


def _scene(head: HeadMesh):
    """Everything drawn, as one mesh: (vertices (N, 3), faces, normals (N, 3), colours (N, 3)
    uint8, material (N, 3) float (specular, exponent / 400, wrap), head (N,) bool)."""
    from avatar.geometry.mesh import vertex_normals

    nh = len(head.vertices)
    nb = len(head.body_vertices)
    eyes = head.eye_vertices.reshape(-1, 3)
    ne = len(head.eye_vertices[0])
    v = np.concatenate((head.vertices, head.body_vertices, eyes, head.tongue_vertices))
    off_eyes = nh + nb
    f = np.concatenate((head.faces, head.body_faces + nh, head.eye_faces[0] + off_eyes,
                        head.eye_faces[1] + off_eyes + ne,
                        head.tongue_faces + off_eyes + 2 * ne))
    colours = np.concatenate((head.colors, head.body_colors, head.eye_colors.reshape(-1, 3),
                              np.tile([[150, 70, 75]], (len(head.tongue_vertices), 1))))
    mat_of_label = np.array([_MATERIALS[k] for k in ("skin", "lips", "skin", "hair", "cavity",
                                                     "cavity", "teeth")])
    skin_tone = np.asarray(head.spec.skin)
    cloth = np.abs(head.body_colors.astype(float) - skin_tone).sum(axis=1) > 1
    material = np.concatenate((
        mat_of_label[head.labels],
        np.where(cloth[:, None], _MATERIALS["cloth"], _MATERIALS["skin"]),
        np.tile(_MATERIALS["eye"], (len(eyes), 1)),
        np.tile(_MATERIALS["cavity"], (len(head.tongue_vertices), 1))))
    # T-zone (forehead, nose, chin) is oilier.
    lm = head.landmarks_3d
    centre_x = float(lm[4, 0])
    tzone = np.exp(-((head.vertices[:, 0] - centre_x) / 0.018) ** 2)
    material[:nh, 0] *= np.where(head.labels == SKIN, 1.0 + 1.2 * tzone, 1.0)
    material[:, 1] /= 400.0
    is_head = np.zeros(len(v), bool)
    is_head[:nh] = True
    is_head[off_eyes:] = True  # and the eyes and the tongue
    eye_n = head.eye_vertices - head.eye_vertices.mean(axis=1, keepdims=True)
    eye_n /= np.linalg.norm(eye_n, axis=2, keepdims=True)
    normals = np.concatenate((head.normals, head.body_normals, eye_n.reshape(-1, 3),
                              vertex_normals(head.tongue_vertices, head.tongue_faces)))
    return v, f, normals, colours, material, is_head


def _face_box(head: HeadMesh):
    """Centre (3,) and size (metres) of the face, as a face detector's box would be."""
    lm = head.landmarks_3d.astype(np.float64)
    eyes = lm[:4].mean(axis=0)
    mouth = lm[5:7].mean(axis=0)
    size = 2.3 * float(np.linalg.norm(eyes - mouth)) + 0.4 * float(np.linalg.norm(lm[0] - lm[3]))
    return 0.55 * eyes + 0.45 * mouth, size


def _face_camera(head: HeadMesh, rng, size: int, kind: str, crop: float) -> SynthCamera:
    """Camera framing the face: the crop side is ``crop`` face sizes."""
    from avatar.geometry.camera import Camera
    from avatar.render import camera_view

    centre, face = _face_box(head)
    side = crop * face  # metres across the image, at the face
    shift = rng.uniform(-0.06, 0.06, 2) * size
    if kind == "ortho":
        scale = size / side
        cam = Camera(scale, size / 2 - scale * centre[0] + shift[0],
                     size / 2 + scale * centre[1] + shift[1], size, size)
        view, xmag, ymag = camera_view(cam, depth=5.0)
        return SynthCamera("ortho", size, size, view, scale=scale, cx=cam.cx, cy=cam.cy,
                           xmag=xmag, ymag=ymag)
    if kind != "persp":
        raise ValueError(f"camera must be 'ortho' or 'persp', not {kind!r}")
    dist = math.exp(rng.uniform(math.log(0.35), math.log(1.8)))
    az, el = math.radians(rng.uniform(-12, 12)), math.radians(rng.uniform(-10, 12))
    eye = centre + dist * np.array([math.sin(az) * math.cos(el), math.sin(el),
                                    math.cos(az) * math.cos(el)])
    back = (eye - centre) / dist
    right = np.cross([0.0, 1.0, 0.0], back)
    right /= np.linalg.norm(right)
    view = np.eye(4)
    view[:3, 0], view[:3, 1], view[:3, 2], view[:3, 3] = right, np.cross(back, right), back, eye
    f = size / side * dist
    return SynthCamera("persp", size, size, view, fx=f, fy=f, cx=size / 2 + shift[0],
                       cy=size / 2 + shift[1])


def _camera_points(cam: SynthCamera, depth: np.ndarray) -> np.ndarray:
    """(H, W, 3) world points of the pixel centres at ``depth`` (metres along the view)."""
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64) + 0.5
    d = depth.astype(np.float64)
    if cam.kind == "ortho":
        xc, yc = (u - cam.width / 2) / cam.scale, -(v - cam.height / 2) / cam.scale
    else:
        xc, yc = (u - cam.cx) * d / cam.fx, -(v - cam.cy) * d / cam.fy
    local = np.stack((xc, yc, -d), axis=-1)
    return local @ cam.view[:3, :3].T + cam.view[:3, 3]


def _view_depth(cam: SynthCamera, points: np.ndarray) -> np.ndarray:
    """(N,) metres from the camera along its view axis of world points (N, 3)."""
    return (np.asarray(points, np.float64) - cam.view[:3, 3]) @ -cam.view[:3, 2]


def _light_direction(cam: SynthCamera, azimuth: float, elevation: float) -> np.ndarray:
    """World unit vector towards a light given in the camera's frame (degrees)."""
    a, e = math.radians(azimuth), math.radians(elevation)
    return cam.view[:3, :3] @ np.array([math.sin(a) * math.cos(e), math.sin(e),
                                        math.cos(a) * math.cos(e)])


def _passes(v, f, colour_sets, cam: SynthCamera):
    """Unlit renders of one mesh with several vertex-colour sets, one scene.

    Returns a list of (H, W, 3) float64 framebuffers in [0, 1] (vertex colours / 255,
    premultiplied by coverage), and the depth (H, W) float32, metres along the view (0: none).
    Cameras as :func:`avatar.synth.people._flat_pass` makes them (ortho: avatar.render's near/far
    planes, so :func:`avatar.synth.people._ortho_depth` applies); no normals are computed.
    """
    from avatar.render import pyrender_module, get_renderer

    pyrender = pyrender_module()
    renderer = get_renderer()._r
    scene = pyrender.Scene(bg_color=(0, 0, 0, 0), ambient_light=(1.0, 1.0, 1.0))
    if cam.kind == "ortho":
        lens = pyrender.OrthographicCamera(xmag=cam.xmag, ymag=cam.ymag, znear=0.01, zfar=20.0)
    else:
        lens = pyrender.IntrinsicsCamera(cam.fx, cam.fy, cam.cx, cam.cy, znear=0.05, zfar=100.0)
    scene.add(lens, pose=cam.view)
    renderer.viewport_width, renderer.viewport_height = cam.width, cam.height
    flags = pyrender.RenderFlags.RGBA | pyrender.RenderFlags.FLAT
    positions = np.ascontiguousarray(v, np.float32)
    indices = np.ascontiguousarray(f, np.uint32)
    out, depth = [], None
    for colours in colour_sets:
        node = scene.add(pyrender.Mesh([pyrender.Primitive(positions=positions, indices=indices,
                                                           color_0=colours, mode=4)]))
        colour, depth = renderer.render(scene, flags=flags)
        scene.remove_node(node)
        out.append(colour[..., :3].astype(np.float64) / 255.0)
    depth = ortho_depth(depth) if cam.kind == "ortho" else depth.astype(np.float32)
    return out, depth


def _shadow(v, f, points, mask, direction, centre, softness: float) -> np.ndarray:
    """(H, W) float in [0, 1]: how lit each pixel's point is by a light from ``direction``
    (a 512 x 512 orthographic shadow map over 0.6 m round ``centre``, blurred)."""
    half, res, bias = 0.3, 512, 0.004
    z = direction / np.linalg.norm(direction)
    up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.95 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, np.cross(z, x), z, centre + 5.0 * z
    light_cam = SynthCamera("ortho", res, res, pose, xmag=half, ymag=half)
    _, depth = _passes(v, f, [np.full((len(v), 3), 255, np.uint8)], light_cam)
    q = (points[mask] - pose[:3, 3]) @ pose[:3, :3]
    col = np.clip(((q[:, 0] / half + 1) * 0.5 * res).astype(int), 0, res - 1)
    row = np.clip(((1 - q[:, 1] / half) * 0.5 * res).astype(int), 0, res - 1)
    occluder = depth[row, col]
    lit = np.ones(mask.shape, np.float32)
    lit[mask] = ((occluder <= 0) | (-q[:, 2] <= occluder + bias)).astype(np.float32)
    m = mask.astype(np.float32)
    return np.clip(blur(lit * m, softness) / np.maximum(blur(m, softness), 1e-6), 0, 1)


def _masked_blur(img: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur (sigma pixels) of an (H, W) or (H, W, C) image within a mask."""
    m = mask.astype(np.float32)
    if img.ndim == 3:
        m = m[..., None]
    num = blur((img * m).astype(np.float32), sigma)
    den = blur(mask.astype(np.float32), sigma)
    return num / np.maximum(den if img.ndim == 2 else den[..., None], 1e-6)


def render_head(head: HeadMesh, seed: int, size: int = 224, camera: str | None = None,
                crop: float | None = None) -> HeadSample:
    """Render a head as a photo-like face crop.

    Args:
        head: from :func:`head_mesh`.
        seed: render seed (camera, crop, backdrop, sensor effects; the lights are the spec's).
        size: square image side, pixels.
        camera: "ortho" (looks down world -Z, as the fit's camera), "persp" (0.35-1.8 m away,
            a little off-axis), or None: drawn from the seed (half each).
        crop: the image side in face sizes (the face size is about a face detector's box: eye
            corners to mouth, ~15 cm for an adult); None: drawn from [1.2, 1.8] (DECA's crops
            are 1.25). Larger values show the neck and shoulders.

    Returns:
        :class:`HeadSample`.
    """
    import cv2

    rng = np.random.default_rng([int(seed), 0xFACE])
    u = rng.uniform
    kind = camera or ("ortho" if rng.random() < 0.5 else "persp")
    crop = float(crop if crop is not None else u(1.2, 1.8))
    cam = _face_camera(head, rng, int(size), kind, crop)
    v, f, normals, colours, material, is_head = _scene(head)

    # Passes: coverage (red) with the head's pixels (blue), albedo, normals, material.
    cover = np.full((len(v), 3), 255, np.uint8)
    cover[~is_head, 2] = 0
    to_u8 = lambda x: np.clip(np.round(x * 255), 0, 255).astype(np.uint8)  # noqa: E731
    (cover, albedo, n, mat), depth = _passes(
        v, f, [cover, colours, to_u8((normals + 1.0) / 2.0), to_u8(material)], cam)
    alpha = cover[..., 0]
    mask = depth > 0
    safe = np.maximum(alpha, 1e-3)[..., None]
    albedo, n, mat = (np.clip(x / safe, 0, 1) for x in (albedo, n, mat))
    n = 2.0 * n - 1.0
    n /= np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-6)
    n[~mask] = 0.0
    head_mask = mask & (cover[..., 2] / safe[..., 0] > 0.5)

    # Lights (the spec's), in the camera's frame.
    light = head.spec.light
    points = _camera_points(cam, depth)
    if cam.kind == "ortho":
        to_eye = np.broadcast_to(cam.view[:3, 2], points.shape)
    else:
        to_eye = cam.view[:3, 3] - points
        to_eye = to_eye / np.maximum(np.linalg.norm(to_eye, axis=2, keepdims=True), 1e-9)
    key_dir = _light_direction(cam, light.key_azimuth, light.key_elevation)
    lit = _shadow(v, f, points, mask, key_dir, head.vertices.mean(axis=0),
                  light.shadow_softness * size / 224)
    lights = [(key_dir, np.asarray(light.key), lit),
              (_light_direction(cam, light.fill_azimuth, light.fill_elevation),
               np.asarray(light.fill), None)]
    if max(light.rim) > 0:
        lights.append((_light_direction(cam, light.rim_azimuth, u(10, 45)),
                       np.asarray(light.rim), None))
    ks, shine, wrap = mat[..., 0], np.maximum(mat[..., 1] * 400.0, 1.0), mat[..., 2]
    up = n[..., 1:2]
    ambient = np.asarray(light.sky) * (0.5 + 0.5 * up) + np.asarray(light.ground) * (0.5 - 0.5 * up)
    # Ambient occlusion from the depth map: pixels behind their neighbourhood, two scales.
    px_per_m = cam.scale if cam.kind == "ortho" else cam.fx / max(float(np.median(depth[mask]))
                                                                  if mask.any() else 1.0, 1e-3)
    occlusion = np.ones(mask.shape)
    for radius_m, strength in ((0.004, 0.5), (0.015, 0.35)):
        behind = depth - _masked_blur(depth, mask, max(0.7, radius_m * px_per_m))
        occlusion -= strength * np.clip(behind / (2.5 * radius_m), 0, 1)
    irradiance = ambient * np.clip(occlusion, 0.2, 1)[..., None]
    ndv = np.clip(np.einsum("hwc,hwc->hw", n, to_eye), 0, 1)
    fresnel = 1.0 + 4.0 * (1.0 - ndv) ** 5
    spec = np.zeros(mask.shape + (3,))
    for direction, colour, shadow in lights:
        ndl = n @ direction
        diffuse = np.clip((ndl + wrap) / (1.0 + wrap), 0, None)
        s = 1.0 if shadow is None else shadow
        irradiance = irradiance + (diffuse * s)[..., None] * colour
        half = to_eye + direction
        half = half / np.maximum(np.linalg.norm(half, axis=2, keepdims=True), 1e-9)
        nh = np.clip(np.einsum("hwc,hwc->hw", n, half), 0, 1)
        phong = ks * fresnel * (shine + 8) / (8 * np.pi) * nh ** shine * (ndl > 0) * s
        spec = spec + phong[..., None] * colour
    # Skin scatters light under its surface: blur the irradiance, red the furthest (mm).
    skin = head_mask & (wrap > 0.2)
    for c, mm in enumerate((1.4, 0.7, 0.45)):
        blurred = _masked_blur(irradiance[..., c], mask, max(0.3, mm * 1e-3 * px_per_m))
        irradiance[..., c] = np.where(skin, blurred, irradiance[..., c])
    lin = albedo ** 2.2 * irradiance + spec
    x = light.exposure * lin
    person = np.clip(x * (1 + x / 6.0) / (1 + x), 0, 1) ** (1 / 2.2)

    # Backdrop (avatar.synth.people's, out of focus), composite, then the camera's own effects.
    bg, info = backdrop(rng, cam.height, cam.width, cam.height)
    bg = blur(bg, u(0.5, 4.0) * size / 224)
    a = alpha[..., None]
    rgb = person * a + bg * (1 - a)
    rgb = rgb * rng.uniform(0.94, 1.06, 3)  # white balance
    yy, xx = np.mgrid[0:cam.height, 0:cam.width]
    r2 = ((xx - cam.width / 2) ** 2 + (yy - cam.height / 2) ** 2) / (0.5 * size) ** 2
    rgb = rgb * (1 - u(0.0, 0.2) * r2 / 2)[..., None]  # vignetting
    if rng.random() < 0.5:
        rgb = blur(rgb.astype(np.float32), u(0.3, 1.0) * size / 224)
    grain = rng.normal(0, u(0.002, 0.015), rgb.shape[:2])[..., None]
    rgb = rgb + grain + rng.normal(0, 0.004, rgb.shape)
    rgb = np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8)
    if rng.random() < 0.5:
        quality = int(rng.integers(55, 96))
        _, buf = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
        rgb = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
        info["jpeg_quality"] = quality

    lm2 = cam.project(head.landmarks_3d).astype(np.float32)
    col = np.clip(lm2[:, 0].astype(int), 0, cam.width - 1)
    row = np.clip(lm2[:, 1].astype(int), 0, cam.height - 1)
    inside = ((lm2[:, 0] >= 0) & (lm2[:, 0] < cam.width) & (lm2[:, 1] >= 0)
              & (lm2[:, 1] < cam.height))
    near = depth.copy()
    near[~mask] = np.inf
    near = cv2.erode(near.astype(np.float32), np.ones((3, 3), np.uint8))  # nearest of 3 x 3
    visible = inside & np.isfinite(near[row, col]) & (
        _view_depth(cam, head.landmarks_3d) <= near[row, col] + 0.015)
    info.update({"camera": kind, "crop": crop, "face_size_m": _face_box(head)[1]})
    return HeadSample(
        rgb=rgb, mask=mask, head_mask=head_mask,
        normal=np.where(mask[..., None], to_u8((n + 1) / 2), 0).astype(np.uint8),
        depth=np.where(mask, depth, 0).astype(np.float32),
        albedo=np.where(mask[..., None], np.round(albedo * 255), 0).astype(np.uint8),
        camera=cam, landmarks_2d=lm2, landmarks_visible=visible, head=head, light=info,
        seed=int(seed))


# ----------------------------------------------------------------------------------------------
# Throughput


def main(argv=None) -> int:
    import resource

    parser = argparse.ArgumentParser(prog="python -m avatar.synth.heads",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--bench", type=int, default=20, metavar="N",
                        help="heads to time (spec + mesh + render)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--levels", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    model = load_head_model()
    _topology(model, args.levels)
    from avatar.render import get_renderer

    get_renderer()
    setup = time.perf_counter() - t0
    stages = {"spec": 0.0, "mesh": 0.0, "render": 0.0}
    start = time.perf_counter()
    for i in range(args.bench):
        t = time.perf_counter()
        spec = sample_head(args.seed + i)
        stages["spec"] += time.perf_counter() - t
        t = time.perf_counter()
        head = head_mesh(spec, model, levels=args.levels)
        stages["mesh"] += time.perf_counter() - t
        t = time.perf_counter()
        render_head(head, args.seed + i, size=args.size)
        stages["render"] += time.perf_counter() - t
    total = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"{args.bench} heads in {total:.1f} s: {args.bench / total:.2f} samples/s "
          f"({total / args.bench:.2f} s each; setup {setup:.1f} s not counted; "
          f"{len(head.faces)} head faces, {args.size} px)")
    print("per sample: " + ", ".join(f"{k} {v / args.bench:.3f} s" for k, v in stages.items()))
    print(f"peak memory (max RSS): {peak:.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

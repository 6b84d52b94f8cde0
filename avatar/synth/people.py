"""Synthetic clothed people for training and evaluation, deterministic from an integer seed.

Three steps, each a pure function of its inputs:

* :func:`sample_person` (seed) -> :class:`PersonSpec`: Anny phenotypes (all ages, both genders,
  every body type, extremes included), a pose from one of :data:`POSE_FAMILIES` (rotations within
  the bounds the fit uses, :data:`avatar.fitting.body.FITTED_BONES`; random root yaw), garments
  (top, bottom, hair, shoes) with colours and a pattern each.
* :func:`clothed_mesh` (spec, model) -> :class:`ClothedPerson`: the posed naked Anny body and
  ONE watertight clothed surface around it. Garments are outward offsets of the body per vertex
  (tops, trousers, shoes, short hair), unioned with garment volumes (a skirt or dress spanning
  the legs below the hips, long hair hanging behind the head) and with fillers of the mouth and
  eye sockets (Anny's body surface is open into them: its mouth interior and eyeballs are
  separate meshes). The union's implicit function
  ``f = min(sd_body - offset, f_skirt, f_hair, ...)`` (negative inside; libigl signed distance with
  fast-winding-number signs, evaluated coarse-to-fine on a grid) is polygonised with marching
  cubes, the largest component kept, simplified when large and checked with
  :func:`avatar.stages.verify.mesh_checks`.
* :func:`render_sample` (person, seed) -> :class:`Sample`: an RGB photo-like render (random
  lights, deferred shading, composited over a random backdrop), mask, world normal map, depth,
  camera, and the ground truth (mesh, Anny parameters, 2D/3D keypoints). The unlit passes are
  pyrender's, through :mod:`avatar.render` (orthographic) or its OpenGL context (perspective).

Known limits: garments are offsets and simple volumes, without folds, wrinkles or gravity
(skirts are not drawn on sitting people, whose thighs they would wrap like a slab); colours are
per vertex of a ~1 cm mesh, so hems, hairlines and patterns are jagged at that scale; the face
is Anny's at ~1 cm resolution.

:func:`occupancy_samples` labels 3D points inside/outside a mesh by winding number, for implicit
function training. ``python -m avatar.synth.people --bench 20`` prints the throughput.

Frames: world (metres, +Y up, the body faces +Z before its root yaw; see :mod:`avatar.geometry.frames`).
Rotations in a spec are rotation vectors about anny axes (x: the body's left, y: its back,
z: up), Anny's 'local-ref' parameterisation, as :mod:`avatar.fitting.body` uses.
"""

from __future__ import annotations

import argparse
import functools
import logging
import math
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch

from avatar.body.model import PHENOTYPES, BodyModel
from avatar.errors import MeshError
from avatar.fitting.body import FITTED_BONES
from avatar.geometry.camera import Camera
from avatar.geometry.grid import grid_surface, simplify as _simplify
from avatar.synth.common import (GARMENT_COLOURS, HAIR_COLOURS, SKIN_TONES, SynthCamera, backdrop,
                                 blur, noise_field, ortho_depth, pick_colour,
                                 sample_phenotypes)

log = logging.getLogger(__name__)

#: Pose families :func:`sample_person` draws from.
POSE_FAMILIES = ("standing", "walking", "arms_raised", "sitting", "bending")
#: Region labels of the clothed surface (index = label value).
REGIONS = ("skin", "top", "bottom", "shoes", "hair", "eyes", "lips", "brows")
SKIN, TOP, BOTTOM, SHOES, HAIR, EYES, LIPS, BROWS = range(len(REGIONS))
TOPS = ("none", "tight", "loose", "dress")
BOTTOMS = ("trousers", "shorts", "skirt", "none")
HAIRS = ("none", "short", "long")
SHOE_KINDS = ("barefoot", "shoes", "boots")
PATTERNS = ("plain", "stripes", "checks")

# Body parts of the template (from each vertex's main bone).
_TORSO, _HEAD, _ARM, _HAND, _LEG, _FOOT = range(6)

_TROUSER_COLOURS = np.array([
    (30, 30, 32), (60, 90, 140), (45, 60, 95), (120, 150, 190), (128, 128, 128),
    (180, 160, 120), (100, 105, 60), (110, 75, 50), (30, 40, 80), (210, 190, 160)], float)


# ----------------------------------------------------------------------------------------------
# Specifications


@dataclass(frozen=True)
class Garment:
    """One garment (or hair, or shoes) of a :class:`PersonSpec`.

    Lengths are in the template's body coordinates (see :func:`garment_template`), offsets in metres
    for a 1.7 m adult (scaled with the body).

    Attributes:
        kind: one of :data:`TOPS`, :data:`BOTTOMS`, :data:`HAIRS` or :data:`SHOE_KINDS`.
        length: top: sleeve end along the arm (0 shoulder, 0.5 elbow, 1 wrist); trousers/shorts/
            skirt/dress: hem along the leg (0 hip joint, 0.5 knee, 1 ankle); long hair: metres
            below the head; shoes: top of the shoe along the leg (boots lower).
        hem: top: lower edge in torso height (0 hip joints, 1 shoulders); bottom: waist height.
        offset: distance of the garment surface from the skin, metres.
        flare: extra offset growing towards the hem (loose tops and trousers), or the skirt's
            widening from waist to hem, metres.
        neckline: depth of the neckline below the shoulders, metres (tops).
        colour, colour2: sRGB (r, g, b) 0..255; colour2 is the pattern's second colour.
        pattern: one of :data:`PATTERNS`; pattern_scale: stripe/check width, metres (>= 2 cm:
            finer patterns alias on the ~1 cm faces of the clothed surface).
    """

    kind: str
    length: float = 0.0
    hem: float = 0.0
    offset: float = 0.0
    flare: float = 0.0
    neckline: float = 0.0
    colour: tuple = (128, 128, 128)
    colour2: tuple = (128, 128, 128)
    pattern: str = "plain"
    pattern_scale: float = 0.03


@dataclass(frozen=True)
class PersonSpec:
    """Everything that defines a synthetic person, drawn by :func:`sample_person`.

    Attributes:
        seed: the seed it was drawn from.
        phenotypes: 6 values in [0, 1], :data:`avatar.body.model.PHENOTYPES` order.
        pose_family: one of :data:`POSE_FAMILIES`.
        pose: ((bone, (rx, ry, rz)), ...) rotation vectors, radians, anny axes; "root" first,
            then bones of :data:`~avatar.fitting.body.FITTED_BONES` (within their bounds).
        top, bottom, hair, shoes: :class:`Garment`.
        skin: sRGB skin colour; eye, lip colours derive from it.
    """

    seed: int
    phenotypes: tuple
    pose_family: str
    pose: tuple
    top: Garment
    bottom: Garment
    hair: Garment
    shoes: Garment
    skin: tuple

    @property
    def pose_dict(self) -> dict:
        """bone -> (3,) rotation vector (list), radians, anny axes."""
        return {b: list(rv) for b, rv in self.pose}

    @property
    def phenotype_dict(self) -> dict:
        return {n: float(v) for n, v in zip(PHENOTYPES, self.phenotypes)}

    def summary(self) -> str:
        """A short text, e.g. ``'walking, loose top, trousers, long hair'``."""
        top = self.top.kind if self.top.kind == "dress" else f"{self.top.kind} top"
        bottom = "" if self.bottom.kind == "none" else f", {self.bottom.kind}"
        return f"{self.pose_family}, {top}{bottom}, {self.hair.kind} hair, {self.shoes.kind}"

    def to_json(self) -> dict:
        """A JSON-serialisable dict of the spec."""
        d = asdict(self)
        d["pose"] = self.pose_dict
        d["phenotypes"] = self.phenotype_dict
        return d


def _pattern(rng, p_plain=0.6):
    r = rng.random()
    if r < p_plain:
        return "plain"
    return "stripes" if r < p_plain + (1 - p_plain) * 0.6 else "checks"


def _mirror(rv):
    """Rotation vector of the mirrored (left <-> right) joint: reflection across anny x."""
    return (rv[0], -rv[1], -rv[2])


def _sample_pose(rng, family: str) -> tuple:
    """Rotation vectors per bone (anny axes) for a family; see the module docstring."""
    u = rng.uniform
    p: dict[str, tuple] = {}

    def small(scale):
        return tuple(u(-scale, scale, 3))

    for b in ("spine04", "spine02"):
        p[b] = small(0.08)
    p["neck01"] = (u(-0.15, 0.15), u(-0.1, 0.1), u(-0.2, 0.2))
    p["head"] = (u(-0.2, 0.2), u(-0.15, 0.15), u(-0.35, 0.35))
    for s in ("L", "R"):
        p[f"clavicle.{s}"] = small(0.1)
        p[f"foot.{s}"] = (u(-0.2, 0.2), u(-0.1, 0.1), u(-0.15, 0.15))
    arm = {}
    leg = {}
    pitch = 0.0
    if family == "standing":
        for s in ("L", "R"):
            arm[s] = ((u(-0.35, 0.25), u(0.05, 0.6), u(-0.2, 0.2)), (u(-0.7, 0.0), 0.0, 0.0))
            leg[s] = ((u(-0.15, 0.1), u(-0.15, 0.03), u(-0.15, 0.15)), u(0.0, 0.15))
    elif family == "walking":
        phase = rng.choice((-1.0, 1.0)) * u(0.6, 1.0)
        stride = u(0.2, 0.5)
        front, back = ("L", "R") if phase > 0 else ("R", "L")
        leg[front] = ((-stride * abs(phase), u(-0.08, 0.03), u(-0.1, 0.1)), u(0.0, 0.25))
        leg[back] = ((stride * abs(phase) * 0.8, u(-0.08, 0.03), u(-0.1, 0.1)), u(0.2, 0.6))
        swing = stride * 0.9 * abs(phase)
        arm[front] = ((swing, u(0.15, 0.5), 0.0), (u(-0.4, -0.05), 0.0, 0.0))
        arm[back] = ((-swing, u(0.15, 0.5), 0.0), (u(-0.7, -0.2), 0.0, 0.0))
        p["spine02"] = (u(-0.05, 0.08), u(-0.05, 0.05), 0.15 * phase)
    elif family == "arms_raised":
        mode = rng.integers(4)
        for s in ("L", "R"):
            if mode == 0 or (mode == 1 and s == "L") or (mode == 2 and s == "R"):  # up / sideways
                arm[s] = ((u(-0.5, 0.3), -u(0.7, 2.1), u(-0.3, 0.3)), (u(-1.4, 0.0), 0.0, 0.0))
            elif mode == 3:  # reaching forward
                arm[s] = ((-u(0.8, 1.6), u(-0.3, 0.4), u(-0.3, 0.3)), (u(-0.8, 0.0), 0.0, 0.0))
            else:
                arm[s] = ((u(-0.3, 0.2), u(0.1, 0.6), 0.0), (u(-0.6, 0.0), 0.0, 0.0))
            leg[s] = ((u(-0.15, 0.1), u(-0.2, 0.03), u(-0.15, 0.15)), u(0.0, 0.2))
    elif family == "sitting":
        for s in ("L", "R"):
            leg[s] = ((-u(1.1, 1.7), u(-0.2, 0.1), u(-0.2, 0.2)), u(1.1, 1.8))
            arm[s] = ((-u(0.2, 0.7), u(0.15, 0.5), u(-0.2, 0.2)), (-u(0.4, 1.2), 0.0, 0.0))
        p["spine02"] = (u(0.0, 0.2), u(-0.05, 0.05), u(-0.1, 0.1))
    elif family == "bending":
        pitch = u(0.3, 0.9)
        bend = u(0.05, 0.4)
        p["spine04"] = (bend, u(-0.05, 0.05), u(-0.1, 0.1))
        p["spine02"] = (u(0.05, 0.4), u(-0.05, 0.05), u(-0.1, 0.1))
        p["neck01"] = (-u(0.0, 0.3), u(-0.05, 0.05), u(-0.15, 0.15))
        for s in ("L", "R"):
            hang = -(pitch + bend) * u(0.4, 1.0)
            arm[s] = ((hang, u(0.1, 0.5), u(-0.2, 0.2)), (u(-0.8, 0.0), 0.0, 0.0))
            leg[s] = ((-pitch * u(0.75, 1.0), u(-0.12, 0.03), u(-0.1, 0.1)), u(0.0, 0.35))
    else:
        raise ValueError(f"unknown pose family {family!r}; known: {', '.join(POSE_FAMILIES)}")
    for s in ("L", "R"):
        (ua, la), (ul, knee) = arm[s], leg[s]
        if s == "R":  # values above are written for the left side
            ua, la, ul = _mirror(ua), _mirror(la), _mirror(ul)
        p[f"upperarm01.{s}"], p[f"lowerarm01.{s}"] = ua, la
        p[f"upperleg01.{s}"], p[f"lowerleg01.{s}"] = ul, (knee, 0.0, 0.0)
    # Root: a random yaw about the vertical (mostly facing the camera), after the family's pitch.
    r = rng.random()
    yaw = u(-0.8, 0.8) if r < 0.6 else (u(-1.75, 1.75) if r < 0.85 else u(-math.pi, math.pi))
    from scipy.spatial.transform import Rotation

    root = (Rotation.from_rotvec([0, 0, yaw]) * Rotation.from_rotvec([pitch, 0, 0])).as_rotvec()
    pose = [("root", tuple(float(x) for x in root))]
    for bone, (limit, _) in FITTED_BONES.items():
        rv = np.clip(np.asarray(p.get(bone, (0.0, 0.0, 0.0)), float), -0.97 * limit, 0.97 * limit)
        pose.append((bone, tuple(float(x) for x in rv)))
    return tuple(pose)


def sample_person(seed: int) -> PersonSpec:
    """Draw a person: phenotypes, pose, garments, colours. Deterministic for ``seed``."""
    rng = np.random.default_rng([int(seed), 0x5E17])
    u = rng.uniform
    phen = sample_phenotypes(rng)
    female = phen[0]
    family = str(rng.choice(POSE_FAMILIES, p=(0.35, 0.2, 0.2, 0.1, 0.15)))
    pose = _sample_pose(rng, family)

    # Top.
    # Sitting people wear no skirts or dresses: the skirt volume (a sheet between the legs)
    # would make a slab over horizontal thighs instead of draping from the knees.
    sitting = family == "sitting"
    w = np.array([0.07 + 0.08 * (1 - female), 0.4, 0.35, 0.0 if sitting else 0.03 + 0.3 * female])
    top_kind = str(rng.choice(TOPS, p=w / w.sum()))
    r = rng.random()
    sleeve = u(0.0, 0.05) if r < 0.2 else (u(0.18, 0.32) if r < 0.55 else (
        u(0.45, 0.6) if r < 0.65 else u(0.9, 1.0)))
    c1 = pick_colour(rng, GARMENT_COLOURS)
    c2 = pick_colour(rng, GARMENT_COLOURS)
    pattern = _pattern(rng)
    if top_kind == "none":
        top = Garment("none")
    else:
        loose = top_kind == "loose" or (top_kind == "dress" and rng.random() < 0.4)
        top = Garment(top_kind, length=sleeve,
                      hem=u(-0.25, -0.05) if top_kind != "dress" else -0.3,
                      offset=u(0.015, 0.03) if loose else u(0.004, 0.012),
                      flare=u(0.01, 0.04) if loose else 0.0,
                      neckline=u(0.0, 0.12), colour=c1, colour2=c2, pattern=pattern,
                      pattern_scale=u(0.025, 0.07))

    # Bottom.
    if top_kind == "dress":
        bottom_kind = "none"
    else:
        w = np.array([0.55, 0.2, 0.0 if sitting else 0.02 + 0.35 * female])
        bottom_kind = str(rng.choice(BOTTOMS[:3], p=w / w.sum()))
    b1 = pick_colour(rng, _TROUSER_COLOURS if bottom_kind == "trousers" else GARMENT_COLOURS)
    b2 = pick_colour(rng, GARMENT_COLOURS)
    bpattern = _pattern(rng, 0.85 if bottom_kind == "trousers" else 0.6)
    skirt_length = u(0.3, 0.95)
    if bottom_kind == "trousers":
        loose = rng.random() < 0.4
        bottom = Garment("trousers", length=u(0.9, 0.97), hem=u(0.12, 0.3),
                         offset=u(0.012, 0.025) if loose else u(0.005, 0.012),
                         flare=u(0.005, 0.03) if loose else 0.0,
                         colour=b1, colour2=b2, pattern=bpattern, pattern_scale=u(0.02, 0.045))
    elif bottom_kind == "shorts":
        bottom = Garment("shorts", length=u(0.15, 0.45), hem=u(0.12, 0.3), offset=u(0.008, 0.02),
                         flare=u(0.0, 0.02), colour=b1, colour2=b2, pattern=bpattern,
                         pattern_scale=u(0.02, 0.045))
    elif bottom_kind == "skirt":
        bottom = Garment("skirt", length=skirt_length, hem=u(0.15, 0.3), offset=0.006,
                         flare=u(0.01, 0.03) + 0.12 * skirt_length * u(0.3, 1.0), colour=b1,
                         colour2=b2, pattern=bpattern, pattern_scale=u(0.025, 0.06))
    else:  # the dress's skirt, in the top's colours
        bottom = Garment("none", length=skirt_length, hem=0.2, offset=0.006,
                         flare=u(0.01, 0.03) + 0.12 * skirt_length * u(0.3, 1.0))

    # Hair, shoes, skin.
    age = phen[1]
    w = np.array([0.03 + 0.15 * (1 - female) * (age > 0.7), 0.6 - 0.3 * female, 0.1 + 0.5 * female])
    hair_kind = str(rng.choice(HAIRS, p=w / w.sum()))
    grey = age > 0.85 and rng.random() < 0.6
    hair_colour = pick_colour(rng, HAIR_COLOURS[6:] if grey else HAIR_COLOURS[:6], 8)
    hair = Garment(hair_kind, length=u(0.12, 0.35) if hair_kind == "long" else 0.0,
                   offset={"none": 0.0, "short": u(0.004, 0.02), "long": u(0.01, 0.025)}[hair_kind],
                   colour=hair_colour, colour2=hair_colour)
    shoe_kind = str(rng.choice(SHOE_KINDS, p=(0.07, 0.73, 0.2)))
    shoe_colour = pick_colour(rng, GARMENT_COLOURS[:12])
    sole = pick_colour(rng, GARMENT_COLOURS[:4], 6)
    top_of_shoe = {"barefoot": 2.0, "shoes": 0.96, "boots": u(0.65, 0.85)}[shoe_kind]
    shoes = Garment(shoe_kind, length=top_of_shoe,
                    offset=u(0.008, 0.015) if shoe_kind != "barefoot" else 0.0,
                    colour=shoe_colour, colour2=sole, pattern="plain")
    skin = pick_colour(rng, SKIN_TONES, 6)
    return PersonSpec(seed=int(seed), phenotypes=phen, pose_family=family, pose=pose, top=top,
                      bottom=bottom, hair=hair, shoes=shoes, skin=skin)


# ----------------------------------------------------------------------------------------------
# Template body coordinates (per model, computed once)


@dataclass(frozen=True, eq=False)
class GarmentTemplate:
    rest: np.ndarray          # (V, 3) rest vertices of the mean body (world)
    part: np.ndarray          # (V,) body part (_TORSO, ...)
    arm: np.ndarray           # (V,) position along the arm (0 shoulder .. 1 wrist; hands 1.2)
    leg: np.ndarray           # (V,) position along the leg (0 hip .. 1 ankle; feet 1.1)
    height: np.ndarray        # (V,) torso height (0 hip joints .. 1 shoulders)
    face: np.ndarray          # (V,) uint8 region for face features (SKIN / EYES / LIPS / BROWS)
    ears: np.ndarray          # (3,) midpoint of the ears
    sole_y: float             # rest height below which a foot point is on the sole
    front_z: float            # rest depth of the torso's mid-plane
    smooth: object            # (V, V) sparse row-stochastic neighbour averaging
    height_m: float           # head-to-ankle joint height of the mean body
    shoulder_y: float
    mouth_local: np.ndarray   # (3,) centre of the mouth pocket in the head bone's frame
    eye_distance: float       # between the eye bones of the mean body


def _polyline_param(points, nodes):
    """Position of points (N, 3) along a 2-segment polyline: 0, 0.5, 1 at its 3 nodes."""
    best_d = np.full(len(points), np.inf)
    best_t = np.zeros(len(points))
    for k in range(2):
        a, b = nodes[k], nodes[k + 1]
        ab = b - a
        t = np.clip((points - a) @ ab / (ab @ ab), 0.0, 1.0)
        d = np.linalg.norm(points - (a + t[:, None] * ab), axis=1)
        better = d < best_d
        best_d[better] = d[better]
        best_t[better] = 0.5 * (k + t[better])
    return best_t


@functools.lru_cache(maxsize=4)
def garment_template(model: BodyModel) -> GarmentTemplate:
    """The body model's rest-pose template with the coordinates garments are placed in (height,
    along the arms and legs, body parts), computed once per model."""
    import scipy.sparse

    with torch.no_grad():
        out = model(torch.full((1, len(PHENOTYPES)), 0.5), model.identity_pose())
    rest = out.vertices[0].numpy().astype(np.float64)
    joints = out.rest_bone_transforms[0, :, :3, 3].numpy().astype(np.float64)
    kp = dict(zip(model.keypoint_labels, out.keypoints[0].numpy().astype(np.float64)))
    names = [model.bone_labels[b] for b in model.vertex_bone]
    part = np.full(len(rest), _TORSO)
    for prefix, code in (("neck", _HEAD), ("head", _HEAD), ("eye", _HEAD), ("upperarm", _ARM),
                         ("lowerarm", _ARM), ("wrist", _HAND), ("finger", _HAND),
                         ("metacarpal", _HAND), ("upperleg", _LEG), ("lowerleg", _LEG),
                         ("pelvis", _LEG), ("foot", _FOOT), ("toe", _FOOT)):
        part[[n.startswith(prefix) for n in names]] = code
    left = rest[:, 0] > 0
    j = lambda name: joints[model.bone(name)]  # noqa: E731
    arm = np.zeros(len(rest))
    leg = np.zeros(len(rest))
    for s, side in (("L", left), ("R", ~left)):
        sel = side & (part == _ARM)
        arm[sel] = _polyline_param(rest[sel], [j(f"upperarm01.{s}"), j(f"lowerarm01.{s}"),
                                               j(f"wrist.{s}")])
        sel = side & (part == _LEG)
        leg[sel] = _polyline_param(rest[sel], [j(f"upperleg01.{s}"), j(f"lowerleg01.{s}"),
                                               j(f"foot.{s}")])
    arm[part == _HAND] = 1.2
    leg[part == _FOOT] = 1.1
    hip_y = 0.5 * (j("upperleg01.L")[1] + j("upperleg01.R")[1])
    shoulder_y = 0.5 * (j("upperarm01.L")[1] + j("upperarm01.R")[1])
    height = (rest[:, 1] - hip_y) / (shoulder_y - hip_y)
    # Hairline: higher at the forehead than at the nape.
    ears = 0.5 * (kp["left_ear"] + kp["right_ear"])
    yr, zr = rest[:, 1] - ears[1], rest[:, 2] - ears[2]
    line = np.where(zr > 0, 0.035 + 0.45 * zr, 0.035 + 0.85 * zr)
    scalp = (part == _HEAD) & (yr > line)  # (brows stay below the hairline; see _scalp)
    # Face features (eyes, brows, lips) on the front of the head.
    face = np.zeros(len(rest), np.uint8)
    head_front = (part == _HEAD) & (zr > 0.04)
    for eye in ("left_eye", "right_eye"):
        e = kp[eye]
        d = rest - e
        face[head_front & (np.hypot(d[:, 0] / 1.3, d[:, 1]) < 0.0085) & (d[:, 2] > -0.02)] = EYES
        brow = (np.abs(d[:, 0]) < 0.022) & (d[:, 1] > 0.014) & (d[:, 1] < 0.022) & (d[:, 2] > -0.03)
        face[head_front & brow & ~scalp] = BROWS
    nose = kp["nose"]
    mouth = np.array([0.0, nose[1] - 0.034, nose[2] - 0.012])
    d = rest - mouth
    lips = ((d[:, 0] / 0.024) ** 2 + (d[:, 1] / 0.008) ** 2 < 1) & (d[:, 2] > -0.03)
    face[head_front & lips] = LIPS
    f = model.faces
    e = np.concatenate((f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]))
    e = np.concatenate((e, e[:, ::-1]))
    adj = scipy.sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])),
                                  shape=(len(rest), len(rest))).tocsr()
    adj.data[:] = 1.0
    smooth = scipy.sparse.diags(1.0 / np.asarray(adj.sum(axis=1)).ravel()) @ adj
    ankle_y = 0.5 * (j("foot.L")[1] + j("foot.R")[1])
    # Anny's body surface is open into the mouth and the eye sockets (its mouth interior and
    # eyeballs are separate meshes): clothed_mesh fills them with an ellipsoid and two spheres.
    # The mouth pocket of the mean body (measured on its signed distance) is ~7 x 8 x 10 cm,
    # centred 3.3 cm below the nose tip and 5.7 cm behind it.
    head = out.bone_transforms[0, model.bone("head")].numpy().astype(np.float64)
    mouth = np.array([0.0, kp["nose"][1] - 0.033, kp["nose"][2] - 0.057])
    eyes = out.bone_transforms[0, [model.bone("eye.L"), model.bone("eye.R")], :3, 3].numpy()
    return GarmentTemplate(rest=rest, part=part, arm=arm, leg=leg, height=height, face=face,
                     ears=ears, sole_y=float(rest[part == _FOOT, 1].min() + 0.018),
                     front_z=float(rest[part == _TORSO, 2].mean()),
                     smooth=smooth.tocsr(), height_m=float(j("head")[1] - ankle_y),
                     shoulder_y=float(shoulder_y),
                     mouth_local=head[:3, :3].T @ (mouth - head[:3, 3]),
                     eye_distance=float(np.linalg.norm(eyes[0] - eyes[1])))


# ----------------------------------------------------------------------------------------------
# The clothed surface


@dataclass(frozen=True, eq=False)  # arrays inside: compare by identity
class ClothedPerson:
    """A posed Anny body and its clothed surface (world frame, metres).

    Attributes:
        spec: the :class:`PersonSpec`.
        vertices: (N, 3) float32 clothed surface; faces: (M, 3) int64 (one watertight,
            edge-manifold component, outward normals).
        colors: (N, 3) uint8 sRGB albedo per vertex; labels: (N,) uint8 :data:`REGIONS` index.
        body_vertices: (V, 3) float32 the naked posed body; body_faces: (F, 3) int64.
        offsets: (V,) float32 metres, the garment offset of each body vertex.
        keypoints_3d: (K, 3) float32 the body's keypoints (``keypoint_labels`` order).
        keypoint_labels: K names (COCO 17 + 6 foot points).
        bone_transforms: (J, 4, 4) float32 bone-local -> world of the posed bones.
        checks: :func:`avatar.stages.verify.mesh_checks` of the clothed surface.
        grid_spacing: metres per voxel of the grid the surface was extracted from.
        seconds: wall time per stage.
    """

    spec: PersonSpec
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    labels: np.ndarray
    body_vertices: np.ndarray
    body_faces: np.ndarray
    offsets: np.ndarray
    keypoints_3d: np.ndarray
    keypoint_labels: tuple
    bone_transforms: np.ndarray
    checks: dict
    grid_spacing: float
    seconds: dict = field(default_factory=dict)


def pose_tensor(spec: PersonSpec, model: BodyModel) -> torch.Tensor:
    """(1, J, 4, 4) float32 'local-ref' pose of a spec (rotations from its rotation vectors)."""
    return model.pose_from_rotvecs(spec.pose)


def _regions(spec: PersonSpec, tpl: GarmentTemplate, part, h, s, t, rest, face):
    """Garment offset (metres, for a 1.7 m adult) and region label of body points.

    Args:
        part: (N,) body part; h, s, t: (N,) torso height, arm and leg positions; rest: (N, 3)
            template rest positions; face: (N,) face-feature labels (0: none). These are the
            template's per-vertex values, or their interpolation at points of the surface.
    """
    n = len(part)
    off = np.zeros(n)
    label = np.zeros(n, np.uint8)
    trunk = (part == _TORSO) | (part == _LEG)
    off[part == _HAND] = 0.003  # keeps fingers thicker than a voxel
    # Bottom first, the top goes over it.
    b = spec.bottom
    if b.kind in ("trousers", "shorts"):
        region = trunk & (h <= b.hem) & ((part != _LEG) | (t <= b.length))
        off[region] = b.offset + b.flare * np.clip(t[region], 0, 1)
        label[region] = BOTTOM
    elif b.kind == "skirt" or spec.top.kind == "dress":
        region = trunk & (h <= b.hem) & ((part != _LEG) | (t <= 0.25))  # waistband and hips
        off[region] = 0.006
        label[region] = TOP if spec.top.kind == "dress" else BOTTOM
    g = spec.top
    if g.kind != "none":
        scoop = g.neckline * np.clip(1.0 - (rest[:, 0] / 0.11) ** 2, 0, 1)  # U-shaped
        neck = (part == _TORSO) & (rest[:, 2] > tpl.front_z) & (
            rest[:, 1] > tpl.shoulder_y + 0.07 - scoop)
        body_part = trunk & (h >= g.hem) & ~neck
        sleeve = (part == _ARM) & (s <= g.length)
        top_off = np.where(body_part, g.offset + g.flare * np.clip((0.9 - h) / 0.9, 0, 1), 0.0)
        top_off = np.where(sleeve, 0.8 * g.offset + g.flare * 0.6 * s, top_off)
        region = body_part | sleeve
        under = region & (label == BOTTOM)  # an untucked top over the bottom's waist
        below = off.copy()
        off[region] = top_off[region]
        off[under] = np.maximum(top_off[under], below[under] + 0.004)
        label[region] = TOP
    sh = spec.shoes
    if sh.kind != "barefoot":
        region = (part == _FOOT) | ((part == _LEG) & (t >= sh.length))
        sole = rest[region, 1] < tpl.sole_y
        off[region] = np.maximum(off[region], sh.offset) + 0.008 * sole
        label[region] = SHOES
    if spec.hair.kind != "none":
        scalp = _scalp(tpl, part, rest)
        off[scalp] = spec.hair.offset
        label[scalp] = HAIR
    features = (face > 0) & (label == SKIN)
    label[features] = face[features]
    return off, label


def _scalp(tpl: GarmentTemplate, part, rest):
    """(N,) bool: head points above the hairline (higher at the forehead than at the nape)."""
    yr, zr = rest[:, 1] - tpl.ears[1], rest[:, 2] - tpl.ears[2]
    line = np.where(zr > 0, 0.035 + 0.45 * zr, 0.035 + 0.85 * zr)
    return (part == _HEAD) & (yr > line)


def garment_fields(spec: PersonSpec, tpl: GarmentTemplate, k: float):
    """Per body vertex: outward offset (metres, scaled by ``k``, hems softened) and label."""
    off, label = _regions(spec, tpl, tpl.part, tpl.height, tpl.arm, tpl.leg, tpl.rest, tpl.face)
    off = off * k
    for _ in range(3):  # soften the hems
        off = 0.5 * off + 0.5 * (tpl.smooth @ off)
    return off, label


def _round_cone(p, a, b, r1, r2):
    """Signed distance (N,) of points (N, 3) to a round cone (spheres r1 at a, r2 at b)."""
    ba = b - a
    l2 = ba @ ba
    rr = r1 - r2
    a2 = l2 - rr * rr
    il2 = 1.0 / l2
    pa = p - a
    y = pa @ ba
    z = y - l2
    x2 = np.sum((pa * l2 - y[:, None] * ba) ** 2, axis=1)
    y2 = y * y * l2
    z2 = z * z * l2
    kk = np.sign(rr) * rr * rr * x2
    d_cap_b = np.sqrt(x2 + z2) * il2 - r2
    d_cap_a = np.sqrt(x2 + y2) * il2 - r1
    d_side = (np.sqrt(x2 * a2 * il2) + y * rr) * il2 - r1
    return np.where(np.sign(z) * a2 * z2 > kk, d_cap_b, np.where(np.sign(y) * a2 * y2 < kk,
                                                                   d_cap_a, d_side))


class _Volume:
    """An analytic garment volume: ``value(points)`` (negative inside) within a box."""

    lo: np.ndarray
    hi: np.ndarray
    label: int

    def value(self, p: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def evaluate(self, p: np.ndarray) -> np.ndarray:
        out = np.full(len(p), np.inf)
        inside = np.all((p >= self.lo) & (p <= self.hi), axis=1)
        if inside.any():
            out[inside] = self.value(p[inside])
        return out


def _leg_point(joints: dict, side: str, t: float) -> np.ndarray:
    """Point along a leg's axis: t = 0 hip joint, 0.5 knee, 1 ankle (extrapolated past 1)."""
    hip, knee, ankle = (joints[f"{b}.{side}"] for b in ("upperleg01", "lowerleg01", "foot"))
    if t <= 0.5:
        return hip + 2 * t * (knee - hip)
    return knee + (2 * t - 1) * (ankle - knee)


def _skirt_sheet(joints: dict, waist: float, hem_t: float, k: float):
    """Rows (left, right, t) of the sheet between the legs, its vertices, faces, and its up."""
    mid_hip = 0.5 * (joints["upperleg01.L"] + joints["upperleg01.R"])
    up = joints["spine03"] - mid_hip
    up /= np.linalg.norm(up)
    rise = waist * 0.43 * k
    rows = [(joints["upperleg01.L"] + up * rise, joints["upperleg01.R"] + up * rise, 0.0)]
    rows += [(_leg_point(joints, "L", t), _leg_point(joints, "R", t), t)
             for t in np.linspace(0.0, hem_t + 0.12, 12)]
    verts = np.asarray([v for left, right, _ in rows for v in (left, right)])
    faces = []
    for i in range(len(rows) - 1):
        a, b, c, d = 2 * i, 2 * i + 1, 2 * i + 2, 2 * i + 3
        faces += [(a, b, d), (a, d, c)]
    return rows, verts, np.asarray(faces, np.int64), up


def _hip_radius(joints: dict, hips: np.ndarray, waist: float, hem_t: float, k: float) -> float:
    """How far the hips and buttocks reach from the skirt's sheet (on an unposed body)."""
    import igl

    if not len(hips):
        return 0.09 * k
    _, verts, faces, _ = _skirt_sheet(joints, waist, hem_t, k)
    d2, _, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(hips, np.float64), verts, faces)
    return float(np.percentile(np.sqrt(d2), 97)) + 0.008 * k


class _Skirt(_Volume):
    """A skirt: points within a radius (growing to the hem) of a sheet spanning the two legs,
    between a plane at the waist and a plane at the hem."""

    def __init__(self, joints: dict, waist: float, hem_t: float, flare: float, k: float,
                 label: int, r_hip: float):
        rows, self.verts, self.faces, self.up = _skirt_sheet(joints, waist, hem_t, k)
        radii = []
        for i, (_, _, t) in enumerate(rows):
            # Narrow at the waist (inside the body), the hips' width at the hip joints, then
            # widening to the hem.
            r = 0.6 * r_hip if i == 0 else (
                r_hip + flare * k * np.clip(t / max(hem_t, 1e-3), 0, 1) ** 0.8)
            radii += [r, r]
        self.radii = np.asarray(radii)
        self.waist_point = 0.5 * (self.verts[0] + self.verts[1])
        hem_l, hem_r = _leg_point(joints, "L", hem_t), _leg_point(joints, "R", hem_t)
        down = (_leg_point(joints, "L", hem_t + 0.05) - hem_l) + (
            _leg_point(joints, "R", hem_t + 0.05) - hem_r)
        self.hem_point = 0.5 * (hem_l + hem_r)
        self.down = down / max(np.linalg.norm(down), 1e-9)
        # Pattern coordinates of the sheet's vertices: across (left +), down the legs.
        self.pattern_uv = np.asarray([(sign * 0.5 * np.linalg.norm(left - right), -0.8 * k * t)
                                      for left, right, t in rows for sign in (1.0, -1.0)])
        pad = self.radii.max() + 0.02
        self.lo = self.verts.min(axis=0) - pad
        self.hi = self.verts.max(axis=0) + pad
        self.label = label

    def pattern_coords(self, p):
        """(N, 3) coordinates for the garment pattern on the skirt: across the sheet, down
        the legs, and the signed distance through the sheet (front +)."""
        import igl

        _, face, closest = igl.point_mesh_squared_distance(p, self.verts, self.faces)
        tri = self.verts[self.faces[face]]
        bary = _barycentric3(closest, tri)
        uv = np.einsum("ij,ijk->ik", bary, self.pattern_uv[self.faces[face]])
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        depth = np.einsum("ij,ij->i", p - closest, normal)
        return np.column_stack((uv, depth))

    def value(self, p):
        import igl

        d2, face, closest = igl.point_mesh_squared_distance(p, self.verts, self.faces)
        tri = self.verts[self.faces[face]]
        bary = _barycentric3(closest, tri)
        r = np.einsum("ij,ij->i", bary, self.radii[self.faces[face]])
        f = np.sqrt(d2) - r
        f = np.maximum(f, (p - self.waist_point) @ self.up)
        return np.maximum(f, (p - self.hem_point) @ self.down)


class _LongHair(_Volume):
    """Long hair: a flattened round cone hanging from behind the head, behind the ears' plane."""

    def __init__(self, kp: dict, length: float, k: float):
        centre = 0.5 * (kp["left_ear"] + kp["right_ear"])
        lateral = kp["left_ear"] - kp["right_ear"]
        lateral /= np.linalg.norm(lateral)
        fwd = kp["nose"] - centre
        fwd -= (fwd @ lateral) * lateral
        fwd /= np.linalg.norm(fwd)
        up = np.cross(fwd, lateral)
        self.a = centre - 0.025 * k * fwd + 0.015 * k * up
        down = -0.75 * np.array([0.0, 1.0, 0.0]) - 0.25 * up
        down /= np.linalg.norm(down)
        self.b = self.a + length * k * down - 0.02 * k * fwd
        self.r1, self.r2 = 0.088 * k, 0.06 * k
        self.fwd, self.centre = fwd, centre
        self.flatten = 1.0 / 0.65
        pad = self.r1 + 0.02
        self.lo = np.minimum(self.a, self.b) - pad
        self.hi = np.maximum(self.a, self.b) + pad
        self.label = HAIR

    def value(self, p):
        q = p + (self.flatten - 1.0) * ((p - self.a) @ self.fwd)[:, None] * self.fwd
        f = _round_cone(q, self.a, self.b, self.r1, self.r2) / self.flatten
        return np.maximum(f, (p - self.centre) @ self.fwd - 0.01)


class _Mouth(_Volume):
    """An ellipsoid filling the mouth pocket (semi-axes along the head bone's axes)."""

    def __init__(self, centre: np.ndarray, rotation: np.ndarray, axes: np.ndarray):
        self.centre, self.rotation, self.axes = centre, rotation, axes
        self.lo = centre - axes.max() - 0.01
        self.hi = centre + axes.max() + 0.01
        self.label = LIPS

    def value(self, p):
        q = (p - self.centre) @ self.rotation / self.axes
        return (np.linalg.norm(q, axis=1) - 1.0) * self.axes.min()


class _Eyes(_Volume):
    """Eyeballs: Anny's body surface has open eye sockets (its eyeballs are separate meshes)."""

    def __init__(self, centres: np.ndarray, radius: float, forward: np.ndarray):
        self.centres, self.radius, self.forward = centres, radius, forward
        self.lo = centres.min(axis=0) - radius - 0.01
        self.hi = centres.max(axis=0) + radius + 0.01
        self.label = EYES

    def value(self, p):
        d = np.linalg.norm(p[:, None, :] - self.centres[None], axis=2)
        return d.min(axis=1) - self.radius

    def iris(self, p):
        """(N,) bool: points of the eyeballs facing forward (iris and pupil)."""
        d = p[:, None, :] - self.centres[None]
        nearest = np.argmin(np.linalg.norm(d, axis=2), axis=1)
        ray = d[np.arange(len(p)), nearest]
        ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-9)
        return ray @ self.forward > math.cos(math.radians(45))


def _barycentric3(p, tri):
    """(N, 3) barycentric coordinates of points p (N, 3) in triangles tri (N, 3, 3), clipped."""
    v0, v1, v2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], p - tri[:, 0]
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 1e-20, den, 1.0)
    b1 = (d11 * d20 - d01 * d21) / den
    b2 = (d00 * d21 - d01 * d20) / den
    bary = np.clip(np.stack((1 - b1 - b2, b1, b2), axis=1), 0, None)
    return bary / np.maximum(bary.sum(axis=1, keepdims=True), 1e-12)


class _BodyField:
    """``sd_body(x) - offset(closest body point)`` with libigl (fast winding number signs)."""

    def __init__(self, vertices, faces, offsets):
        self.v = np.ascontiguousarray(vertices, np.float64)
        self.f = np.ascontiguousarray(faces, np.int64)
        self.off = offsets
        self.max_off = float(offsets.max())

    def query(self, p):
        """-> f (N,), closest face (N,), barycentric (N, 3), signed distance (N,)."""
        import igl

        sd, face, closest, _ = igl.signed_distance(
            np.ascontiguousarray(p, np.float64), self.v, self.f,
            igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER)
        bary = _barycentric3(closest, self.v[self.f[face]])
        off = np.einsum("ij,ij->i", bary, self.off[self.f[face]])
        return sd - off, face, bary, sd


def _grid_values(body: _BodyField, volumes, lo, h, shape, stride=4):
    """The union's implicit function on a grid, body term coarse-to-fine.

    Coarse nodes (every ``stride``-th) get the exact signed distance; a fine node is evaluated
    exactly only where its nearest coarse node's distance is within the band that can hold the
    surface (the distance is 1-Lipschitz, so elsewhere its sign is known).
    """
    idx = [np.arange(n) for n in shape]
    coarse_idx = [i[::stride] for i in idx]
    cp = np.stack(np.meshgrid(*[lo[a] + h * coarse_idx[a] for a in range(3)], indexing="ij"),
                  -1).reshape(-1, 3)
    _, _, _, sd_c = body.query(cp)
    sd_c = sd_c.reshape([len(c) for c in coarse_idx])
    near = [np.minimum(np.round(i / stride).astype(np.int64), len(c) - 1)
            for i, c in zip(idx, coarse_idx)]
    sd_n = sd_c[np.ix_(*near)].ravel()  # nearest coarse node's distance, per fine node
    r = 0.5 * stride * h * math.sqrt(3.0) + h
    band = (sd_n > -r) & (sd_n < body.max_off + r)
    values = np.where(sd_n >= body.max_off + r, sd_n - body.max_off, sd_n)
    flat = np.flatnonzero(band)
    ii = np.unravel_index(flat, shape)
    pts = lo + h * np.stack(ii, axis=1)
    values[flat] = body.query(pts)[0]
    if volumes:
        full = np.stack(np.meshgrid(*[lo[a] + h * idx[a] for a in range(3)], indexing="ij"),
                        -1).reshape(-1, 3)
        for vol in volumes:
            inside = np.all((full >= vol.lo) & (full <= vol.hi), axis=1)
            sel = np.flatnonzero(inside)
            values[sel] = np.minimum(values[sel], vol.value(full[sel]))
    return values.reshape(shape), int(len(flat))


def _pattern_colour(g: Garment, pos):
    """(N, 3) float colours of a garment at template rest positions pos (N, 3)."""
    c1 = np.asarray(g.colour, float)
    c2 = np.asarray(g.colour2, float)
    w = max(g.pattern_scale, 1e-3)
    if g.pattern == "stripes":
        odd = np.floor(pos[:, 1] / w).astype(np.int64) % 2 == 1
    elif g.pattern == "checks":
        odd = np.floor(pos / w).astype(np.int64).sum(axis=1) % 2 == 1
    else:
        odd = np.zeros(len(pos), bool)
    return np.where(odd[:, None], c2, c1)


def _colours(spec: PersonSpec, labels, rest_pos, sole):
    """(N, 3) uint8 sRGB albedo from region labels and template rest positions."""
    skin = np.asarray(spec.skin, float)
    out = np.tile(skin, (len(labels), 1))
    for region, g in ((TOP, spec.top), (BOTTOM, spec.bottom)):
        sel = labels == region
        if sel.any():
            out[sel] = _pattern_colour(g, rest_pos[sel])
    sel = labels == SHOES
    out[sel] = np.where(sole[sel, None], np.asarray(spec.shoes.colour2, float),
                        np.asarray(spec.shoes.colour, float))
    hair = np.asarray(spec.hair.colour, float)
    out[labels == HAIR] = hair
    out[labels == BROWS] = 0.5 * hair + 0.5 * skin * 0.5
    out[labels == EYES] = (45, 35, 30)
    out[labels == LIPS] = skin * np.array([0.82, 0.58, 0.58]) + np.array([25, 5, 10])
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def _extract_surface(body: _BodyField, volumes, resolution: int, seconds: dict):
    """Marching cubes of the union's implicit function -> (vertices, faces, grid spacing).

    The largest component, outward oriented."""
    t0 = time.perf_counter()
    lo = body.v.min(axis=0) - body.max_off
    hi = body.v.max(axis=0) + body.max_off
    for vol in volumes:
        lo, hi = np.minimum(lo, vol.lo), np.maximum(hi, vol.hi)
    h = float((hi - lo).max() / resolution)
    lo = lo - 3 * h
    shape = tuple(int(x) for x in np.ceil((hi + 3 * h - lo) / h).astype(int) + 1)
    values, _ = _grid_values(body, volumes, lo, h, shape)
    seconds["grid"] = seconds.get("grid", 0.0) + time.perf_counter() - t0
    t0 = time.perf_counter()
    # Values at least 1% of a voxel from the level: vertices >= ~50 um apart.
    verts, faces = grid_surface(values, lo, h, eps=0.01 * h)
    seconds["surface"] = seconds.get("surface", 0.0) + time.perf_counter() - t0
    return verts, faces, h


def clothed_mesh(spec: PersonSpec, model: BodyModel | None = None, resolution: int = 160,
                 target_faces: int = 50_000) -> ClothedPerson:
    """The posed body of ``spec`` and its clothed watertight surface.

    Args:
        spec: from :func:`sample_person`.
        model: the body model (default: :func:`avatar.body.model.load_body_model`).
        resolution: grid cells along the longest side of the person's bounding box (voxel
            ~1.1 cm at 160 for an adult; faces grow with its square).
        target_faces: simplify (fast_simplification) to about this many faces when the surface
            has more than 1.2 times as many (should decimation break the surface, it is
            extracted again on a grid coarse enough for that many faces); 0: never.

    Returns:
        :class:`ClothedPerson`.

    Raises:
        MeshError: the extracted surface is not one watertight, edge-manifold component.
    """
    from avatar.geometry.mesh import mesh_checks

    if model is None:
        from avatar.body.model import load_body_model

        model = load_body_model()
    seconds = {}
    t0 = time.perf_counter()
    tpl = garment_template(model)
    skirt = spec.bottom.kind == "skirt" or spec.top.kind == "dress"
    phen = torch.tensor([spec.phenotypes], dtype=torch.float32)
    pose = pose_tensor(spec, model)
    if skirt:  # also unposed, to size the skirt
        phen, pose = phen.expand(2, -1), torch.cat((pose, model.identity_pose()))
    with torch.no_grad():
        out = model(phen, pose)
    body_v = out.vertices[0].numpy().astype(np.float64)
    rest_j = out.rest_bone_transforms[0, :, :3, 3].numpy()
    ankle_y = 0.5 * (rest_j[model.bone("foot.L"), 1] + rest_j[model.bone("foot.R"), 1])
    k = float(np.clip((rest_j[model.bone("head"), 1] - ankle_y) / tpl.height_m, 0.3, 1.3))
    joints = {name: out.bone_transforms[0, i, :3, 3].numpy().astype(np.float64)
              for i, name in enumerate(model.bone_labels)}
    kp3 = out.keypoints[0].numpy()
    kp = dict(zip(model.keypoint_labels, kp3.astype(np.float64)))
    if not np.isfinite(body_v).all():
        raise MeshError(f"the body model produced non-finite vertices for seed {spec.seed} "
                        f"(phenotypes {spec.phenotypes}); this is a bug: please report it")
    offsets, _ = garment_fields(spec, tpl, k)
    volumes = []
    if skirt:
        g = spec.bottom
        hips = ((tpl.part == _TORSO) | (tpl.part == _LEG)) & (tpl.height > -0.35) \
            & (tpl.height < min(g.hem, 0.1)) & (tpl.leg < 0.2)
        rest_joints = {name: out.bone_transforms[1, i, :3, 3].numpy().astype(np.float64)
                       for i, name in enumerate(model.bone_labels)}
        r_hip = _hip_radius(rest_joints, out.vertices[1].numpy()[hips], g.hem, g.length, k)
        volumes.append(_Skirt(joints, g.hem, g.length, g.flare, k,
                              TOP if spec.top.kind == "dress" else BOTTOM, r_hip))
    if spec.hair.kind == "long":
        volumes.append(_LongHair(kp, spec.hair.length, k))
    fwd = kp["nose"] - 0.5 * (kp["left_ear"] + kp["right_ear"])
    eye_centres = np.stack((joints["eye.L"], joints["eye.R"]))
    k_head = float(np.linalg.norm(eye_centres[0] - eye_centres[1]) / tpl.eye_distance)
    eyes = _Eyes(eye_centres, 0.0152 * k_head, fwd / max(np.linalg.norm(fwd), 1e-9))
    head_t = out.bone_transforms[0, model.bone("head")].numpy().astype(np.float64)
    volumes += [eyes, _Mouth(head_t[:3, :3] @ (tpl.mouth_local * k_head) + head_t[:3, 3],
                             head_t[:3, :3], np.array([0.036, 0.036, 0.047]) * k_head)]
    seconds["body"] = time.perf_counter() - t0

    body = _BodyField(body_v, model.faces, offsets)
    verts, faces, h = _extract_surface(body, volumes, resolution, seconds)
    t0 = time.perf_counter()
    simplified = _simplify(verts, faces, target_faces) if (
        target_faces and len(faces) > 1.2 * target_faces) else (verts, faces)
    seconds["simplify"] = time.perf_counter() - t0
    if simplified is None:
        # Rare: decimation pinched two close sheets at every try. Extract again on a grid
        # coarse enough for about ``target_faces`` faces.
        coarser = max(48, int(resolution * math.sqrt(target_faces / len(faces))))
        log.info("seed %d: decimating %d faces made a non-manifold edge; extracting at "
                 "resolution %d instead of %d", spec.seed, len(faces), coarser, resolution)
        verts, faces, h = _extract_surface(body, volumes, coarser, seconds)
    else:
        verts, faces = simplified
    checks = mesh_checks(verts, faces)
    if not (checks["finite"] and checks["watertight"] and checks["edge_manifold"]
            and checks["components"] == 1 and checks["volume_m3"] > 0):
        raise MeshError(f"the clothed surface of seed {spec.seed} failed its checks ({checks}); "
                        f"try another resolution than {resolution} or report the seed")

    t0 = time.perf_counter()
    f_body, face, bary, _ = body.query(verts)
    comp = np.full(len(verts), -1)
    best = f_body.copy()
    for i, vol in enumerate(volumes):
        fv = vol.evaluate(verts)
        better = fv < best
        best[better], comp[better] = fv[better], i
    # Labels from the template coordinates interpolated at each surface point's closest body
    # point: hems and the hairline follow smooth curves, not the body's vertices.
    corner = model.faces[face, np.argmax(bary, axis=1)]
    tri = model.faces[face]
    interp = lambda a: np.einsum("ij,ij->i", bary, a[tri])  # noqa: E731
    rest_pos = np.einsum("ij,ijk->ik", bary, tpl.rest[tri])
    _, labels = _regions(spec, tpl, tpl.part[corner], interp(tpl.height), interp(tpl.arm),
                         interp(tpl.leg), rest_pos, tpl.face[corner])
    for i, vol in enumerate(volumes):
        labels[comp == i] = vol.label
        if isinstance(vol, _Skirt) and (comp == i).any():
            rest_pos[comp == i] = vol.pattern_coords(verts[comp == i])
    colours = _colours(spec, labels, rest_pos, rest_pos[:, 1] < tpl.sole_y)
    on_eye = comp == volumes.index(eyes)
    colours[on_eye] = np.where(eyes.iris(verts[on_eye])[:, None], (40, 30, 25), (225, 220, 210))
    seconds["colour"] = time.perf_counter() - t0
    log.debug("seed %d: %d faces, %s", spec.seed, len(faces), seconds)
    return ClothedPerson(
        spec=spec, vertices=verts.astype(np.float32), faces=faces.astype(np.int64),
        colors=colours, labels=labels.astype(np.uint8), body_vertices=body_v.astype(np.float32),
        body_faces=model.faces, offsets=offsets.astype(np.float32),
        keypoints_3d=kp3.astype(np.float32), keypoint_labels=tuple(model.keypoint_labels),
        bone_transforms=out.bone_transforms[0].numpy().astype(np.float32), checks=checks,
        grid_spacing=h, seconds=seconds)


# ----------------------------------------------------------------------------------------------
# Rendering


@dataclass(frozen=True, eq=False)  # arrays inside: compare by identity
class Sample:
    """One rendered training/evaluation sample.

    Attributes:
        rgb: (H, W, 3) uint8 sRGB photo-like image (person over a random backdrop).
        mask: (H, W) bool, the person's pixels.
        normal: (H, W, 3) uint8 world normals as (n + 1) / 2 * 255; 0 outside the mask.
        depth: (H, W) float32 metres from the camera along its view axis; 0 outside the mask.
        albedo: (H, W, 3) uint8 unlit sRGB colours of the person; 0 outside the mask.
        camera: :class:`SynthCamera`.
        keypoints_2d: (K, 2) float32 pixels; keypoints_3d: (K, 3) float32 world metres;
        keypoints_in_frame: (K,) bool; keypoint_labels: K names (``person.keypoint_labels``).
        person: the :class:`ClothedPerson` (mesh, body, spec = Anny phenotypes and pose).
        light: the lighting and backdrop parameters drawn.
        seed: the render seed.
    """

    rgb: np.ndarray
    mask: np.ndarray
    normal: np.ndarray
    depth: np.ndarray
    albedo: np.ndarray
    camera: SynthCamera
    keypoints_2d: np.ndarray
    keypoints_3d: np.ndarray
    keypoints_in_frame: np.ndarray
    keypoint_labels: tuple
    person: ClothedPerson
    light: dict
    seed: int


_CAMERA_DISTANCE = 5.0  # avatar.render.camera_view's default


@functools.lru_cache(maxsize=1)
def _srgb_inverse() -> np.ndarray:
    """(256,) float: linear 0..255 framebuffer value for each sRGB value avatar.render returns."""
    from avatar.render import linear_to_srgb

    lut = linear_to_srgb(np.arange(256, dtype=np.uint8)).astype(np.float64)
    out = np.empty(256)
    for o in range(256):
        hit = np.flatnonzero(lut == o)
        out[o] = hit.mean() if len(hit) else np.interp(o, lut, np.arange(256.0))
    return out


def _make_camera(vertices, rng, size, kind) -> SynthCamera:
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    extent = hi - lo
    fill = rng.uniform(0.65, 0.9)
    w = h = int(size)
    if kind == "ortho":
        scale = min(fill * h / extent[1], 0.92 * w / extent[0])
        free = np.array([w, h]) - scale * extent[:2]
        shift = rng.uniform(-0.4, 0.4, 2) * free
        centre = 0.5 * (lo + hi)
        cx = w / 2 + shift[0] - scale * centre[0]
        cy = h / 2 + shift[1] + scale * centre[1]
        cam = Camera(scale, cx, cy, w, h)
        from avatar.render import camera_view

        view, xmag, ymag = camera_view(cam, depth=_CAMERA_DISTANCE)
        return SynthCamera("ortho", w, h, view, scale=scale, cx=cx, cy=cy, xmag=xmag, ymag=ymag)
    if kind != "persp":
        raise ValueError(f"camera must be 'ortho' or 'persp', not {kind!r}")
    yfov = math.radians(rng.uniform(25.0, 60.0))
    f = 0.5 * h / math.tan(0.5 * yfov)
    centre = 0.5 * (lo + hi)
    radius = 0.5 * np.linalg.norm(extent)
    dist = max(f * extent[1] / (fill * h), f * extent[0] / (0.85 * w)) + 0.5 * extent[2]
    dist = max(dist, radius + 0.3)
    pitch = math.radians(rng.uniform(-10, 15))  # camera a little above or below the centre
    eye = centre + dist * np.array([0.0, math.sin(pitch), math.cos(pitch)])
    fwd = (centre - eye) / np.linalg.norm(centre - eye)
    right = np.cross(fwd, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    view = np.eye(4)
    view[:3, 0], view[:3, 1], view[:3, 2], view[:3, 3] = right, up, -fwd, eye
    cam = SynthCamera("persp", w, h, view, fx=f, fy=f, cx=w / 2, cy=h / 2)
    shift = rng.uniform(-0.08, 0.08, 2) * np.array([w, h])  # move the person in the frame
    return SynthCamera("persp", w, h, view, fx=f, fy=f, cx=cam.cx + shift[0], cy=cam.cy + shift[1])


def _flat_pass(vertices, faces, colors, cam: SynthCamera):
    """Unlit render of vertex colours -> (linear framebuffer (H, W, 3) float 0..1, depth)."""
    if cam.kind == "ortho":
        from avatar.render import get_renderer

        colour, _, depth = get_renderer().render(
            vertices, faces, size=(cam.width, cam.height), colors=colors, view=cam.view,
            xmag=cam.xmag, ymag=cam.ymag, flat=True)
        return _srgb_inverse()[colour] / 255.0, ortho_depth(depth)
    # Perspective: avatar.render draws orthographic views only; use its OpenGL context.
    import trimesh

    from avatar.render import pyrender_module, get_renderer

    pyrender = pyrender_module()
    renderer = get_renderer()._r
    tm = trimesh.Trimesh(vertices, faces, vertex_colors=colors, process=False)
    scene = pyrender.Scene(bg_color=(0, 0, 0, 0), ambient_light=(1.0, 1.0, 1.0))
    scene.add(pyrender.Mesh.from_trimesh(tm, smooth=True))
    scene.add(pyrender.IntrinsicsCamera(cam.fx, cam.fy, cam.cx, cam.cy, znear=0.05, zfar=100.0),
              pose=cam.view)
    renderer.viewport_width, renderer.viewport_height = cam.width, cam.height
    flags = pyrender.RenderFlags.RGBA | pyrender.RenderFlags.FLAT
    colour, depth = renderer.render(scene, flags=flags)
    return colour[..., :3].astype(np.float64) / 255.0, depth.astype(np.float32)


def render_sample(person: ClothedPerson, seed: int, size: int = 512,
                  camera: str = "ortho") -> Sample:
    """Render a clothed person as a photo-like training sample.

    Args:
        person: from :func:`clothed_mesh`.
        seed: render seed (camera placement, lights, backdrop, noise).
        size: square image side, pixels.
        camera: "ortho" (the fit's orthographic camera, facing world -Z) or "persp".

    Returns:
        :class:`Sample`.
    """
    import cv2

    rng = np.random.default_rng([int(seed), 0xCA3E])
    v, f = person.vertices, person.faces
    cam = _make_camera(v, rng, size, camera)
    from avatar.geometry.mesh import vertex_normals

    normals = vertex_normals(v, f)
    white = np.full((len(v), 3), 255, np.uint8)
    ncol = np.clip(np.round((normals + 1.0) * 127.5), 0, 255).astype(np.uint8)
    cover, depth = _flat_pass(v, f, white, cam)
    alpha = cover.mean(axis=2)
    mask = depth > 0
    alb_pm, _ = _flat_pass(v, f, person.colors, cam)
    nrm_pm, _ = _flat_pass(v, f, ncol, cam)
    safe = np.maximum(alpha, 1e-3)[..., None]
    albedo = np.clip(alb_pm / safe, 0, 1)
    n = 2.0 * np.clip(nrm_pm / safe, 0, 1) - 1.0
    n /= np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-6)
    n[~mask] = 0.0

    # Lights: a key light, a fill light, sometimes a rim light, hemispheric ambient.
    u = rng.uniform
    view_dir = cam.view[:3, 2]  # towards the camera
    def direction(az, el):
        a, e = math.radians(az), math.radians(el)
        local = np.array([math.sin(a) * math.cos(e), math.sin(e), math.cos(a) * math.cos(e)])
        return cam.view[:3, :3] @ local

    warm = np.array([1.0, 0.9, 0.78])
    cool = np.array([0.85, 0.93, 1.0])
    tint = lambda: warm + (cool - warm) * u(0, 1)  # noqa: E731
    key_az, key_el = u(-75, 75), u(5, 60)
    lights = [(direction(key_az, key_el), u(0.7, 1.3) * tint())]
    lights.append((direction(-key_az * u(0.5, 1.3), u(-10, 30)), u(0.1, 0.45) * tint()))
    if rng.random() < 0.4:
        lights.append((direction(u(150, 210), u(10, 50)), u(0.3, 0.9) * tint()))
    sky, ground = u(0.15, 0.45) * tint(), u(0.05, 0.25) * tint()
    lin = albedo ** 2.2 * (1.0 + noise_field(rng, cam.height, cam.width, 48, 0.03)[..., None])
    up = n[..., 1:2]
    shade = sky * (0.5 + 0.5 * up) + ground * (0.5 - 0.5 * up)
    # Cavities (pixels behind their neighbourhood) get less ambient light.
    dsig = max(1.0, 0.03 * (cam.scale if cam.kind == "ortho" else cam.fy / 3.0))
    m = mask.astype(np.float32)
    mean_depth = blur(depth * m, dsig) / np.maximum(blur(m, dsig), 1e-6)
    ao = 1.0 - 0.6 * np.clip((depth - mean_depth) / 0.06, 0, 1)
    shade = shade * ao[..., None]
    ks, shine = u(0.01, 0.06), u(4, 20)  # cloth and skin: weak, broad highlights
    spec = np.zeros(mask.shape)
    for l, colour in lights:
        ndl = np.clip(n @ l, 0, None)
        shade = shade + ndl[..., None] * colour
        hv = (l + view_dir) / np.linalg.norm(l + view_dir)
        spec = spec + ks * np.clip(n @ hv, 0, None) ** shine * (ndl > 0) * colour.mean()
    exposure = u(0.8, 1.25)
    person_rgb = np.clip(exposure * (lin * shade + spec[..., None]), 0, 1) ** (1 / 2.2)

    # Backdrop with a soft shadow of the person, then the composite and camera effects.
    rows = np.flatnonzero(mask.any(axis=1))
    floor_v = rows[-1] if len(rows) else cam.height * 0.9
    bg, info = backdrop(rng, cam.height, cam.width, floor_v)
    shadow = blur(m, u(6, 25))
    dx, dy = int(-math.sin(math.radians(key_az)) * u(5, 40)), int(u(0, 20))
    shadow = np.roll(np.roll(shadow, dx, axis=1), dy, axis=0)
    bg = bg * (1 - u(0.1, 0.4) * shadow)[..., None]
    a = alpha[..., None]
    rgb = person_rgb * a + bg * (1 - a)
    if rng.random() < 0.5:
        rgb = blur(rgb.astype(np.float32), u(0.3, 0.9))
    rgb = rgb + rng.normal(0, u(0.002, 0.012), rgb.shape)
    rgb = np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8)
    if rng.random() < 0.5:
        quality = int(rng.integers(60, 96))
        ok, buf = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
        rgb = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
        info["jpeg_quality"] = quality

    kp2 = cam.project(person.keypoints_3d)
    in_frame = ((kp2[:, 0] >= 0) & (kp2[:, 0] < cam.width) & (kp2[:, 1] >= 0)
                & (kp2[:, 1] < cam.height))
    normal_img = np.where(mask[..., None], np.clip(np.round((n + 1) * 127.5), 0, 255), 0)
    albedo_img = np.where(mask[..., None], np.round(albedo * 255), 0)
    info.update({"key_azimuth": key_az, "key_elevation": key_el, "lights": len(lights),
                 "exposure": exposure, "specular": ks})
    return Sample(rgb=rgb, mask=mask, normal=normal_img.astype(np.uint8),
                  depth=np.where(mask, depth, 0).astype(np.float32),
                  albedo=albedo_img.astype(np.uint8), camera=cam,
                  keypoints_2d=kp2.astype(np.float32), keypoints_3d=person.keypoints_3d,
                  keypoints_in_frame=in_frame, keypoint_labels=person.keypoint_labels,
                  person=person, light=info, seed=int(seed))


# ----------------------------------------------------------------------------------------------
# Occupancy samples


def occupancy_samples(mesh, n: int, seed: int, near_sigma: float = 0.02,
                      uniform_fraction: float = 1 / 16):
    """Points around a closed mesh labelled inside/outside, for implicit-function training.

    Args:
        mesh: a :class:`ClothedPerson`, or ``(vertices (V, 3), faces (F, 3))`` world metres.
        n: number of points.
        seed: sampling seed.
        near_sigma: metres, standard deviation of the Gaussian displacement (per axis) of the
            near-surface points, which are area-uniform samples of the surface.
        uniform_fraction: share of points uniform in the bounding box (padded by 5 cm).

    Returns:
        points (n, 3) float32 world metres, inside (n,) bool (libigl fast winding number > 0.5).
    """
    import igl

    if isinstance(mesh, ClothedPerson):
        v, f = mesh.vertices, mesh.faces
    else:
        v, f = mesh
    v = np.ascontiguousarray(v, np.float64)
    f = np.ascontiguousarray(f, np.int64)
    rng = np.random.default_rng([int(seed), 0x0CC])
    n_uniform = int(round(n * uniform_fraction))
    n_near = n - n_uniform
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    face = rng.choice(len(f), size=n_near, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(n_near)), rng.random(n_near)
    bary = np.stack((1 - r1, r1 * (1 - r2), r1 * r2), axis=1)
    near = np.einsum("ij,ijk->ik", bary, tri[face]) + rng.normal(0, near_sigma, (n_near, 3))
    lo, hi = v.min(axis=0) - 0.05, v.max(axis=0) + 0.05
    uniform = rng.uniform(lo, hi, (n_uniform, 3))
    points = np.concatenate((near, uniform))
    inside = igl.fast_winding_number(v, f, points) > 0.5
    return points.astype(np.float32), inside


# ----------------------------------------------------------------------------------------------
# Throughput


def main(argv=None) -> int:
    import resource

    parser = argparse.ArgumentParser(prog="python -m avatar.synth.people",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--bench", type=int, default=20, metavar="N",
                        help="samples to time (person + clothed mesh + render)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--resolution", type=int, default=160)
    parser.add_argument("--camera", default="ortho", choices=("ortho", "persp"))
    args = parser.parse_args(argv)
    from avatar.body.model import load_body_model

    t0 = time.perf_counter()
    model = load_body_model()
    garment_template(model)
    from avatar.render import get_renderer

    get_renderer()
    setup = time.perf_counter() - t0
    stages = {"person": 0.0, "mesh": 0.0, "render": 0.0}
    faces = []
    start = time.perf_counter()
    for i in range(args.bench):
        seed = args.seed + i
        t = time.perf_counter()
        spec = sample_person(seed)
        stages["person"] += time.perf_counter() - t
        t = time.perf_counter()
        person = clothed_mesh(spec, model, resolution=args.resolution)
        stages["mesh"] += time.perf_counter() - t
        t = time.perf_counter()
        render_sample(person, seed, size=args.size, camera=args.camera)
        stages["render"] += time.perf_counter() - t
        faces.append(len(person.faces))
    total = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"{args.bench} samples in {total:.1f} s: {args.bench / total:.2f} samples/s "
          f"({total / args.bench:.2f} s each; setup {setup:.1f} s not counted)")
    print("per sample: " + ", ".join(f"{k} {v / args.bench:.2f} s" for k, v in stages.items())
          + f"; faces {int(np.mean(faces))} mean")
    print(f"peak memory (max RSS): {peak:.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


def rotated_person(person: "ClothedPerson", degrees: float):
    """The person turned by ``degrees`` about +Y through its bounding-box centre.

    Returns:
        (the turned :class:`ClothedPerson`, the function that turns (N, 3) points alike).
    """
    a = math.radians(degrees)
    r = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    lo, hi = person.vertices.min(axis=0), person.vertices.max(axis=0)
    c = 0.5 * (lo + hi)
    c[1] = 0.0

    def turn(p):
        return ((np.asarray(p, np.float64) - c) @ r.T + c).astype(np.float32)

    bones = np.array(person.bone_transforms, np.float64).copy()
    bones[:, :3, :3] = r @ bones[:, :3, :3]
    bones[:, :3, 3] = (bones[:, :3, 3] - c) @ r.T + c
    return replace(person, vertices=turn(person.vertices), body_vertices=turn(person.body_vertices),
                   keypoints_3d=turn(person.keypoints_3d), bone_transforms=bones.astype(np.float32)), turn


class DetectedViews:
    """Synthetic people seen as a build sees them: each dressed, turned, rendered photo-like and
    run through the build's detector (MediaPipe), as the training sets of the fit's networks
    are made.

    Args:
        mesh_resolution: :func:`clothed_mesh`'s grid resolution. render_size: the render's
            side in pixels (:func:`render_sample`).
    """

    def __init__(self, mesh_resolution: int, render_size: int):
        from avatar.body.model import load_body_model
        from avatar.config import DetectConfig
        from avatar.stages.detect import Detector

        self.model = load_body_model()
        self.detector = Detector(DetectConfig())
        self.mesh_resolution = mesh_resolution
        self.render_size = render_size

    def __call__(self, seed: int, turns):
        """The person of ``seed`` turned by each of ``turns`` (degrees of yaw).

        Yields:
            (view index, the person's spec, the render sample, the detected person) for the
            views where the detector found a person with world landmarks (the others are left
            out).
        """
        spec = sample_person(seed)
        person = clothed_mesh(spec, self.model, resolution=self.mesh_resolution,
                              target_faces=20_000)
        for v, turn in enumerate(turns):
            turned = rotated_person(person, turn)[0] if turn else person
            sample = render_sample(turned, seed * 10 + v, size=self.render_size)
            det = self.detector.detect(sample.rgb)
            if det.persons and det.persons[0].world_landmarks is not None:
                yield v, spec, sample, det.persons[0]

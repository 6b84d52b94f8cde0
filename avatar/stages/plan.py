"""The scene plan: which stages a photo needs, and why the others are skipped.

"Skip what the scene doesn't need": legs out of frame constrain nothing; a face close-up
needs no full-body network; a back view needs no face stages; a face too small in pixels
gets no detail stage. Each decision is a :class:`Stage` with its reason, written to the report.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avatar.config import BuildConfig, PlanConfig
from avatar.stages.detect import POSE_LANDMARKS, Person

_IDX = {name: i for i, name in enumerate(POSE_LANDMARKS)}


@dataclass(frozen=True)
class Stage:
    """One pipeline stage's decision: run or skip, and why."""

    name: str
    run: bool
    reason: str


@dataclass(frozen=True)
class ScenePlan:
    """What the photo shows and which stages run.

    Attributes:
        framing: "full_body", "upper_body" (legs out of frame or hidden) or "face_closeup".
        view: "front", "back" or "side", from the shoulders and the face.
        face_visible: a face was detected on the person.
        face_height_px: the face box height in pixels (0 without a face).
        stages: the decisions, in pipeline order.
    """

    framing: str
    view: str
    face_visible: bool
    face_height_px: float
    stages: tuple[Stage, ...]

    def runs(self, name: str) -> bool:
        """Whether the named stage runs (``KeyError`` for an unknown stage)."""
        for stage in self.stages:
            if stage.name == name:
                return stage.run
        raise KeyError(f"no stage {name!r} in the plan: {[s.name for s in self.stages]}")

    def to_dict(self) -> dict:
        return {"framing": self.framing, "view": self.view, "face_visible": self.face_visible,
                "face_height_px": self.face_height_px,
                "stages": [{"name": s.name, "run": s.run, "reason": s.reason} for s in self.stages]}


#: The body fit of a face close-up: the photo shows the head and shoulders, which settle in a
#: few steps; the rest of the body follows the priors whatever the number of steps.
CLOSEUP_FIT = {"iterations_full": 40, "iterations_offsets": 30}


def fit_config(plan: "ScenePlan", config):
    """The :class:`~avatar.config.FitConfig` the plan's framing calls for: ``config`` itself,
    or for a face close-up at most :data:`CLOSEUP_FIT`'s steps, with the close-up's robust
    coverage term and unseen-limb prior (``closeup_cover_rho``, ``closeup_unseen_limb_prior``)."""
    import dataclasses

    if plan.framing != "face_closeup":
        return config
    return dataclasses.replace(config, silhouette_cover_rho=config.closeup_cover_rho,
                               unseen_limb_prior=config.closeup_unseen_limb_prior,
                               **{k: min(getattr(config, k), v) for k, v in CLOSEUP_FIT.items()})


def _seen(person: Person, names, threshold: float) -> bool:
    return all(person.visibility[_IDX[n]] >= threshold for n in names)


def plan_scene(person: Person, image_size: tuple[int, int], config: PlanConfig = PlanConfig(),
               visibility: float = 0.5, available: frozenset[str] = frozenset(),
               disabled: frozenset[str] = frozenset()) -> ScenePlan:
    """Decide the stages for one person.

    Args:
        person: the person to reconstruct.
        image_size: (H, W) pixels.
        config: thresholds.
        visibility: keypoint visibility threshold.
        available: names of the optional model stages installed ("body_network", "face").
        disabled: names of the optional stages the configuration switches off.

    Returns:
        :class:`ScenePlan`.
    """
    h, _ = image_size
    legs = any(_seen(person, (f"{s}_knee",), visibility) for s in ("left", "right"))
    hips = any(_seen(person, (f"{s}_hip",), visibility) for s in ("left", "right"))
    face_h = person.face.height if person.face is not None else 0.0
    if person.source == "face" or (face_h > config.closeup_face_fraction * h and not hips):
        framing = "face_closeup"
    elif legs:
        framing = "full_body"
    else:
        framing = "upper_body"
    shoulders = _seen(person, ("left_shoulder", "right_shoulder"), visibility)
    du = person.keypoints[_IDX["left_shoulder"], 0] - person.keypoints[_IDX["right_shoulder"], 0]
    width = np.linalg.norm(person.keypoints[_IDX["left_shoulder"]] - person.keypoints[_IDX["right_shoulder"]])
    torso = np.linalg.norm(person.keypoints[_IDX["left_shoulder"]] - person.keypoints[_IDX["left_hip"]])
    face_visible = person.face is not None
    if shoulders and du < 0 and not face_visible:
        view = "back"
    elif shoulders and hips and width < 0.35 * torso:
        view = "side"
    else:
        view = "front"

    stages = [Stage("detect", True, "always")]
    stages.append(Stage("body_fit", True,
                        {"full_body": "the whole body is visible",
                         "upper_body": "legs out of frame or hidden: they follow the pose prior",
                         "face_closeup": "head and shoulders only: the body follows the priors; "
                                         f"{CLOSEUP_FIT['iterations_full']} fit steps"}[framing]))
    bust = config.framing == "bust" or (config.framing == "auto"
                                         and framing in ("face_closeup", "upper_body"))
    if bust:
        stages.append(Stage("bust", True, "--framing bust" if config.framing == "bust" else
                            f"{framing.replace('_', ' ')}: the avatar is the head, neck and "
                            "shoulders down to what the photo shows (--framing full for the "
                            "whole body)"))
    else:
        stages.append(Stage("bust", False, "--framing full" if config.framing == "full" else
                            "the whole body is visible"))
    if framing == "face_closeup":
        stages.append(Stage("body_network", False, "face close-up: no body to reconstruct"))
    elif bust and framing == "full_body":
        stages.append(Stage("body_network", False, "--framing bust: the fitted body above the "
                            "chest"))
    elif framing == "upper_body":
        stages.append(Stage("body_network", False, "legs out of frame or hidden: the body network "
                            "is trained on whole-body views; the fitted body is used"))
    elif "body_network" in disabled:
        stages.append(Stage("body_network", False, "switched off in the configuration"))
    elif "body_network" not in available:
        stages.append(Stage("body_network", False, "no body network is installed in this release"))
    else:
        stages.append(Stage("body_network", True, f"{framing.replace('_', ' ')} in view"))
    face_why = None
    if not face_visible:
        face_why = ("back view: the face is not visible" if view == "back"
                    else "no face was detected")
    elif "face" in disabled:
        face_why = "switched off in the configuration"
    elif "face" not in available:
        face_why = "no face model is installed in this release"
    elif person.face.landmarks is None:
        face_why = "the face mesh found no landmarks on the detected face"
    if face_why is not None:
        stages.append(Stage("face", False, face_why))
        stages.append(Stage("face_detail", False, face_why))
    else:
        stages.append(Stage("face", True, f"face visible, {face_h:.0f} px high"))
        small = face_h < config.face_detail_min_px
        if "face_detail" in disabled:
            stages.append(Stage("face_detail", False, "switched off in the configuration"))
        elif small:
            stages.append(Stage("face_detail", False, f"face {face_h:.0f} px high, under "
                                f"{config.face_detail_min_px:.0f} px: too small for detail"))
        elif "face_detail" not in available:
            stages.append(Stage("face_detail", False, "no face detail network is installed in "
                                "this release"))
        else:
            stages.append(Stage("face_detail", True, f"face {face_h:.0f} px high, at least "
                                f"{config.face_detail_min_px:.0f} px"))
    network = next(s for s in stages if s.name == "body_network").run
    if network:
        stages.append(Stage("hair", False, "the body network reconstructs the head and hair"))
    elif "hair" in disabled:
        stages.append(Stage("hair", False, "switched off in the configuration"))
    else:
        skull = "the face model's skull" if face_why is None else "the body's skull"
        stages.append(Stage("hair", True, f"the fitted body's head: {skull} and a hair shell "
                            "from the silhouette"))
    if "skin" in disabled:
        stages.append(Stage("skin", False, "switched off in the configuration "
                            "(rig.tear_limit none): the weights as carried over"))
    else:
        stages.append(Stage("skin", True, "skin weights relaxed where a joint turned 90 "
                            "degrees would tear the surface"))
    for name in ("texture", "export", "verify"):
        stages.append(Stage(name, True, "always"))
    return ScenePlan(framing=framing, view=view, face_visible=face_visible,
                     face_height_px=float(face_h), stages=tuple(stages))


def installed_stages(config: BuildConfig) -> frozenset[str]:
    """The optional model stages whose models are installed for this config: "body_network",
    "face" (the face model file) and "face_detail" (the detail network)."""
    from avatar.face.model import MODEL_PATH
    from avatar.stages.bodynet import available_networks
    from avatar.stages.face import detail_available

    out = set()
    if config.body_network.network in available_networks():
        out.add("body_network")
    if MODEL_PATH.is_file():
        out.add("face")
    if detail_available(config.face):
        out.add("face_detail")
    return frozenset(out)


def disabled_stages(config: BuildConfig) -> frozenset[str]:
    """The optional stages the configuration switches off."""
    out = set()
    if not config.body_network.enabled:
        out.add("body_network")
    if not config.face.enabled:
        out.update(("face", "face_detail"))
    if not config.face.detail:
        out.add("face_detail")
    if not config.hair.enabled:
        out.add("hair")
    if config.rig.tear_limit is None:
        out.add("skin")
    return frozenset(out)


def plan_build(person: Person, image_size: tuple[int, int], config: BuildConfig) -> ScenePlan:
    """The plan of one build: :func:`plan_scene` with what this config switches off and what
    is installed. The plan alone decides which stages run; the stages do not check again."""
    return plan_scene(person, image_size, config.plan, config.detect.keypoint_visibility,
                      available=installed_stages(config), disabled=disabled_stages(config))

"""The body-fit stage: the body model fitted to the person, grounded, and its surface.

The fit itself is :func:`avatar.fitting.body.fit_body`; this stage puts its result in the
world the avatar is exported in (the lowest point on y = 0, the pelvis above the origin) and
turns the fitted body into the :class:`~avatar.records.Surface` the later stages refine.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from avatar.body.arrays import BodyArrays
from avatar.body.rig import top_k_weights
from avatar.config import FitConfig
from avatar.fitting.body import BodyFit, fit_body
from avatar.records import Surface
from avatar.stages.detect import Person


def fit_person(model: BodyArrays, person: Person, config: FitConfig = FitConfig()) -> BodyFit:
    """Fit the body model to a detected person and stand it on the ground.

    Returns:
        the :class:`~avatar.fitting.body.BodyFit`, world frame, its lowest vertex at y = 0 and
        its pelvis above the origin (x = z = 0).

    Raises:
        FitError: the fit diverged.
    """
    from avatar.body.lift import limb_directions
    from avatar.body.shape import estimate_phenotypes

    face = None if person.face is None else person.face.landmarks
    directions, _ = limb_directions(person.keypoints, person.visibility, person.world_landmarks,
                                    config.lift_network, config.world_depth_scale)
    phenotypes = estimate_phenotypes(person.keypoints, person.visibility, person.world_landmarks,
                                     person.mask, config.shape_network)
    fit = fit_body(model, person.keypoints, person.visibility, person.mask, config,
                   limb_directions=directions, face_landmarks=face, phenotypes=phenotypes)
    pelvis = fit.bone_transforms[0, :3, 3]
    return translate_fit(fit, np.array([-pelvis[0], -fit.vertices[:, 1].min(), -pelvis[2]]))


def translate_fit(fit: BodyFit, offset: np.ndarray) -> BodyFit:
    """The fit moved by ``offset`` (3,) metres (vertices, bones, keypoints and camera)."""
    bones = fit.bone_transforms.copy()
    bones[:, :3, 3] += offset
    naked = None if fit.body_vertices is None else (fit.body_vertices + offset).astype(np.float32)
    return replace(fit, vertices=(fit.vertices + offset).astype(np.float32), bone_transforms=bones,
                   body_vertices=naked,
                   keypoints_3d=(fit.keypoints_3d + offset).astype(np.float32),
                   camera=fit.camera.translated(offset))


def body_surface(fit: BodyFit, model: BodyArrays, naked: bool = False) -> Surface:
    """The fitted body as a :class:`~avatar.records.Surface`: the body model's topology, UVs,
    body parts (the bone of highest weight at each face's first corner) and its 4 strongest
    skin weights per vertex.

    Args:
        fit: the fit (world frame). model: the body model it was fitted with.
        naked: the naked body (``fit.body_vertices``) instead of the dressed one (with the
            offsets that follow the silhouette's clothes and hair).
    """
    joints, weights = top_k_weights(model.skin_indices, model.skin_weights, 4)
    vertices = fit.body_vertices if naked else fit.vertices
    return Surface(vertices=vertices, faces=model.faces, uv=model.uv, face_uv=model.face_uv,
                   face_part=model.vertex_bone[model.faces[:, 0]], joints=joints, weights=weights)

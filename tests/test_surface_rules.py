"""The body network's surface rule: nothing beyond a garment's reach."""

from __future__ import annotations

import numpy as np
import trimesh

from avatar.stages.bodynet import GARMENT_REACH_M, GarmentReach


def _torso_and_arm():
    """A torso box (group 1) and an arm box (group 2) beside it, 6 cm apart, tessellated like
    the body model (~2 cm edges)."""
    torso = trimesh.creation.box((0.3, 0.6, 0.2)).subdivide().subdivide().subdivide().subdivide()
    arm = trimesh.creation.box((0.08, 0.5, 0.08)).subdivide().subdivide().subdivide()
    arm.apply_translation((0.15 + 0.06 + 0.04, -0.05, 0.0))
    v = np.concatenate((torso.vertices, arm.vertices))
    f = np.concatenate((torso.faces, arm.faces + len(torso.vertices)))
    groups = np.concatenate((np.ones(len(torso.vertices), np.int8),
                             np.full(len(arm.vertices), 2, np.int8)))
    return v, f, groups


def test_garment_reach_is_the_nearest_limbs():
    v, f, g = _torso_and_arm()
    reach = GarmentReach(v, g)
    np.testing.assert_allclose(reach(np.array([[0.0, 0.0, 0.12], [0.35, 0.0, 0.0]])),
                               [GARMENT_REACH_M[1], GARMENT_REACH_M[2]])

"""The skin stage: skin weights relaxed where re-posing would tear the surface.

Every surface reaches this stage with weights carried over from the fitted body (the body
network's surface, the hair shell, the fused face, the bust's cut), each cut to four
influences. Where those weights change abruptly between neighbouring vertices, a viewer that
turns a joint pulls a spike or a web out of the surface; this stage relaxes them there
(:func:`avatar.body.rig.limit_tears`) and leaves them alone everywhere else.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from avatar.config import RigConfig
from avatar.records import Surface


def relax_tears(surface: Surface, joint_positions: np.ndarray, parents: np.ndarray,
                config: RigConfig = RigConfig()) -> tuple[Surface, dict]:
    """The surface with its skin weights relaxed where a joint turn would tear it.

    Args:
        surface: the :class:`~avatar.records.Surface` in its bind pose (world metres).
        joint_positions: (J, 3) world metres of the joints in the same pose (the fit's
            ``bone_transforms[:, :3, 3]``); parents: (J,) parent per joint.
        config: :class:`~avatar.config.RigConfig` (``tear_limit`` must not be None).

    Returns:
        the surface with new ``joints`` and ``weights`` (geometry untouched), and the report
        of :func:`~avatar.body.rig.limit_tears`.
    """
    from avatar.body.rig import limit_tears

    joints, weights, report = limit_tears(
        surface.vertices, surface.faces, surface.joints, surface.weights, joint_positions,
        parents, limit=config.tear_limit, max_rounds=config.tear_rounds)
    return replace(surface, joints=joints, weights=weights), report

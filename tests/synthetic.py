"""Synthetic detections of a known Anny body, for testing the fit against ground truth."""

from __future__ import annotations

import numpy as np
import torch

from avatar.body.model import MEDIAPIPE_FOR_KEYPOINT, PHENOTYPES, BodyModel
from avatar.geometry.camera import Camera
from avatar.geometry.raster import face_id_buffer


def known_body(model: BodyModel, phenotypes: dict, pose: dict, camera: Camera,
               hands: bool = False):
    """Render detections of a known body.

    Args:
        phenotypes: name -> [0, 1] (missing: 0.5). pose: bone -> rotation vector (anny axes).
        camera: where the body is seen.
        hands: also detect the hand points (:data:`avatar.fitting.body.HAND_KEYPOINTS`, at
            their bones' heads).

    Returns:
        dict with keypoints (33, 2), visibility (33,), mask (H, W) bool, vertices (V, 3) world.
    """
    phen = torch.tensor([[phenotypes.get(n, 0.5) for n in PHENOTYPES]], dtype=torch.float32)
    p = model.pose_from_rotvecs(pose)
    with torch.no_grad():
        out = model(phen, p)
    verts = out.vertices[0].numpy()
    kp3 = out.keypoints[0].numpy()
    kp2 = camera.project(kp3)
    keypoints = np.zeros((33, 2), np.float32)
    visibility = np.zeros(33, np.float32)
    for k, name in enumerate(model.keypoint_labels):
        idx = MEDIAPIPE_FOR_KEYPOINT.get(name)
        if idx is not None:
            keypoints[idx] = kp2[k]
            inside = 0 <= kp2[k, 0] < camera.width and 0 <= kp2[k, 1] < camera.height
            visibility[idx] = 1.0 if inside else 0.0
    if hands:
        from avatar.fitting.body import HAND_KEYPOINTS

        for idx, bone in HAND_KEYPOINTS.items():
            uv = camera.project(out.bone_transforms[0, model.bone(bone), :3, 3].numpy()[None])[0]
            keypoints[idx] = uv
            inside = 0 <= uv[0] < camera.width and 0 <= uv[1] < camera.height
            visibility[idx] = 1.0 if inside else 0.0
    ids = face_id_buffer(camera.project(verts)[model.faces], camera.width, camera.height)
    return {"keypoints": keypoints, "visibility": visibility, "mask": ids >= 0,
            "vertices": verts, "keypoints_2d": kp2}

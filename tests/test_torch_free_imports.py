"""The modules a build imports that work on numpy arrays do not import torch (~1.5 s on 2
cores): neither at import nor on their numpy paths (the body fit included); their torch paths
import it when called."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import torch

from avatar.system import is_tensor

#: Build-path modules that take numpy (or torch) inputs and import torch only for tensors.
TORCH_FREE = ("avatar.system", "avatar.geometry.frames", "avatar.geometry.rotations",
              "avatar.face.model", "avatar.fitting.optim", "avatar.fitting.losses",
              "avatar.fitting.face", "avatar.stages.face", "avatar.stages.texture",
              "avatar.body.arrays", "avatar.fitting.body", "avatar.stages.fit", "avatar.pipeline")

_NUMPY_PATHS = """
import sys
import numpy as np
from avatar.config import FaceConfig
from avatar.face.model import head_to_world, load_face_model
from avatar.fitting.face import fit_face
from avatar.fitting.losses import gmof
from avatar.fitting.optim import ArrayAdam, clip_grad_norm
from avatar.geometry.frames import (anny_to_world_points, anny_to_world_transforms,
                                    project_orthographic)
from avatar.geometry.rotations import rodrigues_with_derivative, rotvec_to_matrix
from avatar.system import blas_threads, is_tensor

rv = np.array([[0.1, -0.2, 0.3], [0.0, 0.0, 0.0]])
assert rotvec_to_matrix(rv).shape == (2, 3, 3)
assert rodrigues_with_derivative(rv)[1].shape == (2, 3, 3, 3)
assert anny_to_world_points(np.ones((4, 3))).shape == (4, 3)
t = anny_to_world_transforms(np.tile(np.eye(4), (2, 1, 1)))
assert head_to_world(t[None], t[None], 1).shape == (1, 4, 4)
assert project_orthographic(np.ones((4, 3)), 100.0, 5.0, 5.0).shape == (4, 2)
assert float(gmof(np.array([4.0]), 1.0)[0]) == 0.8
params = {"x": np.ones(3)}
opt = ArrayAdam(params, lr=0.1)
opt.step(clip_grad_norm({"x": np.ones(3)}, 1.0))
assert params["x"][0] < 1.0 and not is_tensor(params["x"])
with blas_threads(1):
    pass

fm = load_face_model()
v = fm.vertices(np.zeros((1, fm.num_identity), np.float32), jaw=np.zeros((1, 3), np.float32))
lm = fm.landmarks(v)[0].astype(np.float64)
assert fm.fit_identity(v).shape == (1, fm.num_identity)
pixels = np.column_stack((2500.0 * lm[:, 0] + 320.0, -2500.0 * lm[:, 1] + 240.0,
                          np.zeros(len(lm)))).astype(np.float32)
assert fit_face(fm, pixels, None, FaceConfig(iterations=5), scale=2500.0).iterations > 0

# the body fit, on the body's own keypoints and silhouette (the arrays' cache: make setup)
from avatar.body.arrays import MEDIAPIPE_FOR_KEYPOINT, load_body_arrays
from avatar.config import FitConfig
from avatar.fitting.body import fit_body
from avatar.geometry.camera import Camera
from avatar.geometry.raster import face_id_buffer

body = load_body_arrays()
full = body.sampled(None)
rest = full.rest(np.full((1, 6), 0.5))
out, _ = full.posed(type(rest)(*(x[0] for x in rest.fields())), np.tile(np.eye(3), (body.num_bones, 1, 1)))
camera = Camera(260.0, 256.0, 300.0, 512, 512)
kp = np.zeros((33, 2), np.float32)
vis = np.zeros(33, np.float32)
for k, name in enumerate(body.keypoint_labels):
    if MEDIAPIPE_FOR_KEYPOINT.get(name) is not None:
        kp[MEDIAPIPE_FOR_KEYPOINT[name]], vis[MEDIAPIPE_FOR_KEYPOINT[name]] = camera.project(out.keypoints[k:k + 1])[0], 1.0
mask = face_id_buffer(camera.project(out.vertices)[body.faces], 512, 512) >= 0
fit = fit_body(body, kp, vis, mask, FitConfig(iterations_camera=5, iterations_full=5, iterations_offsets=5))
assert np.isfinite(fit.vertices).all() and fit.vertices.shape == out.vertices.shape
print(",".join(m for m in ("torch", "anny") if m in sys.modules))
"""


def _fresh(code: str) -> str:
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout.strip()


def test_importing_the_numpy_modules_does_not_import_torch():
    out = _fresh(f"import sys, {', '.join(TORCH_FREE)}; print('torch' in sys.modules)")
    assert out == "False", "torch imported at import"


def test_the_numpy_paths_do_not_import_torch():
    from avatar.body.arrays import load_body_arrays

    load_body_arrays()  # the arrays' cache made here if missing (that imports torch), not there
    assert _fresh(_NUMPY_PATHS) == "", "torch imported by a numpy path"


def test_is_tensor_is_isinstance_once_torch_is_imported():
    assert is_tensor(torch.zeros(2)) and is_tensor(torch.nn.Parameter(torch.zeros(2)))
    assert not is_tensor(np.zeros(2)) and not is_tensor(None) and not is_tensor([1.0])

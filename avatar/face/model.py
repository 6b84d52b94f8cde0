"""A compact linear head model derived from Anny, and where MediaPipe's 478 landmarks lie on it.

The model is the head of :class:`avatar.body.model.BodyModel`'s body surface (Anny's faces
labelled ``head``, ``eye_cavity`` and ``mouth_cavity``: the same 4,200 vertices and 8,356
faces that :mod:`avatar.synth.heads` renders, so a fitted head drops into the body by vertex
index) plus Anny's two eyeballs. Evaluating it is a few small tensor products; Anny itself is
only needed by ``scripts/make_face_model.py``, which derives ``models/face_model.npz``:

* **identity**: a PCA over Anny heads of random phenotypes (all 11) and random local changes
  that shape the head (nose, mouth, eyes, ears, chin, cheeks, forehead, neck); the basis is
  scaled by each component's standard deviation, so identity coefficients are ~N(0, 1);
* **expression**: Anny's 52 ARKit-named facial actions (``jawOpen``, ``mouthSmileLeft``, ...),
  which Anny applies as vertex offsets: exactly linear, weights in [0, 1];
* **jaw**: a rotation about the jaw joint with per-vertex weights, from the jaw bone of Anny's
  163-bone MakeHuman rig (the 104-bone default rig has no jaw; there, ``jawOpen`` opens it);
* **eyes**: a rotation of each eyeball about its eye joint (the eye bones' skin weights: the
  eyeballs, and the lids by up to a tenth);
* **landmarks**: MediaPipe face mesh's 478 landmarks (refine_landmarks=True) as (face index,
  barycentric coordinates), found by running MediaPipe on photo-like renders of Anny heads and
  casting each landmark's pixel ray onto the head (the build script says how). Each carries
  its spread over the renders: about 1-4 mm inside the face, 10-20 mm for the face-oval points
  (MediaPipe puts them on the silhouette, which slides over the surface as the head turns), so
  a fit should weight landmarks by it (e.g. ``1 / max(spread, 1 mm)**2``).

**Head frame** (every output here): metres, the axes of the world frame (+Y up, the face looks
along +Z, +X is the person's left; :mod:`avatar.geometry.frames`) in Anny's *rest* pose (the mesh as
modelled, looking ahead; not ``BodyModel.identity_pose()``, Anny's reference pose, which moves
the head by centimetres and turns it by about half a degree), origin at the rest position of
the ``head`` bone's joint (the top of the neck) of the same identity. :func:`head_to_world`
maps it into a posed body; vertices that only the head bone moves (the face, the skull) land
exactly where the body's are.

Order of operations (as Anny's): points = mean + identity + expression offsets; then the jaw
rotation (linear blend skinning with :attr:`FaceModel.jaw_weights`), then the eye rotations.
Identity and expression are exact linear maps of the coefficients; the rotations are not.

Every array method takes numpy or torch inputs and returns the same kind: numpy float32, or
torch float32 on the inputs' device (differentiable). torch is imported only for torch inputs.
"""

from __future__ import annotations

import functools
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from avatar.errors import DependencyError
from avatar.geometry.rotations import rotvec_to_matrix
from avatar.registry import models_dir
from avatar.system import is_tensor

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

#: The model file the build script writes (inside the installed ``avatar.models`` package
#: folder, :func:`avatar.registry.models_dir`, in an editable and in a normal install alike).
MODEL_PATH = models_dir() / "face_model.npz"
#: Version of the file's layout; :meth:`FaceModel.load` refuses other versions.
FORMAT_VERSION = 1
#: Labels of :attr:`FaceModel.face_part` values.
PARTS = ("skin", "eye_cavity", "mouth_cavity", "eye_left", "eye_right")
SKIN, EYE_CAVITY, MOUTH_CAVITY, EYE_LEFT, EYE_RIGHT = range(len(PARTS))
#: Joints carried by the model (rows after the vertices), head frame.
JOINTS = ("jaw", "eye.L", "eye.R")
#: Number of MediaPipe face-mesh landmarks (468 + 10 iris points with refine_landmarks=True).
NUM_LANDMARKS = 478
#: A few MediaPipe landmark indices by name ("right": the person's right, the image's left).
MEDIAPIPE_LANDMARKS = {
    "right_eye_outer": 33, "right_eye_inner": 133, "left_eye_inner": 362,
    "left_eye_outer": 263, "nose_tip": 1, "right_mouth_corner": 61,
    "left_mouth_corner": 291, "chin": 152, "forehead": 10, "right_iris": 468,
    "left_iris": 473, "right_contour": 234, "left_contour": 454,
}

_KEYS = ("mean", "identity_basis", "identity_std", "expression_basis", "faces", "face_part",
         "anny_vertex", "body_vertex", "body_face", "jaw_weights", "eye_weights", "expression_labels",
         "landmark_face", "landmark_bary", "landmark_valid", "landmark_views",
         "landmark_spread_mm", "format_version", "provenance")


@dataclass(frozen=True, eq=False)  # arrays inside: compare by identity
class FaceModel:
    """The linear head model (see the module docstring for the frame and the parts).

    Sizes: V vertices (head surface then the eyeballs), J = 3 joints (:data:`JOINTS`),
    P = V + J points, Ki identity and Ke = 52 expression coefficients, F faces, L = 478.

    Attributes:
        mean: (P, 3) float32 metres, head frame: the mean head's vertices, then its joints.
        identity_basis: (Ki, P, 3) float32 metres per unit coefficient (principal directions
            times their standard deviations: coefficients are ~N(0, 1) over the sampled heads).
        identity_std: (Ki,) float32 metres, the standard deviation along each direction (RMS
            over the P * 3 coordinates times sqrt(P * 3): the singular value / sqrt(N - 1)).
        expression_basis: (Ke, P, 3) float32 metres per unit action weight.
        expression_labels: Ke names, Anny's ``FACIAL_ACTION_LABELS`` order.
        faces: (F, 3) int64 indices into the V vertices (outward-facing, as Anny's).
        face_part: (F,) uint8 :data:`PARTS` index of each face.
        anny_vertex: (V,) int64 index of each vertex in Anny's full mesh (13,718 vertices).
        body_vertex: (Vh,) int64 index of each head-surface vertex (the first Vh of V) in
            :class:`~avatar.body.model.BodyModel`'s compact body mesh.
        body_face: (Fh,) int64 index in ``BodyModel.faces`` of each head-surface face (the
            first Fh faces; the eyeballs' come after): ``body.faces[body_face] ==
            body_vertex[faces[:Fh]]``, and ``body.face_uv[body_face]`` gives their UVs.
        jaw_weights: (V,) float32 in [0, 1], how much each vertex follows the jaw.
        eye_weights: (2, V) float32 in [0, 1], how much each vertex follows the left / right
            eye (nonzero on the eyeballs only).
        landmark_face: (L,) int64 face of each MediaPipe landmark; landmark_bary: (L, 3)
            float32 barycentric coordinates (>= 0, sum 1) in that face.
        landmark_valid: (L,) bool, seen in enough renders to be trusted (invalid ones still
            carry the best estimate; give them no weight in a fit).
        landmark_views: (L,) int64 in how many renders the landmark was found on the head.
        landmark_spread_mm: (L,) float32 median distance (mm, on the mean head) of the
            per-render estimates from the consensus: how well-defined the landmark is.
        provenance: dict (anny version, seeds, counts, build time, linearisation errors).
    """

    mean: np.ndarray
    identity_basis: np.ndarray
    identity_std: np.ndarray
    expression_basis: np.ndarray
    expression_labels: tuple
    faces: np.ndarray
    face_part: np.ndarray
    anny_vertex: np.ndarray
    body_vertex: np.ndarray
    body_face: np.ndarray
    jaw_weights: np.ndarray
    eye_weights: np.ndarray
    landmark_face: np.ndarray
    landmark_bary: np.ndarray
    landmark_valid: np.ndarray
    landmark_views: np.ndarray
    landmark_spread_mm: np.ndarray
    provenance: dict
    _tensors: dict = field(default_factory=dict, init=False, repr=False)

    # -- loading -------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path | None = None, identity_components: int | None = None
             ) -> FaceModel:
        """Read a model file (default :data:`MODEL_PATH`).

        Args:
            path: an ``.npz`` written by ``scripts/make_face_model.py``.
            identity_components: keep only the first Ki principal directions (None: all).

        Raises:
            DependencyError: the file is missing, unreadable or of another format version.
            ValueError: ``identity_components`` is not in [1, available].
        """
        path = Path(path) if path is not None else MODEL_PATH
        if not path.is_file():
            raise DependencyError(f"the face model file {path} is missing: run "
                                  "`.venv/bin/python scripts/make_face_model.py`")
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = [k for k in _KEYS if k not in data.files]
                if missing:
                    raise DependencyError(f"the face model file {path} lacks {missing}: rebuild "
                                          "it with scripts/make_face_model.py")
                arrays = {k: data[k] for k in _KEYS}
        except (OSError, ValueError) as exc:
            raise DependencyError(f"the face model file {path} cannot be read ({exc}): rebuild "
                                  "it with scripts/make_face_model.py") from exc
        version = int(arrays.pop("format_version"))
        if version != FORMAT_VERSION:
            raise DependencyError(f"the face model file {path} has format version {version}, "
                                  f"this code reads {FORMAT_VERSION}: rebuild it with "
                                  "scripts/make_face_model.py")
        available = len(arrays["identity_std"])
        if identity_components is not None:
            k = int(identity_components)
            if not 1 <= k <= available:
                raise ValueError(f"identity_components must be in [1, {available}], got {k}")
            arrays["identity_basis"] = arrays["identity_basis"][:k]
            arrays["identity_std"] = arrays["identity_std"][:k]
        arrays["expression_labels"] = tuple(str(s) for s in arrays["expression_labels"])
        arrays["provenance"] = json.loads(str(arrays["provenance"]))
        for k in ("faces", "anny_vertex", "body_vertex", "body_face", "landmark_face",
                  "landmark_views"):
            arrays[k] = arrays[k].astype(np.int64)
        return cls(**arrays)

    # -- sizes ---------------------------------------------------------------------------------
    @property
    def num_vertices(self) -> int:
        """V: head-surface vertices, then the two eyeballs'."""
        return len(self.jaw_weights)

    @property
    def num_head_vertices(self) -> int:
        """Vh: the head-surface vertices (shared with the body mesh), the first Vh of V."""
        return len(self.body_vertex)

    @property
    def num_identity(self) -> int:
        """Ki."""
        return len(self.identity_std)

    @property
    def num_expression(self) -> int:
        """Ke (52)."""
        return len(self.expression_labels)

    def expression_vector(self, weights: dict[str, float]) -> np.ndarray:
        """(Ke,) float32 from action name -> weight (others 0); ``KeyError`` names the known."""
        out = np.zeros(self.num_expression, np.float32)
        for name, w in weights.items():
            if name not in self.expression_labels:
                raise KeyError(f"unknown facial action {name!r}; known: "
                               f"{', '.join(self.expression_labels)}")
            out[self.expression_labels.index(name)] = float(w)
        return out

    # -- evaluation ----------------------------------------------------------------------------
    def points(self, identity=None, expression=None, jaw=None, eyes=None):
        """Vertices and joints of heads.

        Args:
            identity: (B, Ki) coefficients (~N(0, 1)), or None: zeros.
            expression: (B, Ke) facial-action weights (Anny's range [0, 1]), or None: zeros.
            jaw: (B, 3) rotation vector, radians, head-frame axes, about the jaw joint (+X
                opens the mouth: the chin goes down and back), or None: closed.
            eyes: (B, 2, 3) rotation vectors of the left and right eyeballs about their joints
                (head-frame axes; +Y turns the gaze to the person's left), or None.
            At least one argument must be given (it sets B); numpy in, numpy out.

        Returns:
            (B, P, 3) float32 metres, head frame: V vertices then the J joints (the joints are
            not rotated: the jaw and eye pivots).
        """
        args = (identity, expression, jaw, eyes)
        if any(is_tensor(a) for a in args):
            return self._points_torch(*args)
        return self._points_numpy(*args)

    def vertices(self, identity=None, expression=None, jaw=None, eyes=None):
        """(B, V, 3) float32 metres, head frame; arguments as :meth:`points`."""
        return self.points(identity, expression, jaw, eyes)[:, :self.num_vertices]

    def joints(self, identity=None, expression=None):
        """(B, J, 3) float32 metres, head frame, :data:`JOINTS` order (jaw, eye.L, eye.R)."""
        return self.points(identity, expression)[:, self.num_vertices:]

    def landmarks(self, vertices):
        """MediaPipe's 478 landmarks on heads.

        Args:
            vertices: (B, V, 3) or (V, 3) from :meth:`vertices` (any frame: the landmarks
                follow the vertices), numpy or torch.

        Returns:
            (B, 478, 3) or (478, 3), same type and dtype as ``vertices``.
        """
        f = self.faces[self.landmark_face]
        if is_tensor(vertices):
            import torch

            w = self._tensor("landmark_bary", vertices)
            idx = torch.as_tensor(f, device=vertices.device)
            return (vertices[..., idx, :] * w[..., None]).sum(dim=-2)
        v = np.asarray(vertices)
        return (v[..., f, :] * self.landmark_bary[..., None].astype(v.dtype)).sum(axis=-2)

    def fit_identity(self, vertices, expression=None, components: int | None = None,
                     mask=None):
        """Least-squares identity coefficients of heads given in the head frame.

        Args:
            vertices: (B, V, 3) metres, head frame, jaw and eyes at rest.
            expression: (B, Ke) the heads' facial-action weights (their offsets are removed
                first), or None: neutral.
            components: use only the first ones (None: all Ki).
            mask: (V,) bool, the vertices to fit (None: all); e.g. ``arange(V) <
                num_head_vertices`` for a head without eyeballs (other rows are ignored).

        Returns:
            (B, Ki) float32 (zeros beyond ``components``), same type as ``vertices``.
        """
        as_torch = is_tensor(vertices)
        v = vertices.detach().cpu().numpy() if as_torch else np.asarray(vertices)
        v = self._check(v, "vertices", (self.num_vertices, 3)).astype(np.float64)
        target = v - self.mean[None, :self.num_vertices]
        if expression is not None:
            e = expression.detach().cpu().numpy() if is_tensor(expression) \
                else np.asarray(expression)
            e = self._check(e, "expression", (self.num_expression,))
            target = target - np.einsum("be,evc->bvc", e.astype(np.float64),
                                        self.expression_basis[:, :self.num_vertices])
        k = self.num_identity if components is None else int(components)
        if not 1 <= k <= self.num_identity:
            raise ValueError(f"components must be in [1, {self.num_identity}], got {k}")
        rows = np.ones(self.num_vertices, bool) if mask is None else np.asarray(mask, bool)
        if rows.shape != (self.num_vertices,) or not rows.any():
            raise ValueError(f"mask must be a (V,) = ({self.num_vertices},) bool array with at "
                             f"least one True, got shape {rows.shape}")
        basis = self.identity_basis[:k, :self.num_vertices][:, rows].reshape(k, -1)
        coef, *_ = np.linalg.lstsq(basis.T.astype(np.float64),
                                   target[:, rows].reshape(len(v), -1).T, rcond=None)
        out = np.zeros((len(v), self.num_identity), np.float32)
        out[:, :k] = coef.T
        if not as_torch:
            return out
        import torch

        return torch.from_numpy(out).to(vertices.device)

    # -- implementation --------------------------------------------------------------------------
    def _batch(self, args) -> int:
        sizes = {int(a.shape[0]) for a in args if a is not None}
        if not sizes:
            raise ValueError("give at least one of identity, expression, jaw, eyes: they set "
                             "the batch size B")
        if len(sizes) > 1:
            raise ValueError(f"identity, expression, jaw and eyes must share the batch size B, "
                             f"got {sorted(sizes)}")
        return sizes.pop()

    def _check(self, a, name: str, tail: tuple):
        if tuple(a.shape[1:]) != tail or a.ndim != len(tail) + 1:
            raise ValueError(f"{name} must have shape (B, {', '.join(map(str, tail))}), got "
                             f"{tuple(a.shape)}")
        return a

    def _coefficient_specs(self):
        return (("identity", (self.num_identity,)), ("expression", (self.num_expression,)),
                ("jaw", (3,)), ("eyes", (2, 3)))

    def _points_numpy(self, identity, expression, jaw, eyes) -> np.ndarray:
        args = [None if a is None else np.asarray(a, np.float32) for a in
                (identity, expression, jaw, eyes)]
        b = self._batch(args)
        for a, (name, tail) in zip(args, self._coefficient_specs()):
            if a is not None:
                self._check(a, name, tail)
        identity, expression, jaw, eyes = args
        p = np.broadcast_to(self.mean, (b,) + self.mean.shape).astype(np.float32)
        if identity is not None:
            p = p + np.einsum("bk,kpc->bpc", identity, self.identity_basis)
        if expression is not None:
            p = p + np.einsum("be,epc->bpc", expression, self.expression_basis)
        nv = self.num_vertices
        v, joints = p[:, :nv], p[:, nv:]
        pivots_weights = []
        if jaw is not None:
            pivots_weights.append((jaw, joints[:, 0], self.jaw_weights))
        if eyes is not None:
            for i in range(2):
                pivots_weights.append((eyes[:, i], joints[:, 1 + i], self.eye_weights[i]))
        for rotvec, pivot, weights in pivots_weights:
            r = rotvec_to_matrix(rotvec)
            rel = v - pivot[:, None]
            moved = np.einsum("bij,bvj->bvi", r, rel) - rel
            v = v + weights[None, :, None] * moved
        return np.concatenate((v, joints), axis=1).astype(np.float32)

    def _points_torch(self, identity, expression, jaw, eyes) -> torch.Tensor:
        import torch

        ref = next(a for a in (identity, expression, jaw, eyes) if is_tensor(a))
        args = [None if a is None else torch.as_tensor(a, dtype=torch.float32, device=ref.device)
                for a in (identity, expression, jaw, eyes)]
        b = self._batch(args)
        for a, (name, tail) in zip(args, self._coefficient_specs()):
            if a is not None:
                self._check(a, name, tail)
        identity, expression, jaw, eyes = args
        p = self._tensor("mean", ref).expand(b, -1, -1)
        if identity is not None:
            p = p + torch.einsum("bk,kpc->bpc", identity, self._tensor("identity_basis", ref))
        if expression is not None:
            p = p + torch.einsum("be,epc->bpc", expression,
                                 self._tensor("expression_basis", ref))
        nv = self.num_vertices
        v, joints = p[:, :nv], p[:, nv:]
        moves = []
        if jaw is not None:
            moves.append((jaw, joints[:, 0], self._tensor("jaw_weights", ref)))
        if eyes is not None:
            ew = self._tensor("eye_weights", ref)
            moves += [(eyes[:, i], joints[:, 1 + i], ew[i]) for i in range(2)]
        for rotvec, pivot, weights in moves:
            r = rotvec_to_matrix(rotvec)
            rel = v - pivot[:, None]
            v = v + weights[None, :, None] * (torch.einsum("bij,bvj->bvi", r, rel) - rel)
        return torch.cat((v, joints), dim=1)

    def _tensor(self, name: str, like: torch.Tensor) -> torch.Tensor:
        """A float32 tensor of an array attribute on ``like``'s device (made once per device)."""
        key = (name, str(like.device))
        if key not in self._tensors:
            import torch

            self._tensors[key] = torch.as_tensor(np.asarray(getattr(self, name), np.float32),
                                                 device=like.device)
        return self._tensors[key]


def head_to_world(bone_transforms, rest_bone_transforms, head: int):
    """The rigid map from the head frame into a posed body (world frame).

    Args:
        bone_transforms: (B, J, 4, 4) bone-local -> world of the posed bones, e.g.
            :attr:`avatar.body.model.BodyOutput.bone_transforms`.
        rest_bone_transforms: (B, J, 4, 4) the same in the rest pose (``rest_bone_transforms``).
        head: index of the ``head`` bone (``BodyModel.bone("head")``).

    Returns:
        (B, 4, 4) ``T_head @ inv(T_head_rest) @ translate(o)`` with ``o`` the rest head joint:
        ``world = M[:, :3, :3] @ p + M[:, :3, 3]`` for head-frame points ``p``; numpy or torch
        as the inputs.
    """
    if is_tensor(bone_transforms):
        import torch

        rest = torch.as_tensor(rest_bone_transforms, dtype=bone_transforms.dtype,
                               device=bone_transforms.device)[:, head]
        shift = torch.eye(4, dtype=rest.dtype, device=rest.device).repeat(len(rest), 1, 1)
        shift[:, :3, 3] = rest[:, :3, 3]
        return bone_transforms[:, head] @ torch.linalg.inv(rest) @ shift
    posed = np.asarray(bone_transforms, np.float64)[:, head]
    rest = np.asarray(rest_bone_transforms, np.float64)[:, head]
    shift = np.tile(np.eye(4), (len(rest), 1, 1))
    shift[:, :3, 3] = rest[:, :3, 3]
    return posed @ np.linalg.inv(rest) @ shift


@functools.lru_cache(maxsize=1)
def load_face_model() -> FaceModel:
    """The process-wide face model from :data:`MODEL_PATH` (read on first use, not at import)."""
    return FaceModel.load()

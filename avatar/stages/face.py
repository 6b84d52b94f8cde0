"""The face stage of ``avatar build``: crop -> regressor -> landmark fit -> detail -> placement.

Which steps run is the scene plan's decision (:mod:`avatar.stages.plan`); within the stage,
without a regressor installed (or a crop mostly outside the photo) the fit starts from the mean
head aligned to the landmarks; without detail the fused face is the fitted head's coarse
surface.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from avatar.config import FaceConfig
from avatar.face.params import crop_window, face_crop


@dataclass(frozen=True, eq=False)
class FaceStage:
    """What the face stage made.

    Attributes:
        fit: the :class:`~avatar.fitting.face.FaceFit` (photo pixels).
        start_params: the regressor's parameters in photo pixels, or None (no regressor).
        detail: the detailed face surface (head frame) or None.
        placed: the :class:`~avatar.stages.fuse.PlacedFace` (world frame).
        seconds: wall time per step (crop, regressor, fit, detail, place).
        landmarks: (478, 3) float32 the MediaPipe landmarks fitted (photo pixels).
        notes: why an optional step did not run (step -> reason).
    """

    fit: object
    start_params: object
    detail: object
    placed: object
    crop_inside: float
    landmarks: np.ndarray | None = None
    seconds: dict = field(default_factory=dict)
    notes: dict = field(default_factory=dict)

    def translated(self, offset: np.ndarray) -> "FaceStage":
        """The same stage with the placed face moved by ``offset`` (3,) metres."""
        return replace(self, placed=self.placed.translated(offset))

    def report(self) -> dict:
        out = {"fit": self.fit.report(), "crop_inside": round(self.crop_inside, 3),
               "regressor": self.start_params is not None, "detail": self.detail is not None,
               "morph_targets": list(self.placed.morph_names),
               "scale_to_body": round(float(np.cbrt(np.linalg.det(
                   self.placed.transform[:3, :3]))), 4),
               "seconds": {k: round(v, 4) for k, v in self.seconds.items()}}
        if self.notes:
            out["notes"] = dict(self.notes)
        return out


def regressor_available(config: FaceConfig) -> bool:
    """Whether the configured face regressor is installed (``models/registry.json``)."""
    from avatar.registry import installed

    return installed(config.regressor, "face")


def detail_available(config: FaceConfig) -> bool:
    """Whether the configured face detail network is installed."""
    from avatar.registry import installed

    return installed(config.detail_network, "face_detail")


def run_face(rgb: np.ndarray, landmarks: np.ndarray, camera, head_origin: np.ndarray,
             config: FaceConfig = FaceConfig(), detail: bool = True) -> FaceStage:
    """Fit and place the face of one person.

    Args:
        rgb: (H, W, 3) uint8 the processed photo.
        landmarks: (478, 3) MediaPipe face-mesh landmarks in its pixels.
        camera: the build's :class:`avatar.fitting.body.Camera` (its scale is shared with
            the face fit when ``config.share_scale``; the face is placed through it).
        head_origin: (3,) world metres, the fitted body's head joint.
        config: :class:`~avatar.config.FaceConfig`.
        detail: run the detail step: the plan's decision (it checked the configuration, the
            face's size in pixels and that a detail network is installed).

    Returns:
        :class:`FaceStage`.

    Raises:
        FitError: the landmark fit failed; DependencyError: an installed model is damaged.
    """
    from avatar.face.model import load_face_model
    from avatar.fitting.face import fit_face
    from avatar.stages.fuse import place_face

    seconds, notes = {}, {}
    clock = [time.perf_counter()]

    def done(step):
        now = time.perf_counter()
        seconds[step] = now - clock[0]
        clock[0] = now

    model = load_face_model()
    crop = face_crop(rgb, *crop_window(landmarks[:, :2]))
    done("crop")
    start = None
    if not regressor_available(config):
        notes["regressor"] = "no face regressor installed: the fit starts from the mean head"
    elif crop.inside < config.min_crop_inside:
        notes["regressor"] = (f"only {crop.inside:.0%} of the face crop is inside the photo: the "
                              "fit starts from the mean head")
    else:
        from avatar.face.regressor import load_face_regressor

        start = crop.to_photo(load_face_regressor(config.regressor).predict(crop))
        done("regressor")
    fit = fit_face(model, landmarks, start, config,
                   scale=camera.scale if config.share_scale else None)
    done("fit")
    surface = None
    if detail:
        from avatar.face.detail import detail_surface, load_detail_network

        head = model.vertices(fit.params.identity[None], fit.params.expression[None],
                              fit.params.jaw[None], fit.params.eyes[None])[0]
        surface = detail_surface(load_detail_network(config.detail_network), rgb, fit.params,
                                 head)
        done("detail")
    placed = place_face(model, fit.params, camera, head_origin, config, surface)
    done("place")
    return FaceStage(fit=fit, start_params=start, detail=surface, placed=placed,
                     crop_inside=crop.inside, landmarks=np.asarray(landmarks, np.float32),
                     seconds=seconds, notes=notes)

"""The face regressor at run time: a 224 px face crop -> :class:`avatar.face.params.FaceParams`.

The shipped network (``models/weights/face_regressor.onnx``, trained by
``scripts/train_face.py`` on :mod:`avatar.synth.heads` heads; architecture in
:mod:`avatar.models.face`) runs through onnxruntime; :class:`TorchFaceRegressor` wraps the
torch module with the same interface (training checks, parity tests).

Usage::

    centre, side = crop_window(landmarks_478_px)        # MediaPipe's landmarks in the photo
    crop = face_crop(rgb, centre, side)                 # avatar.face.params
    params = load_face_regressor().predict(crop)        # crop pixels
    params_photo = crop.to_photo(params)                # photo pixels

Parameters are those of :class:`FaceParams` (head frame of :mod:`avatar.face.model`, view frame
of :mod:`avatar.face.params`); ``identity`` holds the first Ki (the config's ``identity``)
coefficients, ``jaw`` is zero (the default rig has no jaw bone).
"""

from __future__ import annotations

import functools
import logging

import numpy as np

from avatar.errors import DependencyError
from avatar.face.params import CROP_SIZE, FaceCrop, FaceParams
from avatar.registry import checked_file, installed

log = logging.getLogger(__name__)

#: The registry name of the shipped regressor.
DEFAULT_NAME = "face_regressor"
#: Output names, the order of :meth:`avatar.models.face.FaceRegressor.forward`.
OUTPUTS = ("identity", "expression", "eyes", "rotation", "scale", "translation", "light",
           "albedo")


def crop_tensor(crop: FaceCrop | np.ndarray) -> np.ndarray:
    """A crop's image as the network's input: (1, 3, S, S) float32 RGB in [0, 1].

    Raises:
        ValueError: the image is not (S, S, 3) uint8 with S = :data:`CROP_SIZE`.
    """
    image = crop.image if isinstance(crop, FaceCrop) else np.asarray(crop)
    if image.shape != (CROP_SIZE, CROP_SIZE, 3) or image.dtype != np.uint8:
        raise ValueError(f"the face crop must be ({CROP_SIZE}, {CROP_SIZE}, 3) uint8 RGB (from "
                         f"avatar.face.params.face_crop), got {image.shape} {image.dtype}")
    return np.ascontiguousarray(image.transpose(2, 0, 1)[None], np.float32) / 255.0


def params_from_outputs(outputs, index: int = 0) -> FaceParams:
    """:class:`FaceParams` (crop pixels) of one item of the network's :data:`OUTPUTS` arrays."""
    o = dict(zip(OUTPUTS, (np.asarray(x, np.float32)[index] for x in outputs)))
    return FaceParams(identity=o["identity"], expression=o["expression"],
                      jaw=np.zeros(3, np.float32), eyes=o["eyes"], rotation=o["rotation"],
                      scale=float(o["scale"]), translation=o["translation"], light=o["light"],
                      albedo=o["albedo"])


class OnnxFaceRegressor:
    """The regressor's ONNX graph in onnxruntime.

    Args:
        path: the ONNX file.
        config: the :class:`avatar.models.face.FaceRegressorConfig` it was exported with (dict).
        threads: onnxruntime intra-op threads.
    """

    def __init__(self, path, config: dict, threads: int = 2) -> None:
        from avatar.registry import onnx_session

        self.session = onnx_session(path, threads)
        self.config = dict(config)
        names = tuple(o.name for o in self.session.get_outputs())
        if names != OUTPUTS:
            raise DependencyError(f"the face regressor {path} has outputs {names}, this code "
                                  f"reads {OUTPUTS}: reinstall avatar")

    def run(self, images: np.ndarray) -> list:
        """(B, 3, S, S) float32 in [0, 1] -> the :data:`OUTPUTS` arrays (B, ...)."""
        return self.session.run(None, {"image": np.ascontiguousarray(images, np.float32)})

    def warm(self) -> None:
        """Run the graph once on a black crop (its first run plans the session's memory)."""
        self.run(np.zeros((1, 3, CROP_SIZE, CROP_SIZE), np.float32))

    def predict(self, crop: FaceCrop) -> FaceParams:
        """One face crop -> its :class:`FaceParams` in the crop's pixels (use
        ``crop.to_photo`` for the photo's)."""
        return params_from_outputs(self.run(crop_tensor(crop)))


class TorchFaceRegressor:
    """The same interface as :class:`OnnxFaceRegressor` over a torch
    :class:`avatar.models.face.FaceRegressor` (training checks, parity tests)."""

    def __init__(self, net) -> None:
        self.net = net.eval()
        self.config = net.config.to_dict()

    def run(self, images: np.ndarray) -> list:
        import torch

        with torch.no_grad():
            out = self.net(torch.from_numpy(np.ascontiguousarray(images, np.float32)))
        return [t.numpy() for t in out]

    def predict(self, crop: FaceCrop) -> FaceParams:
        return params_from_outputs(self.run(crop_tensor(crop)))


@functools.lru_cache(maxsize=4)
def load_face_regressor(name: str = DEFAULT_NAME, threads: int = 2) -> OnnxFaceRegressor:
    """The shipped face regressor ``name`` from the registry, checked against its sha256.

    Raises:
        DependencyError: not in the registry, its file missing, or a checksum mismatch.
    """
    path, entry = checked_file(name, "face", "onnx")
    return OnnxFaceRegressor(path, entry["config"], threads)


def load_torch_face_regressor(name: str = DEFAULT_NAME) -> TorchFaceRegressor:
    """The shipped regressor's torch weights (``files.torch``), checked like the ONNX file."""
    import torch

    from avatar.models.face import FaceRegressor, FaceRegressorConfig

    path, _ = checked_file(name, "face", "torch")
    ckpt = torch.load(path, map_location="cpu")
    net = FaceRegressor(FaceRegressorConfig.from_dict(ckpt["config"]))
    net.load_state_dict(ckpt["state_dict"])
    return TorchFaceRegressor(net)


def available(name: str = DEFAULT_NAME) -> bool:
    """Whether the face regressor ``name`` is registered and its ONNX file is installed
    (the checksum is checked when it is loaded)."""
    return installed(name, "face")

"""Loading the input photo.

:func:`load_image` turns a photo file (JPEG, PNG, WebP, BMP, TIFF) or an array into an upright
8-bit RGB image plus its alpha channel when it has a meaningful one. Every way a file can be
unusable ends in one of the typed errors of :mod:`avatar.errors`, with a message that names the
file, says what was wrong and what to do.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import ExifTags, Image, ImageFile, ImageOps

from avatar.config import InputConfig
from avatar.errors import (
    CorruptImageError,
    ImageNotFoundError,
    ImageTooLargeError,
    ImageTooSmallError,
    NotAnImageError,
)

__all__ = ["SUPPORTED_FORMATS", "LoadedImage", "load_image"]

log = logging.getLogger(__name__)

SUPPORTED_FORMATS: tuple[str, ...] = ("JPEG", "PNG", "WEBP", "BMP", "TIFF")
_SUPPORTED_TEXT = "JPEG, PNG, WebP, BMP, TIFF"
_FORMAT_ALIASES = {"MPO": "JPEG"}  # multi-picture JPEGs from phones and cameras

# Leading bytes of the supported formats, to tell a damaged file from a file of another kind.
_MAGIC: tuple[tuple[bytes, str], ...] = (
    (b"\xff\xd8\xff", "JPEG"),
    (b"\x89PNG\r\n\x1a\n", "PNG"),
    (b"BM", "BMP"),
    (b"II*\x00", "TIFF"),
    (b"MM\x00*", "TIFF"),
    (b"II+\x00", "TIFF"),
    (b"MM\x00+", "TIFF"),
)

# Pillow transposition of each EXIF orientation, as array operations (for the 16-bit PNG path,
# whose pixels come from OpenCV rather than Pillow).
EXIF_ORIENTATIONS: dict[int, Callable[[np.ndarray], np.ndarray]] = {
    2: lambda a: a[:, ::-1],
    3: lambda a: a[::-1, ::-1],
    4: lambda a: a[::-1],
    5: lambda a: a.swapaxes(0, 1),
    6: lambda a: np.rot90(a, -1),
    7: lambda a: a[::-1, ::-1].swapaxes(0, 1),
    8: lambda a: np.rot90(a, 1),
}

_DECODE_ERRORS = (OSError, SyntaxError, ValueError, EOFError)
_PILLOW_LOCK = threading.Lock()


@dataclass(frozen=True, eq=False)
class LoadedImage:
    """A decoded photo.

    Attributes
    ----------
    rgb : np.ndarray
        ``(H, W, 3)`` uint8, RGB order, EXIF orientation applied.
    alpha : np.ndarray or None
        ``(H, W)`` uint8 alpha channel (255 = opaque) when the source had one with at least one
        pixel below 255; ``None`` otherwise.
    path : Path or None
        The file it was read from; ``None`` for an array input.
    format : str
        ``"JPEG"``, ``"PNG"``, ``"WEBP"``, ``"BMP"``, ``"TIFF"``, or ``"ARRAY"`` for an array input.
    mode : str
        The source's Pillow mode before conversion (``"RGB"``, ``"L"``, ``"P"``, ``"I;16"``,
        ``"CMYK"`` ...); for an array input ``"L"``, ``"RGB"`` or ``"RGBA"``.
    """

    rgb: np.ndarray
    alpha: np.ndarray | None
    path: Path | None
    format: str
    mode: str

    @property
    def height(self) -> int:
        """Number of rows ``H``."""
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        """Number of columns ``W``."""
        return int(self.rgb.shape[1])


@dataclass(frozen=True, eq=False)
class Photo:
    """The photo as the build processes it.

    Attributes:
        image: the :class:`LoadedImage` as decoded (original size).
        rgb: (H, W, 3) uint8 RGB, downscaled so that its longer side is at most
            :attr:`~avatar.config.InputConfig.max_side`.
        alpha: (H, W) uint8 the alpha matte at that size, or None (no alpha, or one with so few
            or so many transparent pixels that it is not a matte).
    """

    image: LoadedImage
    rgb: np.ndarray
    alpha: np.ndarray | None


def load_photo(source: str | os.PathLike[str] | np.ndarray, config: InputConfig = InputConfig()
               ) -> Photo:
    """The load stage: :func:`load_image`, then downscaled to the processing size.

    An alpha channel counts as a matte only when 2-98 % of its pixels are transparent (a few
    transparent pixels are an editing artefact, not a cut-out person).

    Raises:
        InputError subclasses, as :func:`load_image`.
    """
    image = load_image(source, max_pixels=config.max_pixels, min_side=config.min_side)
    rgb, alpha = image.rgb, image.alpha
    scale = min(1.0, config.max_side / max(image.height, image.width))
    if scale < 1.0:
        size = (round(image.width * scale), round(image.height * scale))
        rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        alpha = None if alpha is None else cv2.resize(alpha, size, interpolation=cv2.INTER_AREA)
    if alpha is not None:
        transparent = float((alpha < 128).mean())
        if not 0.02 <= transparent <= 0.98:
            alpha = None
    return Photo(image=image, rgb=rgb, alpha=alpha)


def load_image(
    source: str | os.PathLike[str] | np.ndarray,
    *,
    max_pixels: int = 40_000_000,
    min_side: int = 64,
) -> LoadedImage:
    """Load a photo as upright 8-bit RGB (plus alpha).

    Parameters
    ----------
    source : str, os.PathLike or np.ndarray
        Path of a JPEG, PNG, WebP, BMP or TIFF file (first frame of a multi-page file), or an
        array of shape ``(H, W)``, ``(H, W, 1)``, ``(H, W, 3)`` (RGB) or ``(H, W, 4)`` (RGBA),
        dtype uint8, uint16 or float with values in ``[0, 1]``.
    max_pixels : int
        Largest accepted ``W * H``. A file's size is read from its header and checked before any
        pixel is decoded (decompression-bomb guard).
    min_side : int
        Smallest accepted length of the shorter side, in pixels.

    Returns
    -------
    LoadedImage
        ``rgb`` ``(H, W, 3)`` uint8 and ``alpha`` ``(H, W)`` uint8 or ``None``. 16-bit samples
        are scaled by 1/257 (65535 -> 255); float samples by 255.

    Raises
    ------
    ImageNotFoundError
        The path does not exist, is not a regular file or cannot be read.
    NotAnImageError
        The file is not an image in a supported format, or the array has an unusable
        shape, dtype or value range.
    CorruptImageError
        The file is empty, truncated or damaged.
    ImageTooSmallError
        The shorter side is below ``min_side``.
    ImageTooLargeError
        ``W * H`` exceeds ``max_pixels``.
    """
    if isinstance(source, np.ndarray):
        return _from_array(source, max_pixels=max_pixels, min_side=min_side)
    path = Path(source)
    head = _read_head(path)
    img, fmt = _open_and_load(path, head, max_pixels=max_pixels, min_side=min_side)
    mode = img.mode
    if fmt == "PNG" and _is_png_16bit_colour(head):
        # Pillow reduces 16-bit colour PNGs to 8 bits by truncation; OpenCV reads them exactly.
        pixels = _decode_png16(path)
        try:
            orient = EXIF_ORIENTATIONS.get(img.getexif().get(ExifTags.Base.Orientation, 1))
        except _DECODE_ERRORS as exc:
            log.warning("%s: unreadable EXIF orientation ignored (%s)", path, exc)
            orient = None
        pixels = orient(pixels) if orient else pixels
    else:
        try:
            img = ImageOps.exif_transpose(img)
        except _DECODE_ERRORS as exc:
            log.warning("%s: unreadable EXIF orientation ignored (%s)", path, exc)
        pixels = _pillow_to_u8(img)
    rgb, alpha = _split_channels(pixels)
    return LoadedImage(rgb=rgb, alpha=alpha, path=path, format=fmt, mode=mode)


# --------------------------------------------------------------------------------------------
# File path


def _read_head(path: Path) -> bytes:
    """Check that ``path`` is a readable, non-empty file and return its first 32 bytes."""
    if not path.exists():
        raise ImageNotFoundError(
            f"Image not found: {path}. Check the path and that the file exists."
        )
    if path.is_dir():
        raise ImageNotFoundError(
            f"{path} is a directory, not an image file. Pass the path of a photo."
        )
    if not path.is_file():
        raise ImageNotFoundError(f"{path} is not a regular file. Pass the path of a photo file.")
    try:
        with path.open("rb") as f:
            head = f.read(32)
    except OSError as exc:
        raise ImageNotFoundError(
            f"Cannot read image file {path}: {exc.strerror or exc}. Check the file permissions."
        ) from exc
    if not head:
        raise CorruptImageError(
            f"Image file {path} is empty (0 bytes). Re-export or re-download the photo."
        )
    return head


@contextmanager
def _pillow_guard() -> Iterator[None]:
    """Strict Pillow settings for one open-and-load, restored afterwards.

    Pillow's own pixel limit is switched off because :func:`_open_and_load` checks the header
    size against ``max_pixels`` itself, before decoding; truncated files must fail, not load
    half grey. Both settings are module globals of Pillow, hence the lock.
    """
    with _PILLOW_LOCK:
        saved = Image.MAX_IMAGE_PIXELS, ImageFile.LOAD_TRUNCATED_IMAGES
        Image.MAX_IMAGE_PIXELS, ImageFile.LOAD_TRUNCATED_IMAGES = None, False
        try:
            yield
        finally:
            Image.MAX_IMAGE_PIXELS, ImageFile.LOAD_TRUNCATED_IMAGES = saved


def _open_and_load(
    path: Path, head: bytes, *, max_pixels: int, min_side: int
) -> tuple[Image.Image, str]:
    """Open ``path`` with Pillow, check format and header size, then decode the first frame."""
    with _pillow_guard():
        try:
            with Image.open(path) as img:
                fmt = _FORMAT_ALIASES.get(img.format or "", img.format or "unknown")
                if fmt not in SUPPORTED_FORMATS:
                    raise NotAnImageError(
                        f"{path} is a {fmt} image, which is not supported. Supported formats: "
                        f"{_SUPPORTED_TEXT}; convert the photo to one of these."
                    )
                _check_size(str(path), *img.size, max_pixels=max_pixels, min_side=min_side)
                img.load()
                return img, fmt
        except Image.UnidentifiedImageError as exc:
            claimed = _sniff(head)
            if claimed:
                raise CorruptImageError(
                    f"Image file {path} starts like a {claimed} file but cannot be decoded: it is "
                    "truncated or damaged. Re-export or re-download the photo."
                ) from exc
            raise NotAnImageError(
                f"{path} is not an image file (or not one in a supported format). Supported "
                f"formats: {_SUPPORTED_TEXT}; pass a photo in one of these."
            ) from exc
        except Image.DecompressionBombError as exc:
            raise ImageTooLargeError(
                f"Image {path} is too large ({exc}); downscale the photo, or pass a larger "
                "max_pixels."
            ) from exc
        except _DECODE_ERRORS as exc:
            raise CorruptImageError(
                f"Image file {path} is truncated or damaged and cannot be decoded ({exc}). "
                "Re-export or re-download the photo."
            ) from exc


def _sniff(head: bytes) -> str | None:
    """Name of the supported format whose signature ``head`` starts with, or ``None``."""
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "WEBP"
    return next((fmt for magic, fmt in _MAGIC if head.startswith(magic)), None)


def _is_png_16bit_colour(head: bytes) -> bool:
    """Whether a PNG's IHDR declares 16 bits per sample with colour and/or alpha.

    16-bit grayscale (colour type 0) is left to Pillow, which reads it exactly as ``I;16``.
    """
    return len(head) >= 26 and head[12:16] == b"IHDR" and head[24] == 16 and head[25] in (2, 4, 6)


def _decode_png16(path: Path) -> np.ndarray:
    """Decode a 16-bit colour PNG with OpenCV.

    Returns
    -------
    np.ndarray
        ``(H, W)``, ``(H, W, 3)`` RGB or ``(H, W, 4)`` RGBA, uint8.
    """
    arr = cv2.imdecode(np.fromfile(path, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None or arr.dtype != np.uint16:
        raise CorruptImageError(
            f"Image file {path} is a 16-bit PNG that cannot be decoded: it is truncated or "
            "damaged. Re-export or re-download the photo."
        )
    if arr.ndim == 3:
        arr = cv2.cvtColor(arr, cv2.COLOR_BGR2RGB if arr.shape[2] == 3 else cv2.COLOR_BGRA2RGBA)
    return _u16_to_u8(arr)


def _pillow_to_u8(img: Image.Image) -> np.ndarray:
    """Pixels of a loaded Pillow image as uint8 ``(H, W, 3)`` RGB or ``(H, W, 4)`` RGBA.

    High-bit-depth grayscale (``I;16*``, ``I``) is scaled by 1/257; ``F`` is scaled by 255 when
    its values lie in ``[0, 1]`` and clipped to ``[0, 255]`` otherwise.
    """
    if img.mode.startswith("I") or img.mode == "F":
        values = np.nan_to_num(np.asarray(img, dtype=np.float64))
        if img.mode == "F":
            scaled = values * 255.0 if values.size and values.max() <= 1.0 else values
            gray = np.clip(np.rint(scaled), 0, 255).astype(np.uint8)
        else:
            gray = _u16_to_u8(values)
        return np.repeat(gray[..., None], 3, axis=2)
    bands = img.getbands()
    if "A" in bands or "a" in bands or "transparency" in img.info:
        return np.array(img.convert("RGBA"))
    return np.array(img.convert("RGB"))


# --------------------------------------------------------------------------------------------
# Arrays and shared helpers


def _from_array(arr: np.ndarray, *, max_pixels: int, min_side: int) -> LoadedImage:
    """Validate and convert an array input (see :func:`load_image`)."""
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if not (arr.ndim == 2 or (arr.ndim == 3 and arr.shape[2] in (3, 4))):
        raise NotAnImageError(
            f"Image array has shape {arr.shape}; pass (H, W), (H, W, 3) RGB or (H, W, 4) RGBA."
        )
    _check_size("<array>", arr.shape[1], arr.shape[0], max_pixels=max_pixels, min_side=min_side)
    if arr.dtype == np.uint8:
        pixels = arr
    elif arr.dtype == np.uint16:
        pixels = _u16_to_u8(arr)
    elif np.issubdtype(arr.dtype, np.floating):
        if not np.isfinite(arr).all() or arr.min() < 0.0 or arr.max() > 1.0:
            raise NotAnImageError(
                "Float image array must hold finite values in [0, 1]; scale it (e.g. divide "
                "0-255 data by 255) or pass uint8."
            )
        pixels = np.rint(arr * 255.0).astype(np.uint8)
    else:
        raise NotAnImageError(
            f"Image array has dtype {arr.dtype}; pass uint8, uint16 or float in [0, 1]."
        )
    rgb, alpha = _split_channels(pixels)
    mode = {2: "L", 3: "RGB", 4: "RGBA"}[arr.ndim if arr.ndim == 2 else arr.shape[2]]
    return LoadedImage(rgb=rgb, alpha=alpha, path=None, format="ARRAY", mode=mode)


def _check_size(label: str, width: int, height: int, *, max_pixels: int, min_side: int) -> None:
    """Raise the typed error when ``width x height`` is outside the accepted range."""
    if width * height > max_pixels:
        raise ImageTooLargeError(
            f"Image {label} is {width}x{height} = {width * height:,} pixels, more than the limit "
            f"of {max_pixels:,} pixels. Downscale the photo, or pass a larger max_pixels."
        )
    if min(width, height) < min_side:
        raise ImageTooSmallError(
            f"Image {label} is {width}x{height} pixels, too small: its shorter side must be at "
            f"least {min_side} pixels. Use a larger photo of the person."
        )


def _u16_to_u8(values: np.ndarray) -> np.ndarray:
    """Scale 16-bit samples to 8 bits with rounding (0 -> 0, 32896 -> 128, 65535 -> 255)."""
    v = np.clip(values, 0, 65535).astype(np.uint32)
    return ((v + 128) // 257).astype(np.uint8)


def _split_channels(pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Split uint8 ``(H, W)``, ``(H, W, 3)`` or ``(H, W, 4)`` into RGB and non-trivial alpha.

    Returns
    -------
    rgb : np.ndarray
        ``(H, W, 3)`` uint8, C-contiguous, owning its memory.
    alpha : np.ndarray or None
        ``(H, W)`` uint8, or ``None`` when absent or fully opaque.
    """
    if pixels.ndim == 2:
        return np.repeat(pixels[..., None], 3, axis=2), None
    rgb = np.array(pixels[..., :3], dtype=np.uint8, order="C")
    if pixels.shape[2] == 3:
        return rgb, None
    alpha = np.array(pixels[..., 3], dtype=np.uint8, order="C")
    return rgb, (alpha if (alpha < 255).any() else None)

"""Tests of avatar.stages.io.load_image. Every test file is built in tmp_path."""

from __future__ import annotations

import re
import struct
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image, ImageFile

from avatar.errors import (
    CorruptImageError,
    ImageNotFoundError,
    ImageTooLargeError,
    ImageTooSmallError,
    NotAnImageError,
)
from avatar.stages.io import EXIF_ORIENTATIONS, LoadedImage, load_image

H, W = 80, 96


def _colour_array(h: int = H, w: int = W) -> np.ndarray:
    """Smooth (h, w, 3) uint8 gradient, distinct in each channel (compresses well, lossy-safe)."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x * 255 // (w - 1), y * 255 // (h - 1), np.full_like(x, 90)], -1).astype(
        np.uint8
    )


def _save(tmp_path: Path, name: str, img: Image.Image, **kwargs) -> Path:
    path = tmp_path / name
    img.save(path, **kwargs)
    return path


def _path_re(path: Path) -> str:
    return re.escape(str(path))


# ------------------------------------------------------------------------------------------------
# Formats and modes


@pytest.mark.parametrize(
    ("name", "fmt", "lossless"),
    [
        ("a.jpg", "JPEG", False),
        ("a.png", "PNG", True),
        ("a.webp", "WEBP", False),
        ("a.bmp", "BMP", True),
        ("a.tif", "TIFF", True),
    ],
)
def test_format_round_trip(tmp_path: Path, name: str, fmt: str, lossless: bool) -> None:
    src = _colour_array()
    path = _save(tmp_path, name, Image.fromarray(src))
    out = load_image(path)
    assert isinstance(out, LoadedImage)
    assert out.rgb.shape == (H, W, 3) and out.rgb.dtype == np.uint8
    assert (out.height, out.width) == (H, W)
    assert out.alpha is None
    assert out.format == fmt and out.mode == "RGB" and out.path == path
    diff = np.abs(out.rgb.astype(int) - src).mean()
    assert diff == 0 if lossless else diff < 6


def test_str_path_accepted(tmp_path: Path) -> None:
    path = _save(tmp_path, "a.png", Image.fromarray(_colour_array()))
    assert load_image(str(path)).path == path


def test_exif_orientation_6_rotates_clockwise(tmp_path: Path) -> None:
    arr = np.full((60, 100, 3), 128, np.uint8)  # 100 wide, 60 high
    arr[:20, :20] = (255, 0, 0)  # red top-left corner
    exif = Image.Exif()
    exif[0x0112] = 6  # display = rotate 90 degrees clockwise
    path = _save(tmp_path, "rot.jpg", Image.fromarray(arr), exif=exif.tobytes(), quality=95)
    out = load_image(path, min_side=32)  # 60 px is below the default minimum of 64
    assert out.rgb.shape == (100, 60, 3)
    top_right, top_left = out.rgb[5, 55].astype(int), out.rgb[5, 5].astype(int)
    assert top_right[0] > 200 and top_right[1] < 60 and top_right[2] < 60
    assert np.abs(top_left - 128).max() < 20


def test_orientation_table_matches_pillow() -> None:
    arr = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    img = Image.fromarray(arr)
    t = Image.Transpose
    pillow = {2: t.FLIP_LEFT_RIGHT, 3: t.ROTATE_180, 4: t.FLIP_TOP_BOTTOM, 5: t.TRANSPOSE,
              6: t.ROTATE_270, 7: t.TRANSVERSE, 8: t.ROTATE_90}  # as in ImageOps.exif_transpose
    for orientation, method in pillow.items():
        assert np.array_equal(EXIF_ORIENTATIONS[orientation](arr), np.asarray(img.transpose(method)))


def test_grayscale(tmp_path: Path) -> None:
    gray = _colour_array()[..., 0]
    out = load_image(_save(tmp_path, "g.png", Image.fromarray(gray)))
    assert out.mode == "L" and out.alpha is None
    assert all(np.array_equal(out.rgb[..., c], gray) for c in range(3))


def test_one_bit(tmp_path: Path) -> None:
    bits = np.zeros((H, W), bool)
    bits[:, W // 2 :] = True
    out = load_image(_save(tmp_path, "b.png", Image.fromarray(bits)))
    assert out.mode == "1"
    assert out.rgb[0, 0].tolist() == [0, 0, 0] and out.rgb[0, -1].tolist() == [255, 255, 255]


def test_la_alpha(tmp_path: Path) -> None:
    la = np.zeros((H, W, 2), np.uint8)
    la[..., 0], la[..., 1] = 200, 255
    la[:10, :10, 1] = 0
    out = load_image(_save(tmp_path, "la.png", Image.fromarray(la, "LA")))
    assert out.mode == "LA" and out.alpha is not None
    assert out.alpha[:10, :10].max() == 0 and out.alpha[10:].min() == 255
    assert out.rgb[50, 50].tolist() == [200, 200, 200]


def _palette_image() -> Image.Image:
    idx = np.ones((H, W), np.uint8)
    idx[:, : W // 2] = 0
    img = Image.fromarray(idx, "P")
    img.putpalette([0, 0, 0, 0, 255, 0] + [0] * 762)
    return img


def test_palette_with_transparency(tmp_path: Path) -> None:
    out = load_image(_save(tmp_path, "p.png", _palette_image(), transparency=0))
    assert out.mode == "P" and out.alpha is not None
    assert out.alpha[:, : W // 2].max() == 0 and out.alpha[:, W // 2 :].min() == 255
    assert out.rgb[0, -1].tolist() == [0, 255, 0]


def test_palette_without_transparency(tmp_path: Path) -> None:
    out = load_image(_save(tmp_path, "p.png", _palette_image()))
    assert out.mode == "P" and out.alpha is None
    assert out.rgb[0, -1].tolist() == [0, 255, 0]


def test_rgba_opaque_has_no_alpha(tmp_path: Path) -> None:
    rgba = np.dstack([_colour_array(), np.full((H, W), 255, np.uint8)])
    out = load_image(_save(tmp_path, "o.png", Image.fromarray(rgba, "RGBA")))
    assert out.mode == "RGBA" and out.alpha is None
    assert np.array_equal(out.rgb, rgba[..., :3])


def test_rgba_transparent_region(tmp_path: Path) -> None:
    rgba = np.dstack([_colour_array(), np.full((H, W), 255, np.uint8)])
    rgba[20:40, 30:50, 3] = 0
    out = load_image(_save(tmp_path, "t.png", Image.fromarray(rgba, "RGBA")))
    assert out.alpha is not None and out.alpha.shape == (H, W) and out.alpha.dtype == np.uint8
    assert np.array_equal(out.alpha, rgba[..., 3])


def test_cmyk_jpeg(tmp_path: Path) -> None:
    img = Image.new("CMYK", (W, H), (0, 255, 255, 0))  # pure red in CMYK
    out = load_image(_save(tmp_path, "c.jpg", img, quality=95))
    assert out.mode == "CMYK" and out.format == "JPEG" and out.rgb.shape == (H, W, 3)
    r, g, b = out.rgb[H // 2, W // 2].astype(int)
    assert r > 200 and g < 60 and b < 60


def test_16bit_grayscale_png_is_scaled(tmp_path: Path) -> None:
    arr = np.full((H, W), 65535, np.uint16)
    arr[:, W // 2 :] = 32896
    out = load_image(_save(tmp_path, "g16.png", Image.fromarray(arr)))
    assert out.mode.startswith("I")
    assert out.rgb[0, 0].tolist() == [255, 255, 255]
    assert np.abs(out.rgb[0, -1].astype(int) - 128).max() <= 1


def test_float_tiff_is_scaled(tmp_path: Path) -> None:
    arr = np.full((H, W), 0.5, np.float32)
    arr[:, : W // 2] = 1.0
    out = load_image(_save(tmp_path, "f.tif", Image.fromarray(arr, "F")))
    assert out.mode == "F"
    assert out.rgb[0, 0].tolist() == [255, 255, 255] and out.rgb[0, -1].tolist() == [128] * 3


def test_16bit_rgb_png_channel_order_and_scale(tmp_path: Path) -> None:
    bgr = np.zeros((H, W, 3), np.uint16)
    bgr[..., 0], bgr[..., 1], bgr[..., 2] = 65535, 32896, 257  # B, G, R as OpenCV stores them
    path = tmp_path / "rgb16.png"
    assert cv2.imwrite(str(path), bgr)
    out = load_image(path)
    assert out.format == "PNG" and out.rgb.dtype == np.uint8 and out.alpha is None
    assert np.unique(out.rgb.reshape(-1, 3), axis=0).tolist() == [[1, 128, 255]]


def test_16bit_rgba_png_alpha(tmp_path: Path) -> None:
    bgra = np.full((H, W, 4), 65535, np.uint16)
    bgra[..., 0] = 0  # no blue
    bgra[:10, :10, 3] = 0
    path = tmp_path / "rgba16.png"
    assert cv2.imwrite(str(path), bgra)
    out = load_image(path)
    assert out.rgb[50, 50].tolist() == [255, 255, 0]
    assert out.alpha is not None and out.alpha[:10, :10].max() == 0 and out.alpha[10:].min() == 255


def test_multipage_tiff_first_frame(tmp_path: Path) -> None:
    red, blue = (Image.new("RGB", (W, H), c) for c in ((255, 0, 0), (0, 0, 255)))
    path = _save(tmp_path, "m.tif", red, save_all=True, append_images=[blue])
    assert Image.open(path).n_frames == 2
    out = load_image(path)
    assert out.format == "TIFF" and out.rgb[0, 0].tolist() == [255, 0, 0]


# ------------------------------------------------------------------------------------------------
# Array inputs


def test_array_uint8_rgb_is_copied() -> None:
    src = _colour_array()
    out = load_image(src)
    assert out.format == "ARRAY" and out.path is None and out.mode == "RGB" and out.alpha is None
    assert np.array_equal(out.rgb, src) and not np.shares_memory(out.rgb, src)


def test_array_gray_rgba_uint16_float() -> None:
    gray = load_image(np.full((H, W), 7, np.uint8))
    assert gray.mode == "L" and gray.rgb.shape == (H, W, 3) and (gray.rgb == 7).all()

    rgba = np.dstack([_colour_array(), np.full((H, W), 255, np.uint8)])
    assert load_image(rgba).alpha is None
    rgba[0, 0, 3] = 10
    out = load_image(rgba)
    assert out.mode == "RGBA" and out.alpha is not None and out.alpha[0, 0] == 10
    assert out.rgb.flags.c_contiguous

    u16 = load_image(np.full((H, W, 3), 32896, np.uint16))
    assert u16.rgb.dtype == np.uint8 and (u16.rgb == 128).all()

    f = load_image(np.full((H, W, 3), 1.0, np.float64))
    assert (f.rgb == 255).all()


@pytest.mark.parametrize(
    ("arr", "match"),
    [
        (np.zeros((H, W, 2), np.uint8), r"shape \(80, 96, 2\)"),
        (np.zeros((H, W, 3), np.int64), "dtype int64"),
        (np.full((H, W, 3), 255.0), r"\[0, 1\]"),
        (np.full((H, W, 3), np.nan), "finite"),
    ],
)
def test_array_rejected(arr: np.ndarray, match: str) -> None:
    with pytest.raises(NotAnImageError, match=match):
        load_image(arr)


def test_array_too_small() -> None:
    with pytest.raises(ImageTooSmallError, match=r"20x10.*at least 64"):
        load_image(np.zeros((10, 20, 3), np.uint8))


# ------------------------------------------------------------------------------------------------
# Errors


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.jpg"
    with pytest.raises(ImageNotFoundError, match=f"not found: {_path_re(path)}"):
        load_image(path)


def test_directory(tmp_path: Path) -> None:
    with pytest.raises(ImageNotFoundError, match=f"{_path_re(tmp_path)} is a directory"):
        load_image(tmp_path)


def test_zero_byte_file(tmp_path: Path) -> None:
    path = tmp_path / "empty.jpg"
    path.touch()
    with pytest.raises(CorruptImageError, match=rf"{_path_re(path)} is empty \(0 bytes\)"):
        load_image(path)


def _truncated(tmp_path: Path, name: str, **kwargs) -> Path:
    noise = np.random.default_rng(1).integers(0, 256, (200, 200, 3), dtype=np.uint8)
    full = _save(tmp_path, "full_" + name, Image.fromarray(noise), **kwargs).read_bytes()
    path = tmp_path / name
    path.write_bytes(full[: len(full) // 2])
    return path


@pytest.mark.parametrize("name", ["half.jpg", "half.png"])
def test_truncated_image(tmp_path: Path, name: str) -> None:
    path = _truncated(tmp_path, name)
    with pytest.raises(CorruptImageError, match=f"{_path_re(path)} is truncated or damaged"):
        load_image(path)


def test_truncated_16bit_png(tmp_path: Path) -> None:
    noise = np.random.default_rng(2).integers(0, 65536, (100, 100, 3), dtype=np.uint16)
    full = cv2.imencode(".png", noise)[1].tobytes()
    path = tmp_path / "half16.png"
    path.write_bytes(full[: len(full) // 2])
    with pytest.raises(CorruptImageError, match="truncated or damaged"):
        load_image(path)


def test_png_signature_only_is_corrupt(tmp_path: Path) -> None:
    path = tmp_path / "sig.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 8)
    with pytest.raises(CorruptImageError, match="starts like a PNG file"):
        load_image(path)


def test_truncated_load_fails_even_if_pillow_is_set_lenient(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(ImageFile, "LOAD_TRUNCATED_IMAGES", True)
    with pytest.raises(CorruptImageError):
        load_image(_truncated(tmp_path, "half.jpg"))
    assert ImageFile.LOAD_TRUNCATED_IMAGES is True


def test_text_file_named_jpg(tmp_path: Path) -> None:
    path = tmp_path / "notes.jpg"
    path.write_text("this is not a photo\n" * 20)
    match = rf"{_path_re(path)} is not an image.*Supported formats"
    with pytest.raises(NotAnImageError, match=match):
        load_image(path)


def test_random_bytes_named_png(tmp_path: Path) -> None:
    path = tmp_path / "noise.png"
    path.write_bytes(np.random.default_rng(3).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(NotAnImageError, match="Supported formats: JPEG, PNG, WebP, BMP, TIFF"):
        load_image(path)


@pytest.mark.parametrize(("name", "fmt"), [("a.gif", "GIF"), ("a.ico", "ICO")])
def test_unsupported_image_kind(tmp_path: Path, name: str, fmt: str) -> None:
    path = _save(tmp_path, name, Image.fromarray(_colour_array(64, 64)))
    with pytest.raises(NotAnImageError, match=rf"is a {fmt} image, which is not supported.*JPEG"):
        load_image(path)


def test_too_small(tmp_path: Path) -> None:
    path = _save(tmp_path, "tiny.png", Image.new("RGB", (20, 20)))
    with pytest.raises(ImageTooSmallError, match=rf"{_path_re(path)} is 20x20 .*at least 64"):
        load_image(path)
    assert load_image(path, min_side=16).rgb.shape == (20, 20, 3)


def _png_declaring(tmp_path: Path, width: int, height: int) -> Path:
    """A real 8x8 PNG whose IHDR is patched to declare ``width x height`` (valid CRC)."""
    data = bytearray(_save(tmp_path, "small.png", Image.new("RGB", (8, 8))).read_bytes())
    assert data[12:16] == b"IHDR"
    data[16:24] = struct.pack(">II", width, height)
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    path = tmp_path / "bomb.png"
    path.write_bytes(bytes(data))
    return path


def test_decompression_bomb_header(tmp_path: Path) -> None:
    path = _png_declaring(tmp_path, 20000, 20000)
    limit, truncated = Image.MAX_IMAGE_PIXELS, ImageFile.LOAD_TRUNCATED_IMAGES
    start = time.perf_counter()
    with pytest.raises(
        ImageTooLargeError, match=r"20000x20000 = 400,000,000 pixels.*40,000,000.*max_pixels"
    ):
        load_image(path)
    assert time.perf_counter() - start < 1.0
    assert (Image.MAX_IMAGE_PIXELS, ImageFile.LOAD_TRUNCATED_IMAGES) == (limit, truncated)


def test_max_pixels_on_real_image(tmp_path: Path) -> None:
    path = _save(tmp_path, "big.png", Image.fromarray(_colour_array(300, 300)))
    with pytest.raises(ImageTooLargeError, match=r"300x300 = 90,000 pixels.*10,000.*max_pixels"):
        load_image(path, max_pixels=10_000)


def test_own_limit_replaces_pillows(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 1000)  # Pillow alone would refuse 300x300
    path = _save(tmp_path, "big.png", Image.fromarray(_colour_array(300, 300)))
    assert load_image(path).rgb.shape == (300, 300, 3)
    assert Image.MAX_IMAGE_PIXELS == 1000

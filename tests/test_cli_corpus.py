"""Bad-input corpus for ``avatar build``, run in-process through :func:`avatar.cli.main`.

Each case has one expected outcome: a typed error (its exit code, ONE stderr line starting with
``error:`` whose key words are pinned, no traceback, no file written), or exit 0 with a valid
output (GLB, report JSON, watertight mesh). Every input is made in ``tmp_path`` from the photos
that ship with scikit-image or with the repository.

Full builds are the expensive part (~6 s each on two cores): valid-output cases use
``--preset fast --no-renders`` except one balanced build with renders.
"""

from __future__ import annotations

import io
import json
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image
from skimage import data as skdata

from avatar.cli import main
from avatar.errors import (
    CorruptImageError,
    ImageNotFoundError,
    ImageTooLargeError,
    ImageTooSmallError,
    NoPersonError,
    NotAnImageError,
    OutputExistsError,
    OutputNotWritableError,
    PersonIndexError,
)

RYOTA = Path(__file__).resolve().parents[1] / "avatar" / "data" / "samples" / "ryota.png"
FAST = ("--preset", "fast", "--no-renders")


# ------------------------------------------------------------------------------------------------
# Helpers


def _astronaut() -> np.ndarray:
    return skdata.astronaut()


def _ryota_rgb() -> np.ndarray:
    return np.array(Image.open(RYOTA).convert("RGB"))


def _save(path: Path, rgb: np.ndarray, **kwargs) -> Path:
    Image.fromarray(rgb).save(path, **kwargs)
    return path


def _encoded(rgb: np.ndarray, fmt: str, **kwargs) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format=fmt, **kwargs)
    return buf.getvalue()


def _composite(second_top: int = 160) -> np.ndarray:
    """Two people on grey: the astronaut at full size on the left, a half-size copy on the right.

    ``second_top`` is the row of the copy's top edge. MediaPipe's full-range face detector finds
    the copy's ~50 px face only for some placements (see ``test_several_people_bottom_aligned``);
    160 lies in the middle of the range (96..224) where it is found.
    """
    ast = _astronaut()
    canvas = np.full((512, 768, 3), 128, np.uint8)
    canvas[:, :512] = ast
    canvas[second_top:second_top + 256, 512:] = cv2.resize(ast, (256, 256),
                                                           interpolation=cv2.INTER_AREA)
    return canvas


def _bomb_png(path: Path, width: int = 30000, height: int = 30000) -> Path:
    """A tiny valid PNG whose IHDR is patched to declare ``width`` x ``height`` (CRC fixed)."""
    raw = bytearray(_encoded(np.zeros((8, 8, 3), np.uint8), "PNG"))
    assert raw[12:16] == b"IHDR"
    raw[16:24] = struct.pack(">II", width, height)
    raw[29:33] = struct.pack(">I", zlib.crc32(bytes(raw[12:29])) & 0xFFFFFFFF)
    path.write_bytes(bytes(raw))
    return path


def _run(capsys, *argv: str, quiet: bool = True) -> tuple[int, str, str]:
    """``main(["build", *argv, "--quiet"])`` -> (exit code, stdout, stderr)."""
    capsys.readouterr()
    try:
        rc = main(["build", *argv, *(["--quiet"] if quiet else [])])
    except SystemExit as exc:  # argparse
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


def _assert_one_error_line(err: str, *words: str) -> str:
    assert "Traceback" not in err, err
    assert "internal error" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one stderr line, got {lines!r}"
    line = lines[0]
    assert line.startswith("error: "), line
    for word in words:
        assert word.lower() in line.lower(), f"{word!r} not in {line!r}"
    return line


def _assert_nothing_written(out_dir: Path, tmp_path: Path) -> None:
    assert not out_dir.exists() or not any(out_dir.iterdir()), sorted(out_dir.rglob("*"))
    assert not list(tmp_path.rglob("*.part")), list(tmp_path.rglob("*.part"))


def _assert_error(capsys, tmp_path: Path, argv, code: int, *words: str,
                  out_dir: Path | None = None) -> str:
    out_dir = out_dir or tmp_path / "out"
    rc, out, err = _run(capsys, *argv, "-o", str(out_dir))
    assert rc == code, (rc, err)
    assert out == ""
    line = _assert_one_error_line(err, *words)
    _assert_nothing_written(out_dir, tmp_path)
    return line


def _assert_valid(out_dir: Path, name: str, glb: bool = True) -> dict:
    if glb:
        path = out_dir / f"{name}.glb"
        assert path.is_file() and path.stat().st_size > 0
        assert path.read_bytes()[:4] == b"glTF"
    report = json.loads((out_dir / f"{name}.report.json").read_text())
    assert report["mesh"]["watertight"] is True
    assert report["mesh"]["finite"] is True and report["mesh"]["faces"] > 0
    assert not list(out_dir.rglob("*.part"))
    return report


def _build_ok(capsys, photo: Path, out_dir: Path, *extra: str) -> tuple[str, dict]:
    rc, out, err = _run(capsys, str(photo), "-o", str(out_dir), *extra)
    assert rc == 0, err
    assert "Traceback" not in err and "error" not in err, err
    name = extra[extra.index("--name") + 1] if "--name" in extra else photo.stem
    return name, _assert_valid(out_dir, name, glb="--format" not in extra)


# ------------------------------------------------------------------------------------------------
# Unusable photos: typed InputError (exit 2) before anything is computed


def _missing(tmp: Path) -> Path:
    return tmp / "missing.jpg"


def _directory(tmp: Path) -> Path:
    (tmp / "folder.jpg").mkdir()
    return tmp / "folder.jpg"


def _zero_bytes(tmp: Path) -> Path:
    (tmp / "empty.jpg").write_bytes(b"")
    return tmp / "empty.jpg"


def _truncated_jpeg(tmp: Path) -> Path:
    blob = _encoded(_astronaut(), "JPEG", quality=90)
    (tmp / "truncated.jpg").write_bytes(blob[: int(0.4 * len(blob))])
    return tmp / "truncated.jpg"


def _truncated_png(tmp: Path) -> Path:
    blob = _encoded(_astronaut(), "PNG")
    (tmp / "truncated.png").write_bytes(blob[: int(0.4 * len(blob))])
    return tmp / "truncated.png"


def _text_as_jpeg(tmp: Path) -> Path:
    (tmp / "photo.jpg").write_text("This is a text file, not a photo.\n" * 20)
    return tmp / "photo.jpg"


def _random_bytes(tmp: Path) -> Path:
    blob = np.random.default_rng(1234).integers(0, 256, 8192, dtype=np.uint8).tobytes()
    (tmp / "noise.png").write_bytes(b"\x00" + blob)  # a zero first byte: no image signature
    return tmp / "noise.png"


def _gif(tmp: Path) -> Path:
    return _save(tmp / "astronaut.gif", _astronaut(), format="GIF")


def _tiny(tmp: Path) -> Path:
    small = cv2.resize(_astronaut(), (40, 40), interpolation=cv2.INTER_AREA)
    return _save(tmp / "tiny.png", small)


def _bomb(tmp: Path) -> Path:
    return _bomb_png(tmp / "bomb.png")


INPUT_ERRORS = {
    # id: (make photo, exit code, key words of the error line)
    "missing_file": (_missing, ImageNotFoundError.exit_code, ("not found", "missing.jpg")),
    "directory": (_directory, ImageNotFoundError.exit_code, ("folder.jpg", "is a directory")),
    "zero_byte_jpg": (_zero_bytes, CorruptImageError.exit_code, ("empty.jpg", "empty", "0 bytes")),
    "truncated_jpeg": (_truncated_jpeg, CorruptImageError.exit_code,
                       ("truncated.jpg", "truncated")),
    "truncated_png": (_truncated_png, CorruptImageError.exit_code, ("truncated.png", "truncated")),
    "text_as_jpg": (_text_as_jpeg, NotAnImageError.exit_code, ("photo.jpg", "not an image")),
    "random_bytes_png": (_random_bytes, NotAnImageError.exit_code, ("noise.png", "not an image")),
    "gif": (_gif, NotAnImageError.exit_code, ("GIF", "not supported")),
    "too_small_40x40": (_tiny, ImageTooSmallError.exit_code, ("40x40", "too small")),
    "decompression_bomb": (_bomb, ImageTooLargeError.exit_code,
                           ("30000x30000", "more than the limit")),
}


@pytest.mark.parametrize("case", list(INPUT_ERRORS))
def test_unusable_photo(case, tmp_path, capsys):
    make, code, words = INPUT_ERRORS[case]
    photo = make(tmp_path)
    assert code == 2
    _assert_error(capsys, tmp_path, [str(photo), *FAST], code, *words)


# ------------------------------------------------------------------------------------------------
# Photos without a usable person (exit 3; detection runs, no fit)


def test_no_person_coffee(tmp_path, capsys):
    photo = _save(tmp_path / "coffee.jpg", skdata.coffee(), quality=92)
    _assert_error(capsys, tmp_path, [str(photo), *FAST], NoPersonError.exit_code, "no person")


def test_cat_is_no_person_or_valid(tmp_path, capsys, record_property):
    """Chelsea the cat: either NoPersonError or a valid avatar, never a traceback.

    Observed with mediapipe 0.10.21: no person (exit 3).
    """
    photo = _save(tmp_path / "chelsea.png", skdata.chelsea())
    out_dir = tmp_path / "out"
    rc, _, err = _run(capsys, str(photo), "-o", str(out_dir), *FAST)
    record_property("chelsea_exit_code", rc)
    if rc == 0:
        _assert_valid(out_dir, "chelsea")
    else:
        assert rc == NoPersonError.exit_code, err
        _assert_one_error_line(err, "no person")
        _assert_nothing_written(out_dir, tmp_path)


def test_extreme_aspect_ratio_strip(tmp_path, capsys, record_property):
    """The astronaut squeezed into a 2048x96 strip: a clear error or a valid output.

    Observed: no person (exit 3) - the strip is downscaled to 1024x48 before detection.
    """
    strip = cv2.resize(_astronaut(), (2048, 96), interpolation=cv2.INTER_AREA)
    photo = _save(tmp_path / "strip.png", strip)
    out_dir = tmp_path / "out"
    rc, _, err = _run(capsys, str(photo), "-o", str(out_dir), *FAST)
    record_property("strip_exit_code", rc)
    if rc == 0:
        _assert_valid(out_dir, "strip")
    else:
        assert rc in (2, 3, 4), err  # InputError, DetectionError, FitError/MeshError
        _assert_one_error_line(err)
        _assert_nothing_written(out_dir, tmp_path)


def test_negative_person_index(tmp_path, capsys):
    photo = _save(tmp_path / "ryota.png", _ryota_rgb())
    _assert_error(capsys, tmp_path, [str(photo), *FAST, "--person", "-1"],
                  PersonIndexError.exit_code, "--person -1", "1 person(s) were detected")


def test_several_people(tmp_path, capsys):
    """Two people: the most prominent by default, ``--person 7`` fails, ``--person 1`` the other."""
    photo = _save(tmp_path / "two.png", _composite())
    name, report = _build_ok(capsys, photo, tmp_path / "default", *FAST)
    det = report["detections"]
    assert det["persons"] >= 2, det
    assert det["chosen_person"] == 0 and det["person_requested"] is None
    assert det["person_boxes"][0][0] < 256  # the full-size astronaut, on the left

    n = det["persons"]
    _assert_error(capsys, tmp_path, [str(photo), *FAST, "--person", "7"],
                  PersonIndexError.exit_code, "--person 7", f"{n} person(s) were detected",
                  out_dir=tmp_path / "seventh")

    second = tmp_path / "second"
    rc, _, err = _run(capsys, str(photo), "-o", str(second), *FAST, "--person", "1")
    assert rc == 0, err
    report = _assert_valid(second, "two")
    assert report["detections"]["chosen_person"] == 1
    assert report["detections"]["person_requested"] == 1
    assert report["detections"]["person_boxes"][1][0] >= 480  # the half-size copy, on the right


def test_several_people_bottom_aligned(tmp_path, capsys):
    photo = _save(tmp_path / "two_bottom.png", _composite(second_top=256))
    rc, _, err = _run(capsys, str(photo), "-o", str(tmp_path / "out"), *FAST, "--person", "1")
    assert rc == 0, err


def test_person_cut_off_by_frame(tmp_path, capsys):
    """Ryota cropped to the top 45% (legs out of frame): an upper-body avatar."""
    rgb = _ryota_rgb()
    photo = _save(tmp_path / "ryota_top.png", rgb[: int(0.45 * rgb.shape[0])])
    _, report = _build_ok(capsys, photo, tmp_path / "out", *FAST)
    assert report["plan"]["framing"] == "upper_body"


# ------------------------------------------------------------------------------------------------
# Output folder and arguments


def test_output_parent_is_a_file(tmp_path, capsys):
    (tmp_path / "afile").write_text("not a folder")
    photo = _save(tmp_path / "ryota.png", _ryota_rgb())
    out_dir = tmp_path / "afile" / "sub"
    _assert_error(capsys, tmp_path, [str(photo), *FAST], OutputNotWritableError.exit_code,
                  "cannot create the output folder", str(out_dir), out_dir=out_dir)
    assert (tmp_path / "afile").read_text() == "not a folder"


def test_existing_output_needs_force(tmp_path, capsys):
    """A balanced build with all renders, then the same without --force (refused), then
    --force."""
    photo = _save(tmp_path / "astronaut.jpg", _astronaut(), quality=95)
    out_dir = tmp_path / "out"
    name, report = _build_ok(capsys, photo, out_dir, "--renders", "all")
    assert report["avatar"]["preset"] == "balanced"
    renders = sorted(p.name for p in (out_dir / f"{name}_renders").glob("*.png"))
    assert {"front.png", "overlay.png", "side.png", "back.png"} <= set(renders), renders
    glb = out_dir / f"{name}.glb"
    _check_gltf(glb)
    before = glb.read_bytes()
    listing = sorted(str(p.relative_to(out_dir)) for p in out_dir.rglob("*"))

    rc, out, err = _run(capsys, str(photo), "-o", str(out_dir), *FAST)
    assert rc == OutputExistsError.exit_code
    _assert_one_error_line(err, "already exists", "--force")
    assert glb.read_bytes() == before
    assert sorted(str(p.relative_to(out_dir)) for p in out_dir.rglob("*")) == listing
    assert not list(tmp_path.rglob("*.part"))

    # --force, and without --quiet: progress lines, then the one-line summary.
    rc, out, err = _run(capsys, str(photo), "-o", str(out_dir), *FAST, "--force", quiet=False)
    assert rc == 0, err
    assert "Traceback" not in err and "error" not in err, err
    assert err.strip().splitlines()[-1].startswith("wrote "), err
    _assert_valid(out_dir, name)


def _check_gltf(glb: Path) -> None:
    from avatar.eval.gltf import validate_gltf, validator_available

    if validator_available():
        result = validate_gltf(glb)
        assert result.ok, result.messages


def test_format_obj_ply(tmp_path, capsys):
    photo = _save(tmp_path / "ryota.png", _ryota_rgb())
    out_dir = tmp_path / "out"
    _build_ok(capsys, photo, out_dir, *FAST, "--format", "obj,ply")
    for suffix in ("obj", "mtl", "ply"):
        path = out_dir / f"ryota.{suffix}"
        assert path.is_file() and path.stat().st_size > 0, sorted(out_dir.iterdir())
    assert not (out_dir / "ryota.glb").exists()


def test_obj_texture_does_not_overwrite_the_photo(tmp_path, capsys):
    """``avatar build DIR/ryota.png -o DIR --format obj`` must not replace the photo."""
    photo = _save(tmp_path / "ryota.png", _ryota_rgb())
    before = photo.read_bytes()
    rc, _, err = _run(capsys, str(photo), "-o", str(tmp_path), *FAST, "--format", "obj")
    assert "Traceback" not in err
    assert photo.read_bytes() == before, f"exit {rc}: the photo was overwritten"
    assert rc in (0, OutputExistsError.exit_code), err


@pytest.mark.parametrize("argv, word", [(("--format", "stl"), "unknown format 'stl'"),
                                        (("--format", "glb,stl"), "unknown format 'stl'"),
                                        (("--preset", "turbo"), "invalid choice: 'turbo'"),
                                        (("--person", "one"), "invalid int value: 'one'")])
def test_bad_arguments_are_argparse_errors(argv, word, tmp_path, capsys):
    photo = _save(tmp_path / "ryota.png", _ryota_rgb())
    rc, out, err = _run(capsys, str(photo), "-o", str(tmp_path / "out"), *argv)
    assert rc == 2
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("avatar build: error:"), err
    assert word in err
    _assert_nothing_written(tmp_path / "out", tmp_path)


# ------------------------------------------------------------------------------------------------
# Unusual but valid encodings


def test_16bit_png(tmp_path, capsys):
    ast16 = _astronaut().astype(np.uint16) * 257
    photo = tmp_path / "astronaut16.png"
    assert cv2.imwrite(str(photo), cv2.cvtColor(ast16, cv2.COLOR_RGB2BGR))
    assert photo.read_bytes()[24] == 16  # IHDR bit depth
    _, report = _build_ok(capsys, photo, tmp_path / "out", *FAST)
    assert report["input"]["format"] == "PNG"


def test_cmyk_jpeg(tmp_path, capsys):
    photo = tmp_path / "astronaut_cmyk.jpg"
    Image.fromarray(_astronaut()).convert("CMYK").save(photo, quality=92)
    _, report = _build_ok(capsys, photo, tmp_path / "out", *FAST)
    assert report["input"]["mode"] == "CMYK"
    assert report["input"]["format"] == "JPEG"


def test_rgba_matte(tmp_path, capsys):
    """Ryota with a real alpha matte (brightness > 10): the alpha channel is the person mask."""
    img = Image.open(RYOTA).convert("RGB")
    alpha = (np.array(img.convert("L")) > 10).astype(np.uint8) * 255
    transparent = float((alpha < 128).mean())
    assert 0.5 < transparent < 0.98
    photo = _save(tmp_path / "ryota_rgba.png", np.dstack([np.array(img), alpha]))
    _, report = _build_ok(capsys, photo, tmp_path / "out", *FAST)
    assert report["input"]["alpha_mask"] is True

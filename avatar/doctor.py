"""Environment check run by ``make setup`` (``python -m avatar.doctor [--prepare]``).

Checks what silently breaks the toolkit: a second OpenCV distribution overwriting the first,
a mediapipe without bundled models, a numpy 2 under mediapipe 0.10.21, a CUDA torch; it notes
a roma that imports torch's compiler (slower, not broken). ``--prepare`` then makes the body
model's one-time cache (about a minute, once), so that the first build does not.
"""

from __future__ import annotations

import sys
from importlib import metadata

OPENCV_DISTS = ("opencv-python", "opencv-contrib-python", "opencv-python-headless",
                "opencv-contrib-python-headless")


def problems() -> list[str]:
    """Every problem found, as a sentence that names the remedy (empty: all is well)."""
    found = []
    installed = []
    for dist in OPENCV_DISTS:
        try:
            installed.append(f"{dist}=={metadata.version(dist)}")
        except metadata.PackageNotFoundError:
            pass
    if len(installed) != 1 or not installed[0].startswith("opencv-contrib-python-headless=="):
        found.append(f"exactly one OpenCV distribution, opencv-contrib-python-headless, must be "
                     f"installed (found: {installed or 'none'}): pip uninstall the others, then "
                     "reinstall opencv-contrib-python-headless")
    try:
        import cv2

        for fn in ("remap", "fillConvexPoly", "distanceTransformWithLabels", "warpAffine"):
            if not hasattr(cv2, fn):
                found.append(f"cv2 lacks {fn}: reinstall opencv-contrib-python-headless")
        if not hasattr(cv2, "ximgproc"):
            found.append("cv2 lacks the contrib modules: another OpenCV build overwrote "
                         "opencv-contrib-python-headless; reinstall it")
    except ImportError as exc:
        found.append(f"cv2 does not import ({exc}): reinstall opencv-contrib-python-headless")
    import numpy

    if int(numpy.__version__.split(".")[0]) >= 2:
        found.append(f"numpy {numpy.__version__} breaks mediapipe 0.10.21: pip install numpy==1.26.4")
    try:
        mp_version = metadata.version("mediapipe")
        if mp_version != "0.10.21":
            found.append(f"mediapipe {mp_version} is installed; 0.10.21 is the last release that "
                         "ships its models: pip install --no-deps mediapipe==0.10.21")
        else:
            from mediapipe.python.solutions import (  # noqa: F401
                face_mesh, pose, selfie_segmentation)
    except metadata.PackageNotFoundError:
        found.append("mediapipe is not installed: pip install --no-deps mediapipe==0.10.21")
    except ImportError as exc:
        found.append(f"mediapipe does not import ({exc}): check protobuf==4.25.9 and numpy<2")
    import torch

    if torch.version.cuda is not None:
        found.append(f"torch {torch.__version__} is a CUDA build; the toolkit pins the CPU "
                     "build: pip install torch==2.13.0 (from the machine's wheel folder)")
    return found


def notes() -> list[str]:
    """What works but costs time, as sentences that name the remedy."""
    try:
        roma_version = metadata.version("roma")
    except metadata.PackageNotFoundError:
        return []  # anny's own requirement; problems() finds the failing import
    if roma_version != "1.6":
        return [f"roma {roma_version} imports torch's compiler when imported (1-2 s of every "
                "build): pip install --no-deps roma==1.6 (make setup does)"]
    return []


def compile_sources() -> int:
    """Write the bytecode of the toolkit's own modules (``avatar``, its ``fitting`` and
    ``models`` packages) where it is missing or stale, and return how many were written.

    An editable install has none until a first import writes it, and with
    ``PYTHONDONTWRITEBYTECODE`` set none is ever written: every build would then compile its
    ~80 modules again, ~0.15 s of each fresh build.
    """
    import compileall
    import contextlib
    import importlib
    import io

    from avatar.errors import DependencyError

    written = 0
    for name in ("avatar", "avatar.fitting", "avatar.models"):
        for folder in importlib.import_module(name).__path__:
            out = io.StringIO()
            with contextlib.redirect_stdout(out):  # its listing, one line per module written
                if not compileall.compile_dir(folder, quiet=0):
                    raise DependencyError(f"a module of {folder} does not compile; "
                                          f"reinstall avatar:\n{out.getvalue()}")
            written += sum(line.startswith("Compiling") for line in out.getvalue().splitlines())
    return written


def prepare() -> None:
    """Make the body model's one-time caches if they are missing (anny's own, then the
    toolkit's numpy arrays of it, :mod:`avatar.body.arrays`, then its UV layouts), saying so
    and what it took."""
    import time

    from avatar.body.arrays import arrays_path, ensure_arrays_cache
    from avatar.body.model import cache_dir, cache_ready, load_body_model

    if cache_ready():
        print(f"doctor: the body model's cache is ready ({cache_dir()})", file=sys.stderr)
    else:
        print(f"doctor: making the body model's one-time cache in {cache_dir()} (~1.2 GB, "
              "about a minute)...", file=sys.stderr, flush=True)
        start = time.perf_counter()
        load_body_model()  # the arrays below are taken from this one
        print(f"doctor: body model cache made in {time.perf_counter() - start:.0f} s",
              file=sys.stderr)
    compiled = compile_sources()
    if compiled:
        print(f"doctor: compiled {compiled} of the toolkit's modules to bytecode", file=sys.stderr)
    start = time.perf_counter()
    if ensure_arrays_cache():
        print(f"doctor: the body model's arrays made in {time.perf_counter() - start:.1f} s "
              f"({arrays_path()})", file=sys.stderr)
    else:
        print(f"doctor: the body model's arrays are ready ({arrays_path()})", file=sys.stderr)
    start = time.perf_counter()
    sizes = prepare_uv_layouts()
    print(f"doctor: the body model's UV layouts at {', '.join(map(str, sizes))} px ready in "
          f"{time.perf_counter() - start:.1f} s", file=sys.stderr)


def prepare_uv_layouts() -> list[int]:
    """Store the body model's UV layout at every preset's texture size
    (:func:`avatar.stages.texture.stored_layout`; a bust or an upper body reads its own from
    it), unless stored. Returns the sizes."""
    from avatar.body.arrays import load_body_arrays
    from avatar.config import PRESETS
    from avatar.stages.texture import stored_layout

    model = load_body_arrays()
    sizes = sorted({preset.texture.size for preset in PRESETS.values()})
    for size in sizes:
        stored_layout(model.uv, model.face_uv, size)
    return sizes


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args not in ([], ["--prepare"]):
        print("usage: python -m avatar.doctor [--prepare]", file=sys.stderr)
        return 2
    issues = problems()
    for line in issues:
        print(f"doctor: {line}", file=sys.stderr)
    if issues:
        return 1
    for line in notes():
        print(f"doctor: note: {line}", file=sys.stderr)
    print("doctor: environment OK", file=sys.stderr)
    if args == ["--prepare"]:
        prepare()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The ``avatar`` command line. The only place that parses argv or prints."""

from __future__ import annotations

import argparse
import gc
import json
import logging
import sys
import traceback

from avatar import __version__
from avatar.errors import AvatarError


def _formats(text: str) -> tuple[str, ...]:
    from avatar.stages.export import FORMATS

    out = tuple(dict.fromkeys(f.strip().lower() for f in text.split(",") if f.strip()))
    bad = [f for f in out if f not in FORMATS]
    if bad or not out:
        raise argparse.ArgumentTypeError(f"unknown format {','.join(bad) or text!r}: choose "
                                         f"from {', '.join(FORMATS)} (comma-separated)")
    return out


def _build_options(p: argparse.ArgumentParser, html_help: str) -> None:
    """The options that make a build's configuration, shared by build and batch."""
    from avatar.config import PRESETS

    p.add_argument("--preset", choices=sorted(PRESETS), default="balanced",
                   help="speed/quality preset (default: %(default)s)")
    p.add_argument("--format", type=_formats, default=("glb",), metavar="FMT[,FMT]",
                   help="glb (default), obj, ply; comma-separated for several")
    p.add_argument("--no-renders", action="store_true", help="skip the verification renders")
    p.add_argument("--renders", choices=("check", "all"), default="check",
                   help="check (default): the silhouette and its overlay on the photo; all: "
                   "also textured and shaded front, side and back views (and the face's)")
    p.add_argument("--no-html", action="store_true", help=html_help)
    p.add_argument("--no-face", action="store_true",
                   help="skip the face stages (the fitted body's head is kept)")
    p.add_argument("--framing", choices=("auto", "bust", "full"), default="auto",
                   help="auto (default): a bust (head, neck and shoulders) for portraits and "
                   "upper-body photos, the whole body when the legs are seen; bust or full: "
                   "always that")


def _console_options(p: argparse.ArgumentParser, quiet_help: str, json_help: str) -> None:
    p.add_argument("--quiet", action="store_true", help=quiet_help)
    p.add_argument("--json", action="store_true", help=json_help)
    p.add_argument("--debug", action="store_true", help="show tracebacks and debug logs")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="avatar", description="One photo of a person -> a "
                                "watertight, rigged, textured 3D avatar (GLB).")
    p.add_argument("--version", action="version", version=f"avatar {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    b = sub.add_parser("build", help="build the avatar of the person in one photo",
                       description="Build PHOTO's avatar: DIR/NAME.glb, DIR/NAME.html (an "
                       "offline report with a 3D viewer), DIR/NAME.report.json and "
                       "DIR/NAME_renders/.")
    b.add_argument("photo", help="JPEG, PNG, WebP, BMP or TIFF photo of a person")
    b.add_argument("-o", "--output", default="out", metavar="DIR",
                   help="output folder (default: %(default)s)")
    b.add_argument("--person", type=int, default=None, metavar="N",
                   help="which detected person to reconstruct, 0 = most prominent (default)")
    b.add_argument("--name", default=None, help="output base name (default: the photo's name)")
    b.add_argument("--force", action="store_true", help="overwrite existing outputs")
    _build_options(b, "do not write NAME.html (the offline report with a 3D viewer)")
    _console_options(b, "print nothing but errors", "print the report as JSON on stdout")

    m = sub.add_parser("batch", help="build many photos in parallel, resumably",
                       description="Build the avatar of every photo in INPUT (files, folders "
                       "searched recursively, list files of paths) into OUT, with "
                       "OUT/manifest.jsonl recording every item.")
    m.add_argument("inputs", nargs="+", metavar="INPUT")
    m.add_argument("-o", "--output", required=True, metavar="OUT", help="output folder")
    m.add_argument("--workers", type=int, default=None, metavar="N",
                   help="parallel workers (default: the CPU count)")
    _build_options(m, "no NAME.html per photo (OUT/index.html, the gallery, is still written)")
    m.add_argument("--resume", action="store_true",
                   help="skip photos already done with the same content and config, and "
                   "failures that would repeat")
    m.add_argument("--retry-failed", action="store_true",
                   help="with --resume: build the photos whose last attempt failed again")
    m.add_argument("--force", action="store_true", help="start again in a folder with a batch")
    m.add_argument("--timeout", type=float, default=600.0, metavar="S",
                   help="per-photo time limit in seconds (default: %(default)s)")
    m.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local processes (default) or Ray tasks")
    m.add_argument("--address", default=None, metavar="HOST:PORT",
                   help="Ray cluster to join (default: a local Ray)")
    _console_options(m, "no progress line or summary", "print the summary as JSON")

    v = sub.add_parser("view", help="write an offline 3D viewer page for any GLB",
                       description="Write OUT.html (default: beside FILE.glb): FILE's model in an "
                       "orbitable 3D view, with pose and morph-target controls; one "
                       "self-contained file that opens from disk with no network.")
    v.add_argument("glb", metavar="FILE.glb")
    v.add_argument("-o", "--output", default=None, metavar="OUT.html",
                   help="the page to write (default: FILE.html)")
    v.add_argument("--force", action="store_true", help="overwrite an existing page")
    v.add_argument("--quiet", action="store_true", help="print nothing but errors")
    v.add_argument("--debug", action="store_true", help="show tracebacks and debug logs")
    return p


def _batch(args) -> int:
    from avatar.batch import run

    config = _config(args)
    summary = run(args.inputs, args.output, config, args.workers, resume=args.resume,
                  retry_failed=args.retry_failed, force=args.force, timeout_s=args.timeout,
                  engine=args.engine, address=args.address, progress=not args.quiet)
    if args.json:
        print(json.dumps({"total": summary.total, "ok": summary.ok, "failed": summary.failed,
                          "skipped": summary.skipped,
                          "skipped_failed": summary.skipped_failed, "seconds": summary.seconds,
                          "interrupted": summary.interrupted,
                          "manifest": str(summary.manifest)}, indent=2))
    elif not args.quiet:
        print(summary.table(), file=sys.stderr)
        if summary.interrupted:
            print("interrupted: finished items are recorded; run again with --resume",
                  file=sys.stderr)
    return summary.exit_code


def _config(args, **fields):
    """The preset named on the command line with its --format / --no-renders (and ``fields``)."""
    import dataclasses

    from avatar.config import preset

    base = preset(args.preset)
    return preset(args.preset, export=dataclasses.replace(base.export, formats=args.format,
                                                          html=not args.no_html),
                  render=dataclasses.replace(base.render, enabled=not args.no_renders,
                                             level=args.renders),
                  face=dataclasses.replace(base.face, enabled=not args.no_face),
                  plan=dataclasses.replace(base.plan, framing=args.framing), **fields)


def _build(args) -> int:
    from avatar.pipeline import build, preload_body_model

    preload_body_model()  # the body's arrays load beside the rest of the start-up and detection
    config = _config(args, person=args.person)

    def progress(stage: str, seconds: float) -> None:
        if not args.quiet:
            print(f"  {stage:<12} {seconds:6.2f} s", file=sys.stderr, flush=True)

    if not args.quiet:
        print(f"avatar build {args.photo} (preset {args.preset})", file=sys.stderr, flush=True)
    result = build(args.photo, args.output, config, name=args.name, force=args.force,
                   progress=progress)
    report = result.report
    if args.json:
        print(json.dumps(report, indent=2))
    elif not args.quiet:
        verify = report["verify"]
        iou = verify["silhouette_iou"]
        main_file = next(iter(result.outputs.values()))
        print(f"wrote {main_file}"
              f"  ({report['mesh']['faces']} faces, {report['skeleton']['joints']} joints, "
              f"watertight={report['mesh']['watertight']}, "
              f"silhouette IoU={'n/a' if iou is None else f'{iou:.3f}'}, "
              f"{report['timings_s']['total']:.1f} s)", file=sys.stderr)
    return 0


def _view(args) -> int:
    from pathlib import Path

    from avatar.errors import InputError
    from avatar.stages.export import write_bytes_atomic
    from avatar.viewer import viewer_html

    source = Path(args.glb)
    try:
        data = source.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read {source} ({exc.strerror}): give the path of a "
                                 ".glb file") from None
    try:
        page = viewer_html(data, source.stem)
    except ValueError as exc:
        raise InputError(f"{source} is not a usable GLB file ({exc})") from None
    out = Path(args.output) if args.output else source.with_suffix(".html")
    write_bytes_atomic(out, page.encode("utf-8"), force=args.force)
    if not args.quiet:
        print(f"wrote {out}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``avatar`` console script; returns the exit code."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.command == "build":
            return _build(args)
        if args.command == "batch":
            return _batch(args)
        if args.command == "view":
            return _view(args)
    except AvatarError as exc:
        if args.debug:
            traceback.print_exc()
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("interrupted: no output was written for the item in progress", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - last resort: one line, not a traceback
        if args.debug:
            traceback.print_exc()
        print(f"internal error: {type(exc).__name__}: {exc} (rerun with --debug and report it)",
              file=sys.stderr)
        return 70
    return 2


def entry() -> None:
    """The ``avatar`` console script: :func:`main`, then the process exits with its code.

    Before the interpreter shuts down, every object made so far is frozen out of the garbage
    collector (:func:`gc.freeze`). Otherwise the shutdown's collection walks all that torch
    and MediaPipe made, to free memory the exiting process returns anyway: 0.4 s of a build
    on 2 cores (``benchmarks/speed``). atexit handlers, finalizers and buffered output run as
    before. :func:`main` itself leaves the collector alone, for callers that go on.
    """
    code = main()
    gc.freeze()
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    entry()

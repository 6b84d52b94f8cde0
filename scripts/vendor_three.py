#!/usr/bin/env python3
"""Vendor three.js for the offline viewer: bundle its core, GLTFLoader and OrbitControls.

The viewer (:mod:`avatar.viewer`) writes ONE self-contained HTML file that must open from
``file://`` with no network and no server. three.js ships as ES modules (``three.module.js``
imports ``three.core.js``; the loaders import the bare specifier ``'three'``). From an inline
script, ES modules can only reach one another through an import map (with ``data:`` or ``blob:``
URLs) — that works in current Chromium, but module scripts are deferred, import maps must come
before any module script, and a ``file://`` page has an opaque origin, all of which make it
fragile. This script instead bundles the needed parts with esbuild into ONE classic
(non-module) IIFE script that defines the global ``AvatarThree``: it is inlined as a plain
``<script>``, which runs synchronously from ``file://`` in every browser, needs no import map and
no module loader. three no longer ships minified builds (``three.module.min.js`` stopped with
r17x), so esbuild also minifies and tree-shakes (named imports in ``tools/three/entry.mjs``):
the bundle is about a third of three's unminified ``build/`` files.

Pinned versions live in ``tools/three/package.json`` (and its lock file). Usage::

    npm ci --prefix tools/three --no-audit --no-fund
    python scripts/vendor_three.py          # writes avatar/viewer/assets/vendor/
    python scripts/vendor_three.py --check  # exits 1 if the committed assets are stale

Outputs (commit them: the toolkit never needs npm at run time):

- ``avatar/viewer/assets/vendor/three-viewer.min.js``: the bundle (global ``AvatarThree``).
- ``avatar/viewer/assets/vendor/LICENSE-three.txt``: three.js's MIT licence.
- ``avatar/viewer/assets/vendor/three-viewer.json``: versions, size and sha256 of the bundle.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import subprocess
import sys
import tempfile
from pathlib import Path

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[1]
TOOLS = ROOT / "tools" / "three"
ASSETS = ROOT / "avatar" / "viewer" / "assets" / "vendor"
BUNDLE = "three-viewer.min.js"
LICENSE = "LICENSE-three.txt"
MANIFEST = "three-viewer.json"
GLOBAL_NAME = "AvatarThree"
MAX_BUNDLE_BYTES = 900_000  # the whole HTML page without the GLB must stay <= 1 MB


def _package_version(name: str) -> str:
    """The installed version of the npm package ``name`` in tools/three/node_modules.

    Raises:
        SystemExit: the package is not installed (npm ci not run).
    """
    manifest = TOOLS / "node_modules" / name / "package.json"
    if not manifest.is_file():
        raise SystemExit(f"{manifest} is missing: run `npm ci --prefix tools/three` first")
    return json.loads(manifest.read_text())["version"]


def _check_pins() -> dict[str, str]:
    """Installed versions of three and esbuild, checked against tools/three/package.json.

    Returns:
        ``{"three": version, "esbuild": version}``.

    Raises:
        SystemExit: an installed version differs from the pin (stale node_modules).
    """
    pins = json.loads((TOOLS / "package.json").read_text())
    wanted = {**pins.get("dependencies", {}), **pins.get("devDependencies", {})}
    found = {}
    for name in ("three", "esbuild"):
        found[name] = _package_version(name)
        if wanted.get(name) != found[name]:
            raise SystemExit(f"tools/three/node_modules has {name} {found[name]} but "
                             f"package.json pins {wanted.get(name)}: "
                             "run `npm ci --prefix tools/three`")
    return found


def bundle(out_dir: Path) -> dict:
    """Bundle three + GLTFLoader + OrbitControls into ``out_dir`` (see the module docstring).

    Args:
        out_dir: folder that receives the bundle, the licence and the manifest.

    Returns:
        The manifest dict that was written (versions, bytes, sha256).

    Raises:
        SystemExit: npm packages missing, esbuild failed, or the bundle is unsafe to inline or
            too large.
    """
    versions = _check_pins()
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / BUNDLE
    license_text = (TOOLS / "node_modules" / "three" / "LICENSE").read_text(encoding="utf-8")
    copyright_line = next((line.strip() for line in license_text.splitlines()
                           if line.strip().startswith("Copyright")), "Copyright three.js authors")
    copyright_line = copyright_line.replace("\u00a9", "(c)")
    banner = (f"/* three.js r{versions['three'].split('.')[1]} ({versions['three']}) core, "
              f"GLTFLoader and OrbitControls. {copyright_line}. MIT License (see "
              "LICENSE-three.txt). Bundled as "
              f"the global {GLOBAL_NAME} by scripts/vendor_three.py with esbuild "
              f"{versions['esbuild']}. */")
    cmd = [str(TOOLS / "node_modules" / ".bin" / "esbuild"), str(TOOLS / "entry.mjs"),
           "--bundle", "--format=iife", f"--global-name={GLOBAL_NAME}", "--minify",
           "--target=es2020", "--legal-comments=none", "--charset=ascii",
           f"--banner:js={banner}", "--log-level=warning", f"--outfile={target}"]
    log.info("running %s", " ".join(cmd))
    proc = subprocess.run(cmd, cwd=TOOLS, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"esbuild failed ({proc.returncode}):\n{proc.stderr}")
    if proc.stderr.strip():
        log.warning("esbuild: %s", proc.stderr.strip())
    data = target.read_bytes()
    if b"</script" in data.lower() or b"<!--" in data:
        raise SystemExit(f"{target} contains '</script' or '<!--': it cannot be inlined")
    if len(data) > MAX_BUNDLE_BYTES:
        raise SystemExit(f"{target} is {len(data)} bytes (> {MAX_BUNDLE_BYTES}): the report "
                         "page would exceed 1 MB without the GLB")
    (out_dir / LICENSE).write_text(license_text, encoding="utf-8")
    manifest = {
        "bundle": BUNDLE,
        "global": GLOBAL_NAME,
        "three": versions["three"],
        "esbuild": versions["esbuild"],
        "bytes": len(data),
        "sha256": hashlib.sha256(data).hexdigest(),
        "license": LICENSE,
        "built_by": "scripts/vendor_three.py from tools/three/entry.mjs",
    }
    (out_dir / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return manifest


def main(argv: list[str] | None = None) -> int:
    """Command line: bundle into avatar/viewer/assets/vendor/, or ``--check`` that it is up to date.

    Returns:
        0 on success; 1 when ``--check`` finds the committed assets differ from a fresh build.
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true",
                        help="build into a temporary folder and compare with the committed assets")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if not args.check:
        manifest = bundle(ASSETS)
        log.info("wrote %s (%d bytes, three %s)", ASSETS / BUNDLE, manifest["bytes"],
                 manifest["three"])
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        bundle(Path(tmp))
        stale = [name for name in (BUNDLE, LICENSE, MANIFEST)
                 if not (ASSETS / name).is_file()
                 or (ASSETS / name).read_bytes() != (Path(tmp) / name).read_bytes()]
    if stale:
        log.error("stale or missing vendored assets: %s: run python scripts/vendor_three.py",
                  ", ".join(stale))
        return 1
    log.info("vendored three.js assets are up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())

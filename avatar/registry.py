"""The weights registry, ``models/registry.json``: every shipped network's files and checksums.

Each entry (by name) has a ``kind`` ("body", "body_shape", "face", "face_detail", "limb_lift",
"normals"), ``files`` (role -> ``{"file", "sha256", "bytes"}``, paths relative to the
``avatar.models`` package folder), its ``config``, how it was trained (command, data seeds and
counts) and its measured metrics. A file is only ever loaded after its sha256 matched; nothing
is downloaded.
"""

from __future__ import annotations

import json
from pathlib import Path

from avatar.errors import DependencyError
from avatar.system import sha256_file

#: What each kind of network is called in messages, and the script that trains it.
KINDS = {"body": ("body network", "scripts/train_body.py"),
         "body_shape": ("shape network", "scripts/train_shape.py"),
         "face": ("face regressor", "scripts/train_face.py"),
         "face_detail": ("face detail network", "scripts/train_face_detail.py"),
         "limb_lift": ("limb-direction network", "scripts/train_lift.py"),
         "normals": ("normal network", "scripts/train_normals.py")}


def models_dir() -> Path:
    """The installed ``avatar.models`` package folder (the registry and ``weights/``)."""
    import avatar.models

    return Path(avatar.models.__file__).resolve().parent


def registry() -> dict:
    """The registry: name -> entry (empty when the file is absent)."""
    path = models_dir() / "registry.json"
    if not path.exists():
        return {}
    return json.loads(path.read_text())


def installed(name: str, kind: str | None = None) -> bool:
    """Whether ``name`` is registered (as ``kind``, if given) and all its files exist (their
    checksums are checked when they are loaded)."""
    entry = registry().get(name)
    if entry is None or (kind is not None and entry.get("kind") != kind):
        return False
    return all((models_dir() / item["file"]).exists() for item in entry.get("files", {}).values())


def available(kind: str) -> frozenset[str]:
    """Names of the installed networks of one kind."""
    return frozenset(n for n, e in registry().items()
                     if e.get("kind") == kind and installed(n))


def entry(name: str, kind: str) -> dict:
    """The registry entry of a network of ``kind``.

    Raises:
        DependencyError: no such entry of that kind.
    """
    what, script = KINDS[kind]
    found = registry().get(name)
    if found is None or found.get("kind") != kind:
        raise DependencyError(f"no {what} {name!r} in {models_dir() / 'registry.json'}: "
                              f"reinstall avatar, or train one with {script}")
    return found


def onnx_session(path: Path, threads: int = 2):
    """An onnxruntime CPU session of one graph: ``threads`` intra-op threads (outputs are the
    same for any count), one inter-op thread, warnings and errors only."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    # No busy-waiting between runs: a build calls a graph in bursts, with NumPy between them
    # and other stages on the second core, which spinning threads would take.
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def checked_file(name: str, kind: str, role: str) -> tuple[Path, dict]:
    """One file of a registered network, after its checksum matched: (path, entry).

    Raises:
        DependencyError: not registered, the file missing, or its sha256 not the registry's.
    """
    found = entry(name, kind)
    what, _ = KINDS[kind]
    item = found["files"][role]
    path = models_dir() / item["file"]
    if not path.exists():
        raise DependencyError(f"the {what} file {path} is missing: reinstall avatar")
    digest = sha256_file(path)
    if digest != item["sha256"]:
        raise DependencyError(f"{path} has sha256 {digest[:12]}…, the registry expects "
                              f"{item['sha256'][:12]}…: the file is damaged; reinstall avatar")
    return path, found

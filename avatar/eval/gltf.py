"""Check GLB files with the Khronos glTF validator.

The validator is the npm package ``gltf-validator``, installed into ``tools/gltf-validator`` by
``make setup`` (``npm ci --prefix tools/gltf-validator``) and run through Node.js by the script
``tools/gltf-validator/validate.mjs``. The environment variable ``AVATAR_GLTF_VALIDATOR`` may
point at another ``validate.mjs``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

from avatar.errors import AvatarError, DependencyError, MeshError

ENV_VAR = "AVATAR_GLTF_VALIDATOR"
TIMEOUT_S = 120
_SETUP_HINT = "run `make setup` or `npm ci --prefix tools/gltf-validator`"


@dataclass(frozen=True)
class GltfReport:
    """Summary of one validator report.

    Attributes
    ----------
    errors, warnings, infos, hints : int
        Number of issues of each severity.
    messages : tuple of dict
        The validator's issue messages, each with ``code``, ``message``, ``severity`` and
        ``pointer`` (or ``offset`` for issues in the binary chunk).
    raw : dict
        The whole JSON report.
    """

    errors: int
    warnings: int
    infos: int
    hints: int
    messages: tuple[dict, ...]
    raw: dict = field(repr=False)

    @property
    def ok(self) -> bool:
        """bool : True when the report has no errors."""
        return self.errors == 0


def _script() -> Path:
    """Return the path of ``validate.mjs``, honouring ``AVATAR_GLTF_VALIDATOR``."""
    override = os.environ.get(ENV_VAR)
    if override:
        return Path(override).expanduser().resolve()
    return Path(__file__).resolve().parents[2] / "tools" / "gltf-validator" / "validate.mjs"


def _missing() -> str | None:
    """Return why the validator cannot run, or None when it can."""
    script = _script()
    if shutil.which("node") is None:
        return "Node.js (`node`) is not on PATH; install Node.js 20, then " + _SETUP_HINT
    if not script.is_file():
        return f"glTF validator script {script} not found; check {ENV_VAR} or the checkout"
    if not (script.parent / "node_modules" / "gltf-validator" / "package.json").is_file():
        return f"npm package gltf-validator is not installed next to {script}; " + _SETUP_HINT
    return None


def validator_available() -> bool:
    """Tell whether Node.js, the script and the npm package are all present.

    Returns
    -------
    bool
        True when :func:`validate_gltf` can run.
    """
    return _missing() is None


def validate_gltf(path: str | os.PathLike[str]) -> GltfReport:
    """Validate a self-contained GLB (or glTF) file.

    Parameters
    ----------
    path : str or os.PathLike
        The file to check. External resources (URIs) are rejected.

    Returns
    -------
    GltfReport
        Issue counts and messages; ``report.ok`` is True when there are no errors.

    Raises
    ------
    DependencyError
        Node.js, the script or the npm package ``gltf-validator`` is missing.
    AvatarError
        The file does not exist, or the validator timed out or gave no readable report.
    MeshError
        The validator could not parse the file as glTF at all.
    """
    path = Path(path)
    if not path.is_file():
        raise AvatarError(f"GLB file {path} not found; check the path")
    reason = _missing()
    if reason:
        raise DependencyError(reason)
    cmd = [shutil.which("node") or "node", str(_script()), str(path.resolve())]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT_S, check=False)
    except subprocess.TimeoutExpired as exc:
        raise AvatarError(f"glTF validator took over {TIMEOUT_S} s on {path}") from exc
    except OSError as exc:
        raise DependencyError(f"cannot start Node.js ({exc}); " + _SETUP_HINT) from exc
    stderr = proc.stderr.strip()
    if proc.returncode == 2:
        raise MeshError(f"glTF validator rejected {path}: {stderr or 'no detail'}")
    if "ERR_MODULE_NOT_FOUND" in stderr:
        raise DependencyError(f"glTF validator cannot load its npm package; {_SETUP_HINT}")
    try:
        raw = json.loads(proc.stdout)
        issues = raw["issues"]
        return GltfReport(
            errors=int(issues["numErrors"]),
            warnings=int(issues["numWarnings"]),
            infos=int(issues["numInfos"]),
            hints=int(issues["numHints"]),
            messages=tuple(issues.get("messages", ())),
            raw=raw,
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise AvatarError(
            f"glTF validator gave no readable report for {path} (exit {proc.returncode}): "
            f"{stderr[-500:] or exc}"
        ) from exc

"""Provenance of evaluation and benchmark outputs: which code made them."""

from __future__ import annotations

import subprocess
from pathlib import Path

#: The repository the package runs from (an editable install); a normal install has no git.
ROOT = Path(__file__).resolve().parents[2]


def git_revision(root: Path = ROOT) -> str:
    """The short git revision of ``root``, with ``+dirty`` when tracked files are modified;
    ``"unknown"`` outside a git checkout."""
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True)
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                "--untracked-files=no"], capture_output=True, text=True)
    except OSError:
        return "unknown"
    if out.returncode != 0:
        return "unknown"
    return out.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")

"""The photos of a batch: files, folders and list files expanded into uniquely named items."""

from __future__ import annotations

import hashlib
import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from avatar.errors import AvatarError
from avatar.pipeline import safe_name

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp", ".bmp", ".tif", ".tiff")
LIST_SUFFIXES = (".txt", ".lst", ".list")


class BatchError(AvatarError):
    """The batch cannot start (bad inputs, an output folder holding another batch)."""

    exit_code = 2


@dataclass(frozen=True)
class BatchItem:
    """One input photo and the output name it gets (unique in the batch, safe as a file name)."""

    source: Path
    key: str


def collect_inputs(inputs) -> list[BatchItem]:
    """Expand files, folders (recursive, image files only) and list files into unique items.

    A list file (``.txt``/``.lst``/``.list``) names one photo per line (relative paths are
    relative to the list file; blank lines and ``#`` comments are skipped). Output names are
    the photos' paths relative to their common folder, made file-name safe; names that still
    collide get the file's extension, then a short hash of its path.

    Raises:
        BatchError: an input does not exist, or nothing was found.
    """
    sources: list[Path] = []
    for raw in inputs:
        path = Path(raw)
        if path.is_dir():
            sources += sorted(p for p in path.rglob("*")
                              if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        elif path.is_file() and path.suffix.lower() in LIST_SUFFIXES:
            for line in path.read_text().splitlines():
                line = line.strip()
                if line and not line.startswith("#"):
                    entry = Path(line)
                    sources.append(entry if entry.is_absolute() else path.parent / entry)
        elif path.exists() or path.suffix.lower() in IMAGE_SUFFIXES:
            sources.append(path)  # a missing photo named directly fails as an item
        else:
            raise BatchError(f"input {path} does not exist: give photos, folders of photos or "
                             "a list file (.txt) of photo paths")
    unique = list(dict.fromkeys(p.resolve() for p in sources))
    if not unique:
        raise BatchError(f"no photos found in {', '.join(map(str, inputs))} (looked for "
                         f"{', '.join(IMAGE_SUFFIXES)})")
    root = Path(os.path.commonpath([str(p.parent) for p in unique]))
    names = [safe_name("__".join(p.relative_to(root).with_suffix("").parts)) for p in unique]
    counts = Counter(names)
    for i, p in enumerate(unique):
        if counts[names[i]] > 1:
            names[i] = safe_name(f"{names[i]}_{p.suffix.lstrip('.').lower()}")
    counts = Counter(names)
    for i, p in enumerate(unique):
        if counts[names[i]] > 1:
            names[i] = f"{names[i]}_{hashlib.sha256(str(p).encode()).hexdigest()[:8]}"
    return [BatchItem(p, n) for p, n in zip(unique, names)]

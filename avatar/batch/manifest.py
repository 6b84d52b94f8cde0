"""The batch's manifest: one JSON line per finished item, appended and fsync'ed."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from avatar.config import BuildConfig

MANIFEST = "manifest.jsonl"
#: Failures that repeat for the same photo and config: --resume does not retry them.
FINAL_ERRORS = ("InputError", "DetectionError", "FitError", "MeshError")


@dataclass(frozen=True)
class ItemResult:
    """The outcome of one item, as its manifest line records it."""

    key: str
    source: str
    sha256: str
    status: str  #: "ok", "failed" or "skipped"
    outputs: tuple[str, ...] = ()
    error_type: str | None = None
    error: str | None = None
    seconds: float = 0.0
    timings: dict = field(default_factory=dict)
    plan: dict | None = None
    worker: str | None = None
    rss_mb: float | None = None
    iou: float | None = None  #: silhouette IoU of the front render (ok items with renders)

    def to_json(self, config_sha: str) -> str:
        record = dataclasses.asdict(self)
        record["outputs"] = list(self.outputs)
        record["config_sha256"] = config_sha
        record["finished_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        return json.dumps(record, sort_keys=True)


def config_sha256(config: BuildConfig) -> str:
    """Hash of everything that changes a build's outputs (the config and the version)."""
    from avatar import __version__

    text = json.dumps({"config": config.to_dict(), "version": __version__}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def read_manifest(path: Path) -> dict[str, dict]:
    """The last record per item key; a torn last line (a crash mid-write) is ignored."""
    last: dict[str, dict] = {}
    if not path.exists():
        return last
    for line in path.read_text(errors="replace").splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and "key" in record:
            last[record["key"]] = record
    return last


class Manifest:
    """Append-only JSON lines, each flushed and fsync'ed before the next item is recorded."""

    def __init__(self, path: Path, config_sha: str):
        self.path = path
        self.config_sha = config_sha
        self._f = open(path, "ab")
        if self._f.tell() > 0:  # end a torn last line so that the next record stands alone
            with open(path, "rb") as r:
                r.seek(-1, os.SEEK_END)
                if r.read(1) != b"\n":
                    self._f.write(b"\n")

    def append(self, result: ItemResult) -> None:
        self._f.write(result.to_json(self.config_sha).encode() + b"\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()


def is_final(record: dict, sha: str, config_sha: str, out: Path) -> bool:
    if record.get("sha256") != sha or record.get("config_sha256") != config_sha:
        return False
    if record.get("status") == "ok":
        return all((out / name).exists() for name in record.get("outputs", []))
    return record.get("status") == "failed" and record.get("error_type") in FINAL_ERRORS

"""``avatar batch``: many photos, in parallel, resumable, nothing lost.

The driver process owns the output folder: workers (processes on this machine, or Ray actors
on a cluster) build avatars in memory and send back the files' bytes; the driver writes each
file atomically, then appends one line to ``OUT/manifest.jsonl`` and flushes it to disk.
A crash of the driver therefore loses at most the items in flight, and a crash of a worker
(a segfault, the kernel's OOM killer, a time-out) becomes a failed manifest line while the
batch goes on.

``--resume`` skips every input whose last manifest line is final for the same content hash
and configuration: ``ok`` (outputs present) or a failure that would repeat (an unusable photo,
no person, ...); ``retry_failed`` builds those failures again. Crashes, time-outs and internal
errors are always retried. The exit code speaks for the whole manifest: a photo skipped as a
known failure still counts as failed.

``OUT/index.html`` (:func:`avatar.viewer.gallery_html`) shows every photo of the batch, its
status, time and silhouette IoU, linking to its ``NAME.html`` report; it is rewritten
atomically after every item, so it can be watched while the batch runs.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from avatar.batch.inputs import BatchError, BatchItem, collect_inputs
from avatar.batch.manifest import (FINAL_ERRORS, MANIFEST, ItemResult, Manifest, config_sha256,
                                   is_final, read_manifest)
from avatar.batch.worker import build_item
from avatar.config import PRESETS, BuildConfig
from avatar.errors import ConfigError, OutputExistsError
from avatar.system import sha256_file

__all__ = ["run", "BatchSummary", "BatchItem", "ItemResult", "BatchError", "collect_inputs",
           "read_manifest", "build_item", "MANIFEST", "FINAL_ERRORS", "EXIT_SOME_FAILED",
           "EXIT_INTERRUPTED"]

EXIT_SOME_FAILED = 10
EXIT_INTERRUPTED = 130


def file_sha256(path: Path) -> str:
    """Content hash of a photo ("missing" when it cannot be read: the item then fails)."""
    try:
        return sha256_file(path)
    except OSError:
        return "missing"


@dataclass(frozen=True)
class BatchSummary:
    """What a batch run did."""

    total: int
    ok: int
    failed: int
    skipped: int
    seconds: float
    manifest: Path
    results: tuple[ItemResult, ...]
    interrupted: bool = False
    skipped_failed: int = 0  #: of ``skipped``, photos whose last attempt failed (known failures)
    gallery: Path | None = None  #: ``OUT/index.html``

    @property
    def exit_code(self) -> int:
        """0: every photo's last status is ok; 10: some photo's last status is failed (built now
        or skipped as a known failure); 130: interrupted."""
        if self.interrupted:
            return EXIT_INTERRUPTED
        return 0 if self.failed + self.skipped_failed == 0 else EXIT_SOME_FAILED

    def table(self) -> str:
        """A human-readable summary: counts, failures by type, throughput."""
        done = self.ok + self.failed
        rate = 60.0 * done / self.seconds if self.seconds > 0 else 0.0
        lines = [f"{'items':<10}{self.total:>6}", f"{'ok':<10}{self.ok:>6}",
                 f"{'failed':<10}{self.failed:>6}",
                 f"{'skipped':<10}{self.skipped:>6}"
                 + (f"  ({self.skipped_failed} known failures: --retry-failed builds them again)"
                    if self.skipped_failed else ""),
                 f"{'time':<10}{self.seconds:>6.0f} s  ({rate:.1f} photos/min)"]
        errors = Counter(r.error_type for r in self.results if r.status == "failed")
        for etype, n in errors.most_common():
            example = next(r for r in self.results if r.error_type == etype)
            lines.append(f"  {etype}: {n}  e.g. {example.source}: {example.error}")
        return "\n".join(lines)


class _Progress:
    """One status line on stderr: done/total, failures, throughput, ETA."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.enabled = total, enabled and total > 0
        self.start = time.perf_counter()
        self.done = self.failed = 0

    def update(self, result: ItemResult) -> None:
        self.done += 1
        self.failed += result.status == "failed"
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        bar = "#" * int(24 * self.done / self.total)
        eta_text = f"{eta / 60:.0f}m{eta % 60:02.0f}s" if eta != float("inf") else "?"
        sys.stderr.write(f"\r[{bar:<24}] {self.done}/{self.total}  failed {self.failed}  "
                         f"{60 * rate:.1f} photos/min  ETA {eta_text}   ")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


class Gallery:
    """``OUT/index.html``: every photo of the batch with its latest status, rewritten
    atomically whenever an item finishes (:func:`avatar.viewer.gallery_html`)."""

    THUMBNAIL_PX = 96

    def __init__(self, out: Path, items: list[BatchItem]):
        self.path = out / "index.html"
        self.items = items
        self.records: dict[str, dict] = {}
        self._thumbs: dict[str, bytes | None] = {}

    def set(self, key: str, record: dict) -> None:
        """The latest manifest record (or :class:`ItemResult` as a dict) of item ``key``."""
        self.records[key] = record

    def _thumbnail(self, item: BatchItem) -> bytes | None:
        if item.key not in self._thumbs:
            self._thumbs[item.key] = _thumbnail(item.source, self.THUMBNAIL_PX)
        return self._thumbs[item.key]

    def write(self) -> None:
        from avatar.stages.export import write_bytes_atomic
        from avatar.viewer import gallery_html

        rows = []
        for item in self.items:
            r = self.records.get(item.key)
            status = "pending" if r is None else r.get("status")
            outputs = () if r is None else r.get("outputs") or ()
            html = f"{item.key}.html"
            rows.append({"key": item.key, "source": str(item.source), "status": status,
                         "error_type": None if r is None else r.get("error_type"),
                         "error": None if r is None else r.get("error"),
                         "seconds": None if r is None else r.get("seconds"),
                         "iou": None if r is None else r.get("iou"),
                         "report_href": html if html in outputs else None,
                         "thumbnail": self._thumbnail(item) if status == "ok" else None})
        page = gallery_html(rows, f"avatar batch \u2014 {len(self.items)} photos")
        write_bytes_atomic(self.path, page.encode("utf-8"), force=True)


def _thumbnail(path: Path, size: int) -> bytes | None:
    """A small JPEG of a photo for the gallery (None when it cannot be read: the item's own
    build says why)."""
    import io

    from PIL import Image, ImageOps, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            img = ImageOps.exif_transpose(img).convert("RGB")
            img.thumbnail((size, size))
            buf = io.BytesIO()
            img.save(buf, format="JPEG", quality=80)
            return buf.getvalue()
    except (OSError, UnidentifiedImageError, ValueError, Image.DecompressionBombError):
        return None


def run(inputs, out, config: BuildConfig = PRESETS["balanced"], workers: int | None = None, *,
        resume: bool = False, retry_failed: bool = False, force: bool = False,
        timeout_s: float = 600.0,
        engine: str = "local", address: str | None = None, progress: bool = False,
        on_result: Callable[[ItemResult], None] | None = None) -> BatchSummary:
    """Build the avatars of many photos.

    Args:
        inputs: photo files, folders (searched recursively) and list files.
        out: the output folder (``OUT/<key>.glb``, ``.html``, ``.report.json``, ``_renders/``,
            ``OUT/manifest.jsonl`` and ``OUT/index.html``, the gallery).
        config: the build configuration of every item.
        workers: parallel workers (default: the machine's CPU count).
        resume: skip items already final in the manifest for the same photo and config.
        retry_failed: with ``resume``, build again the items whose last attempt failed.
        force: start again in a folder that holds a batch (outputs are overwritten).
        timeout_s: per-item time limit; an item over it is killed and recorded as failed.
        engine: "local" (processes) or "ray" (``address``: a cluster, None: a local Ray).
        progress: draw a progress line on stderr.
        on_result: called with each item's result as soon as it is recorded.

    Returns:
        :class:`BatchSummary`.

    Raises:
        BatchError: no inputs, or ``out`` holds a batch and neither ``resume`` nor ``force``.
        ConfigError: bad workers, engine or timeout.
    """
    from avatar.batch.engines import LocalEngine, RayEngine
    from avatar.stages.export import write_files

    started = time.perf_counter()
    workers = workers or os.cpu_count() or 1
    if workers < 1 or timeout_s <= 0:
        raise ConfigError(f"workers must be >= 1 and timeout > 0 (got {workers}, {timeout_s})")
    if engine not in ("local", "ray"):
        raise ConfigError(f"unknown engine {engine!r}: choose local or ray")
    out = Path(out)
    items = collect_inputs(inputs)
    manifest_path = out / MANIFEST
    if manifest_path.exists() and not (resume or force):
        raise OutputExistsError(f"{out} already holds a batch ({MANIFEST}): pass --resume to "
                                "continue it, or --force to build everything again")
    out.mkdir(parents=True, exist_ok=True)
    if force and not resume and manifest_path.exists():
        manifest_path.replace(out / f"{MANIFEST}.previous")
    csha = config_sha256(config)
    previous = read_manifest(manifest_path) if resume else {}

    results: list[ItemResult] = []
    todo: list[tuple[int, BatchItem, str]] = []
    gallery = Gallery(out, items)
    skipped_failed = 0
    for index, item in enumerate(items):
        sha = file_sha256(item.source)
        record = previous.get(item.key)
        known_failure = record is not None and record.get("status") == "failed"
        if record is not None and is_final(record, sha, csha, out) and not (
                known_failure and retry_failed):
            results.append(ItemResult(key=item.key, source=str(item.source), sha256=sha,
                                      status="skipped", outputs=tuple(record.get("outputs", ())),
                                      error_type=record.get("error_type"),
                                      error=record.get("error")))
            skipped_failed += known_failure
            gallery.set(item.key, record)
        else:
            todo.append((index, item, sha))
    gallery.write()
    manifest = Manifest(manifest_path, csha)
    bar = _Progress(len(todo), progress)

    def record_result(result: ItemResult) -> None:
        manifest.append(result)
        results.append(result)
        bar.update(result)
        gallery.set(result.key, dataclasses.asdict(result))
        gallery.write()
        if on_result is not None:
            on_result(result)

    interrupted = False
    pool = None
    try:
        if todo:
            n = min(workers, len(todo))
            pool = LocalEngine(n, config) if engine == "local" else RayEngine(n, config, address)
        queue = list(reversed(todo))
        busy: dict[int, tuple[int, BatchItem, str, float]] = {}
        while queue or busy:
            for slot in range(len(pool.slots)):
                if slot not in busy and queue:
                    index, item, sha = queue.pop()
                    pool.submit(slot, index, item)
                    busy[slot] = (index, item, sha, time.perf_counter())
            for slot, kind, value in pool.wait(set(busy), timeout=0.5):
                index, item, sha, t0 = busy.pop(slot)
                if kind == "result":
                    payload = value[1]
                    outputs: tuple[str, ...] = ()
                    if payload["status"] == "ok":
                        files = payload["files"]
                        write_files(out, files, force=True)
                        outputs = tuple(sorted(files))
                    result = ItemResult(
                        key=item.key, source=str(item.source), sha256=sha,
                        status=payload["status"], outputs=outputs,
                        error_type=payload.get("error_type"), error=payload.get("error"),
                        seconds=payload["seconds"], timings=payload.get("timings") or {},
                        plan=payload.get("plan"), worker=pool.worker_name(slot),
                        rss_mb=payload.get("rss_mb"), iou=payload.get("iou"))
                else:
                    result = ItemResult(key=item.key, source=str(item.source), sha256=sha,
                                        status="failed", error_type="WorkerCrashed", error=value,
                                        seconds=time.perf_counter() - t0)
                record_result(result)
            now = time.perf_counter()
            for slot, (index, item, sha, t0) in list(busy.items()):
                if now - t0 > timeout_s:
                    pool.kill(slot)
                    del busy[slot]
                    result = ItemResult(key=item.key, source=str(item.source), sha256=sha,
                                        status="failed", error_type="Timeout",
                                        error=f"the item took over {timeout_s:.0f} s and was "
                                              "stopped: raise --timeout for very large photos",
                                        seconds=now - t0)
                    record_result(result)
    except KeyboardInterrupt:
        interrupted = True  # items in flight are abandoned: nothing of theirs was written
    finally:
        bar.close()
        manifest.close()
        if pool is not None:
            pool.close()
    counts = Counter(r.status for r in results)
    return BatchSummary(total=len(items), ok=counts["ok"], failed=counts["failed"],
                        skipped=counts["skipped"], seconds=time.perf_counter() - started,
                        manifest=manifest_path, results=tuple(results), interrupted=interrupted,
                        skipped_failed=skipped_failed, gallery=gallery.path)


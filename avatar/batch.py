"""``avatar batch``: many photos, in parallel, resumable, nothing lost.

The driver process owns the output folder: workers (processes on this machine, or Ray actors
on a cluster) build avatars in memory and send back the files' bytes; the driver writes each
file atomically, then appends one line to ``OUT/manifest.jsonl`` and flushes it to disk.
A crash of the driver therefore loses at most the items in flight, and a crash of a worker
(a segfault, the kernel's OOM killer, a time-out) becomes a failed manifest line while the
batch goes on.

``--resume`` skips every input whose last manifest line is final for the same content hash
and configuration: ``ok`` (outputs present) or a failure that would repeat (an unusable photo,
no person, ...). Crashes, time-outs and internal errors are retried.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from avatar.config import PRESETS, BuildConfig
from avatar.errors import AvatarError, ConfigError, OutputExistsError
from avatar.pipeline import safe_name

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp", ".bmp", ".tif", ".tiff")
LIST_SUFFIXES = (".txt", ".lst", ".list")
MANIFEST = "manifest.jsonl"
#: Failures that repeat for the same photo and config: --resume does not retry them.
FINAL_ERRORS = ("InputError", "DetectionError", "FitError", "MeshError")
EXIT_SOME_FAILED = 10
EXIT_INTERRUPTED = 130


class BatchError(AvatarError):
    """The batch cannot start (bad inputs, an output folder holding another batch)."""

    exit_code = 2


@dataclass(frozen=True)
class BatchItem:
    """One input photo and the output name it gets (unique in the batch, safe as a file name)."""

    source: Path
    key: str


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

    def to_json(self, config_sha: str) -> str:
        record = dataclasses.asdict(self)
        record["outputs"] = list(self.outputs)
        record["config_sha256"] = config_sha
        record["finished_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        return json.dumps(record, sort_keys=True)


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

    @property
    def exit_code(self) -> int:
        if self.interrupted:
            return EXIT_INTERRUPTED
        return 0 if self.failed == 0 else EXIT_SOME_FAILED

    def table(self) -> str:
        """A human-readable summary: counts, failures by type, throughput."""
        done = self.ok + self.failed
        rate = 60.0 * done / self.seconds if self.seconds > 0 else 0.0
        lines = [f"{'items':<10}{self.total:>6}", f"{'ok':<10}{self.ok:>6}",
                 f"{'failed':<10}{self.failed:>6}", f"{'skipped':<10}{self.skipped:>6}",
                 f"{'time':<10}{self.seconds:>6.0f} s  ({rate:.1f} photos/min)"]
        errors = Counter(r.error_type for r in self.results if r.status == "failed")
        for etype, n in errors.most_common():
            example = next(r for r in self.results if r.error_type == etype)
            lines.append(f"  {etype}: {n}  e.g. {example.source}: {example.error}")
        return "\n".join(lines)


# -- inputs ---------------------------------------------------------------------------------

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


def file_sha256(path: Path) -> str:
    """Content hash of a file ("missing" when it cannot be read)."""
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                digest.update(chunk)
    except OSError:
        return "missing"
    return digest.hexdigest()


def config_sha256(config: BuildConfig) -> str:
    """Hash of everything that changes a build's outputs (the config and the version)."""
    from avatar import __version__

    text = json.dumps({"config": config.to_dict(), "version": __version__}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


# -- the manifest ---------------------------------------------------------------------------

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


class _Manifest:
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


def _is_final(record: dict, sha: str, config_sha: str, out: Path) -> bool:
    if record.get("sha256") != sha or record.get("config_sha256") != config_sha:
        return False
    if record.get("status") == "ok":
        return all((out / name).exists() for name in record.get("outputs", []))
    return record.get("status") == "failed" and record.get("error_type") in FINAL_ERRORS


# -- the work of one item (runs in a worker) ------------------------------------------------

def _error_family(exc: BaseException) -> str:
    """The error class users act on: the first toolkit error class below AvatarError."""
    for cls in type(exc).__mro__:
        if cls.__name__ in FINAL_ERRORS:
            return cls.__name__
    return type(exc).__name__


def build_item(source: Path | bytes, key: str, config: BuildConfig, label: str | None = None
               ) -> dict:
    """Build one avatar in memory; never raises for a bad photo.

    Args:
        source: a photo path, or the photo file's bytes (sent to a remote worker).
        key: the output name. config: the build configuration.
        label: the photo's original path, named in error messages instead of the temporary
            file that holds ``source`` bytes.

    Returns:
        dict with ``status`` ("ok"/"failed"), ``files`` (name -> bytes), ``error_type``,
        ``error``, ``seconds``, ``timings``, ``plan``, ``rss_mb`` (resident memory after).
    """
    from avatar.pipeline import build

    start = time.perf_counter()
    tmp = None
    try:
        if isinstance(source, bytes):  # a photo shipped to a remote worker
            fd, tmp = tempfile.mkstemp(prefix="avatar-", suffix=f"-{key}")
            with os.fdopen(fd, "wb") as f:
                f.write(source)
            source = Path(tmp)
        result = build(source, None, config, name=key)
        out = {"status": "ok", "files": result.files, "timings": result.report["timings_s"],
               "plan": result.report["plan"]}
    except AvatarError as exc:
        text = str(exc) if tmp is None or label is None else str(exc).replace(tmp, label)
        out = {"status": "failed", "files": {}, "error_type": _error_family(exc),
               "error": f"{type(exc).__name__}: {text}"}
    except Exception as exc:  # noqa: BLE001 - an item's bug must not stop the batch
        log.debug("internal error on %s", key, exc_info=True)
        out = {"status": "failed", "files": {}, "error_type": "InternalError",
               "error": f"{type(exc).__name__}: {exc}"}
    finally:
        if tmp is not None:
            os.unlink(tmp)
    out["seconds"] = time.perf_counter() - start
    out["rss_mb"] = _rss_mb()
    return out


def _rss_mb() -> float:
    """Current resident set size of this process in MB (Linux), else the peak."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
    except OSError:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _limit_threads(threads: int) -> None:
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    import torch

    torch.set_num_threads(threads)


def _worker_main(conn, config_dict: dict, threads: int) -> None:
    """A local worker process: builds items sent on ``conn`` until it receives None."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the driver decides what Ctrl-C stops
    _limit_threads(threads)
    config = config_from_dict(config_dict)
    while True:
        try:
            task = conn.recv()
        except EOFError:
            return
        if task is None:
            return
        index, source, key = task
        conn.send((index, build_item(Path(source), key, config)))


def config_from_dict(data: dict) -> BuildConfig:
    """Rebuild a :class:`BuildConfig` from :meth:`BuildConfig.to_dict` output."""
    from avatar import config as cfg

    kinds = {f.name: f.type for f in dataclasses.fields(BuildConfig)}
    nested = {}
    for name, value in data.items():
        if isinstance(value, dict):
            cls = getattr(cfg, kinds[name])
            nested[name] = cls(**{k: tuple(v) if isinstance(v, list) else v
                                  for k, v in value.items()})
        else:
            nested[name] = value
    return BuildConfig(**nested)


# -- engines --------------------------------------------------------------------------------

class _LocalEngine:
    """Worker processes on this machine (spawned: no inherited OpenGL or torch state)."""

    name = "local"

    def __init__(self, workers: int, config: BuildConfig):
        self.ctx = multiprocessing.get_context("spawn")
        self.config_dict = config.to_dict()
        self.threads = max(1, (os.cpu_count() or 1) // workers)
        self.slots: list = [None] * workers
        for slot in range(workers):
            self._start(slot)

    def _start(self, slot: int) -> None:
        parent, child = self.ctx.Pipe()
        proc = self.ctx.Process(target=_worker_main, args=(child, self.config_dict, self.threads),
                                daemon=True, name=f"avatar-worker-{slot}")
        proc.start()
        child.close()
        self.slots[slot] = (proc, parent)

    def submit(self, slot: int, index: int, item: BatchItem) -> None:
        task = (index, str(item.source), item.key)
        proc, conn = self.slots[slot]
        if proc.is_alive():
            try:
                conn.send(task)
                return
            except (BrokenPipeError, OSError):
                pass
        proc.join(timeout=5)  # died while idle: replace it and hand the item to the new one
        self._start(slot)
        self.slots[slot][1].send(task)

    def worker_name(self, slot: int) -> str:
        return f"local-{self.slots[slot][0].pid}"

    def wait(self, busy: set[int], timeout: float):
        """Events: (slot, "result", (index, payload)) or (slot, "crash", description)."""
        handles = {}
        for slot in busy:
            proc, conn = self.slots[slot]
            handles[conn] = (slot, "conn")
            handles[proc.sentinel] = (slot, "dead")
        events, seen = [], set()
        for ready in multiprocessing.connection.wait(list(handles), timeout):
            slot, kind = handles[ready]
            if slot in seen:
                continue
            proc, conn = self.slots[slot]
            if kind == "conn" or conn.poll():
                try:
                    events.append((slot, "result", conn.recv()))
                    seen.add(slot)
                    continue
                except (EOFError, OSError):
                    pass
            proc.join(timeout=5)
            code = proc.exitcode
            what = (f"signal {-code} ({signal.Signals(-code).name})" if code is not None and code < 0
                    else f"exit code {code}")
            hint = " (out of memory?)" if code == -signal.SIGKILL else ""
            events.append((slot, "crash", f"the worker process died: {what}{hint}"))
            seen.add(slot)
            self._start(slot)
        return events

    def kill(self, slot: int) -> None:
        proc, _ = self.slots[slot]
        proc.kill()
        proc.join(timeout=5)
        self._start(slot)

    def close(self) -> None:
        for proc, conn in self.slots:
            try:
                conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        for proc, _ in self.slots:
            proc.join(timeout=3)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout=3)


class _RayEngine:
    """Ray actors (one per worker, models loaded once each); photos travel as bytes."""

    name = "ray"

    def __init__(self, workers: int, config: BuildConfig, address: str | None):
        host = (address or "127.0.0.1").rsplit(":", 1)[0]
        local = host in ("127.0.0.1", "localhost", "::1")
        if local:
            # Ray replaces a loopback address by the machine's network address unless it runs
            # in single-node mode; a local batch keeps every socket on the loopback interface.
            # (Read when ray is first imported.)
            os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        try:
            import ray
        except ImportError as exc:
            from avatar.errors import DependencyError

            raise DependencyError("--engine ray needs Ray: pip install 'avatar[distributed]' "
                                  f"(ray==2.60.0) ({exc})") from exc
        self.ray = ray
        self._owns = not ray.is_initialized()
        if self._owns:
            ray.init(address=address, include_dashboard=False, log_to_driver=False,
                     configure_logging=False, **({"_node_ip_address": "127.0.0.1"} if local else {}))
        threads = max(1, int(ray.available_resources().get("CPU", 1)) // workers)

        @ray.remote(num_cpus=1, max_restarts=0)
        class Worker:
            def __init__(self, config_dict):
                _limit_threads(threads)
                self.config = config_from_dict(config_dict)

            def build(self, data: bytes, key: str, label: str):
                return build_item(data, key, self.config, label)

            def name(self):
                return f"ray-{os.getpid()}@{os.uname().nodename}"

        self._cls = Worker
        self.config_dict = config.to_dict()
        self.slots = [self._cls.remote(self.config_dict) for _ in range(workers)]
        self.pending: dict = {}  # object ref -> (slot, index)
        self.names: dict[int, str] = {}

    def submit(self, slot: int, index: int, item: BatchItem) -> None:
        try:
            data = item.source.read_bytes()
        except OSError:
            data = b""  # fails in the worker as an empty file, like a local item
        ref = self.slots[slot].build.remote(data, item.key, str(item.source))
        self.pending[ref] = (slot, index)

    def worker_name(self, slot: int) -> str:
        if slot not in self.names:
            try:
                self.names[slot] = self.ray.get(self.slots[slot].name.remote(), timeout=30)
            except Exception:  # noqa: BLE001 - a name is cosmetic
                self.names[slot] = f"ray-{slot}"
        return self.names[slot]

    def wait(self, busy: set[int], timeout: float):
        refs = [r for r, (slot, _) in self.pending.items() if slot in busy]
        if not refs:
            time.sleep(timeout)
            return []
        ready, _ = self.ray.wait(refs, num_returns=1, timeout=timeout)
        events = []
        for ref in ready:
            slot, index = self.pending.pop(ref)
            try:
                events.append((slot, "result", (index, self.ray.get(ref))))
            except self.ray.exceptions.RayError as exc:
                events.append((slot, "crash", f"the Ray worker died: {type(exc).__name__}: "
                                              f"{str(exc).splitlines()[0][:200]}"))
                self._restart(slot)
        return events

    def _restart(self, slot: int) -> None:
        self.ray.kill(self.slots[slot], no_restart=True)
        self.slots[slot] = self._cls.remote(self.config_dict)
        self.names.pop(slot, None)

    def kill(self, slot: int) -> None:
        for ref, (s, _) in list(self.pending.items()):
            if s == slot:
                del self.pending[ref]
        self._restart(slot)

    def close(self) -> None:
        for actor in self.slots:
            self.ray.kill(actor, no_restart=True)
        if self._owns:
            self.ray.shutdown()


# -- the driver -----------------------------------------------------------------------------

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


def run(inputs, out, config: BuildConfig = PRESETS["balanced"], workers: int | None = None, *,
        resume: bool = False, force: bool = False, timeout_s: float = 600.0,
        engine: str = "local", address: str | None = None, progress: bool = False,
        on_result: Callable[[ItemResult], None] | None = None) -> BatchSummary:
    """Build the avatars of many photos.

    Args:
        inputs: photo files, folders (searched recursively) and list files.
        out: the output folder (``OUT/<key>.glb``, ``.report.json``, ``_renders/``, and
            ``OUT/manifest.jsonl``).
        config: the build configuration of every item.
        workers: parallel workers (default: the machine's CPU count).
        resume: skip items already final in the manifest for the same photo and config.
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
    from avatar.export import write_files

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
    for index, item in enumerate(items):
        sha = file_sha256(item.source)
        record = previous.get(item.key)
        if record is not None and _is_final(record, sha, csha, out):
            results.append(ItemResult(key=item.key, source=str(item.source), sha256=sha,
                                      status="skipped", outputs=tuple(record.get("outputs", ())),
                                      error_type=record.get("error_type")))
        else:
            todo.append((index, item, sha))
    manifest = _Manifest(manifest_path, csha)
    bar = _Progress(len(todo), progress)
    interrupted = False
    pool = None
    try:
        if todo:
            n = min(workers, len(todo))
            pool = _LocalEngine(n, config) if engine == "local" else _RayEngine(n, config, address)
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
                        rss_mb=payload.get("rss_mb"))
                else:
                    result = ItemResult(key=item.key, source=str(item.source), sha256=sha,
                                        status="failed", error_type="WorkerCrashed", error=value,
                                        seconds=time.perf_counter() - t0)
                manifest.append(result)
                results.append(result)
                bar.update(result)
                if on_result is not None:
                    on_result(result)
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
                    manifest.append(result)
                    results.append(result)
                    bar.update(result)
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
                        manifest=manifest_path, results=tuple(results), interrupted=interrupted)


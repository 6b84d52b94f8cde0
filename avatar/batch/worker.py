"""The work of one batch item, as a worker process or a Ray actor runs it."""

from __future__ import annotations

import logging
import os
import signal
import tempfile
import time
from pathlib import Path

from avatar.batch.manifest import FINAL_ERRORS
from avatar.config import BuildConfig, config_from_dict
from avatar.errors import AvatarError
from avatar.system import current_rss_mb, limit_threads

log = logging.getLogger(__name__)


def error_family(exc: BaseException) -> str:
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
               "plan": result.report["plan"],
               "iou": result.report["verify"]["silhouette_iou"]}
    except AvatarError as exc:
        text = str(exc) if tmp is None or label is None else str(exc).replace(tmp, label)
        out = {"status": "failed", "files": {}, "error_type": error_family(exc),
               "error": f"{type(exc).__name__}: {text}"}
    except Exception as exc:  # noqa: BLE001 - an item's bug must not stop the batch
        log.debug("internal error on %s", key, exc_info=True)
        out = {"status": "failed", "files": {}, "error_type": "InternalError",
               "error": f"{type(exc).__name__}: {exc}"}
    finally:
        if tmp is not None:
            os.unlink(tmp)
    out["seconds"] = time.perf_counter() - start
    out["rss_mb"] = current_rss_mb()
    return out


def worker_main(conn, config_dict: dict, threads: int) -> None:
    """A local worker process: builds items sent on ``conn`` until it receives None."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the driver decides what Ctrl-C stops
    limit_threads(threads)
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

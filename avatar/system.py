"""Process-level helpers: thread counts, memory, file hashes, and telling torch tensors apart
without importing torch.

Nothing here changes global state at import (nothing here imports torch: ``limit_threads``
sets its threads only where it is imported already); each helper changes only what its name
says.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import resource
import sys


def is_tensor(x) -> bool:
    """Whether ``x`` is a torch tensor (``isinstance(x, torch.Tensor)``), without importing torch.

    If torch was never imported, nothing can be a tensor: code that takes numpy or torch inputs
    calls this to keep its numpy paths free of torch's import (~1.5 s on 2 cores).
    """
    tensor = getattr(sys.modules.get("torch"), "Tensor", None)
    return tensor is not None and isinstance(x, tensor)


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file, read in 1 MiB chunks.

    Raises:
        OSError: the file cannot be read.
    """
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def cpu_model() -> str:
    """The CPU's model name and this process's usable core count, e.g. ``"AMD EPYC 7B13 (2 cores)"``.

    Benchmarks print it beside every timing: machines of one kind differ up to 3x. Reads Linux's
    ``/proc/cpuinfo``; elsewhere ``platform.processor()``.
    """
    import platform

    name = ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    name = name or platform.processor() or platform.machine() or "unknown CPU"
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{name} ({cores} cores)"


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, MB (Linux: ``ru_maxrss`` is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def current_rss_mb() -> float:
    """Current resident set size of this process in MB (Linux ``/proc``), else the peak."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
    except OSError:
        return peak_rss_mb()


def limit_threads(threads: int) -> None:
    """Limit this process's native thread pools (OpenMP, MKL, OpenBLAS, torch) to ``threads``.

    For worker processes: call before the heavy libraries start their pools.
    """
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    torch = sys.modules.get("torch")  # not imported yet: it reads OMP_NUM_THREADS when it is
    if torch is not None:
        torch.set_num_threads(threads)


@contextlib.contextmanager
def blas_threads(n: int | None):
    """Run the BLAS libraries loaded now (numpy's OpenBLAS, and scipy's once ``scipy.linalg``
    is imported) with ``n`` threads, restoring them afterwards. The setting is the process's:
    a caller on another thread sees it too.

    The body fit's arrays are small (a few thousand vertices by ~100 bones): one thread is as
    fast as two on an idle machine and twice as fast when another process loads the cores
    (OpenBLAS threads spin waiting for each other). ``None`` leaves the setting alone.
    """
    if n is None:
        yield
        return
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=n, user_api="blas"):
        yield


__all__ = ["blas_threads", "is_tensor", "sha256_file", "peak_rss_mb", "current_rss_mb", "limit_threads"]

"""What every training script does first: seeds, threads, the run folder."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch


def start_run(seed: int, threads: int, out: str | Path) -> tuple[np.random.Generator, Path]:
    """Seed torch and numpy with ``seed``, run torch on ``threads`` intra-op threads, create the
    run folder ``out``.

    Returns:
        (the run's numpy generator, the run folder).
    """
    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    return np.random.default_rng(seed), folder

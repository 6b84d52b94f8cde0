"""What every training script shares: seeds, threads, the run folder, the schedule, colour jitter."""

from __future__ import annotations

import math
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


def run_fraction(step: int, elapsed_s: float, steps: int, budget_s: float) -> float | None:
    """How much of a run is done, in [0, 1]: over the step budget when ``steps`` is set (> 0),
    else over the time budget; None once either budget is spent (the run stops)."""
    if elapsed_s > budget_s or (steps and step >= steps):
        return None
    return min(1.0, step / steps if steps else elapsed_s / budget_s)


def set_cosine_lr(opt, base_lr: float, frac: float) -> float:
    """Set every parameter group's learning rate on a cosine from ``base_lr`` at ``frac`` 0
    down to 5% of it at 1; returns the rate."""
    lr = base_lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))
    for group in opt.param_groups:
        group["lr"] = lr
    return lr


def colour_jitter(image: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """(B, C, H, W) with RGB in channels 0-2: a copy with each image's channels scaled by
    U(0.75, 1.25) and clipped to [0, 1] (the photo's exposure and white balance)."""
    image = image.clone()
    gain = torch.from_numpy(rng.uniform(0.75, 1.25, (len(image), 3, 1, 1))).float()
    image[:, :3] = (image[:, :3] * gain).clamp_(0, 1)
    return image


def register_weights(models: Path, name: str, entry: dict, files: dict) -> dict:
    """Add (or replace) ``name`` in ``models/registry.json``: ``entry`` with a ``files`` table
    of each role's file (relative to ``models``), sha256 and size; written atomically.

    Args:
        models: the ``models/`` folder; name: the registry name; entry: its other fields
            (kind, description, config, training, metrics, command).
        files: role -> path of a file under ``models``.

    Returns:
        the entry as registered.
    """
    import hashlib
    import json
    import os

    def item(path: Path) -> dict:
        path = Path(path)
        return {"file": path.relative_to(models).as_posix(),
                "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
                "bytes": path.stat().st_size}

    reg_path = models / "registry.json"
    registry = json.loads(reg_path.read_text()) if reg_path.exists() else {}
    kind = entry.get("kind")
    registry[name] = {"kind": kind, "description": entry.get("description"),
                      "files": {role: item(p) for role, p in files.items()},
                      **{k: v for k, v in entry.items() if k not in ("kind", "description")}}
    tmp = reg_path.with_name(reg_path.name + ".part")
    tmp.write_text(json.dumps(registry, indent=2) + "\n")
    os.replace(tmp, reg_path)
    return registry[name]


def save_best(out: Path, net, config) -> None:
    """``out/best.pt``: the network's weights and its dataclass config as a dict, what
    :func:`export_best` reads."""
    torch.save({"state": net.state_dict(), "config": dict(config.__dict__)},
               Path(out) / "best.pt")


def export_best(run: Path, build, export_onnx, name: str) -> tuple[dict, Path, Path]:
    """A run's best checkpoint (``run/best.pt``: ``state`` and ``config``) as the shipped
    weights ``models/weights/<name>.onnx`` and ``<name>.pt``.

    Args:
        run: the run folder. build: config dict -> the untrained network (its class).
        export_onnx: (net, path) -> None, the network's ONNX export. name: the registry name.

    Returns:
        (the checkpoint, the ONNX path, the torch path).
    """
    from avatar.registry import models_dir

    ckpt = torch.load(Path(run) / "best.pt")
    net = build(ckpt["config"])
    net.load_state_dict(ckpt["state"])
    net.eval()
    weights = models_dir() / "weights"
    onnx_path, pt_path = weights / f"{name}.onnx", weights / f"{name}.pt"
    export_onnx(net, onnx_path)
    torch.save({"state": net.state_dict(), "config": ckpt["config"]}, pt_path)
    return ckpt, onnx_path, pt_path


def write_shard(path: Path, arrays: dict) -> None:
    """``arrays`` as the compressed ``.npz`` ``path``, written under a temporary name and
    renamed (a run stopped mid-write leaves no shard that looks whole)."""
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)


def sample_files(folders, script: str = "train_body.py") -> list[Path]:
    """The sample files (``[0-9]*.npz``, sorted; shards being written, ``*.tmp.npz``, left
    out) of one or more prepared folders (a path, or paths joined by commas).

    Raises:
        SystemExit: a folder holds none (it says which, and the command that makes them:
            ``script prepare``).
    """
    files = []
    for folder in str(folders).split(","):
        found = sorted(p for p in Path(folder).glob("[0-9]*.npz") if ".tmp" not in p.name)
        if not found:
            raise SystemExit(f"no samples in {folder}: run `{script} prepare --out {folder}`")
        files += found
    return files


def load_samples(folders, keys: tuple, missing_hint: str, script: str = "train_body.py"
                 ) -> dict:
    """The arrays ``keys`` of every sample file of ``folders``, concatenated along the first
    axis (file by file, in :func:`sample_files` order; a file with no samples is skipped).

    Raises:
        SystemExit: no samples, or a file lacks a key (the message names it and ends with
            ``missing_hint``, what to run).
    """
    parts = []
    for f in sample_files(folders, script):
        with np.load(f) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise SystemExit(f"{f} has no {', '.join(missing)}: {missing_hint}")
            if len(z[keys[0]]):
                parts.append({k: z[k] for k in keys})
    if not parts:
        raise SystemExit(f"the sample files of {folders} hold no samples: {missing_hint}")
    return {k: np.concatenate([p[k] for p in parts]) for k in keys}


def data_meta(folders) -> list:
    """Each prepared folder's ``meta.json`` (empty when absent), with its ``folder``."""
    import json

    out = []
    for folder in str(folders).split(","):
        meta = Path(folder) / "meta.json"
        out.append(dict(json.loads(meta.read_text()) if meta.exists() else {}, folder=folder))
    return out


def save_checkpoint(out: Path, config, net, step: int) -> None:
    """``out/checkpoint.pt``: the network's config (``config.to_dict()``), weights and step."""
    torch.save({"config": config.to_dict(), "state_dict": net.state_dict(), "step": step},
               Path(out) / "checkpoint.pt")

"""The seeded train/val split of a dataset's episodes and the normalisation statistics of its training part,
shared by the DataModule and the analyses; ``stats.json`` beside the shards records them per split."""

from __future__ import annotations

import errno
import json
import logging
from pathlib import Path

import numpy as np

from ddpwm.data.cache import dataset_fingerprint
from ddpwm.data.reader import TrajectoryDataset
from ddpwm.utils.io import atomic_write

log = logging.getLogger(__name__)


def split_episodes(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded train/val split of n episode positions (sorted); val gets round(n * val_fraction), at least one
    when ``val_fraction > 0`` and n >= 2, and never all of them."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    perm = np.random.default_rng(seed).permutation(n)
    n_val = int(round(n * val_fraction))
    if val_fraction > 0 and n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def normalisation_stats(actions: np.ndarray, proprio: np.ndarray) -> dict[str, list[float]]:
    """Per-dimension mean/std (unbiased, + 1e-6 as DINO-WM) of action rows (M, A) and proprio rows (M', P):
    the z-scoring a world model is trained and planned with."""

    def mean_std(x: np.ndarray) -> tuple[list[float], list[float]]:
        x = np.asarray(x, dtype=np.float64)
        std = x.std(axis=0, ddof=1) if len(x) > 1 else np.zeros(x.shape[1])
        return x.mean(axis=0).tolist(), (std + 1e-6).tolist()

    am, asd = mean_std(actions)
    pm, psd = mean_std(proprio)
    return {"action_mean": am, "action_std": asd, "proprio_mean": pm, "proprio_std": psd}


def store_stats(ds: TrajectoryDataset, train_episodes: np.ndarray, stats: dict[str, list[float]], split_seed: int,
                val_fraction: float) -> None:
    """Add the training split's statistics to ``stats.json`` beside the shards (atomically, for the analyses that
    read it), keyed by dataset fingerprint, split seed and val fraction. Training uses them from memory, so a
    folder that cannot be written (read-only) only skips the file."""
    path = Path(ds.folder) / "stats.json"
    key = f"dataset={dataset_fingerprint(ds)}/split_seed={split_seed}/val_fraction={val_fraction}"
    entry = {**stats, "train_episodes": [ds.refs[e].index for e in train_episodes]}
    try:
        table = json.loads(path.read_text()) if path.exists() else {}
    except (OSError, ValueError):
        table = {}
    if not isinstance(table, dict):
        table = {}
    if table.get(key) == entry:
        return
    table[key] = entry
    try:
        with atomic_write(path) as f:
            f.write(json.dumps(table, indent=1) + "\n")
    except OSError as e:
        read_only = e.errno in (errno.EROFS, errno.EACCES, errno.EPERM)
        log.log(logging.INFO if read_only else logging.WARNING, "normalisation statistics not stored in %s "
                "(%s); they are used from memory", path, e.strerror or e)


def dataset_stats(data_dir: str | Path, val_fraction: float = 0.1, split_seed: int = 42) -> dict[str, list[float]]:
    """The action/proprio scaling a world model trained on ``data_dir`` plans with: the training split's entry
    of its ``stats.json`` (written by the DataModule) when there is one, else the same statistics computed here
    (the DataModule's seeded split, ``ddpwm/conf/data/default.yaml``'s ``val_fraction`` / ``split_seed``)."""
    path = Path(data_dir) / "stats.json"
    keys = ("action_mean", "action_std", "proprio_mean", "proprio_std")
    if path.is_file():
        entries = json.loads(path.read_text())
        entry = entries[sorted(entries)[0]]
        return {k: entry[k] for k in keys}
    ds = TrajectoryDataset(data_dir)
    if len(ds) == 0:
        raise ValueError(f"{data_dir}: no episodes to compute action/proprio statistics from")
    train, _ = split_episodes(len(ds), val_fraction, split_seed)
    eps = [ds.episode(int(i), images=False) for i in train]
    return normalisation_stats(np.concatenate([e.actions for e in eps]), np.concatenate([e.proprio for e in eps]))

"""The seeded train/val split of a dataset's episodes, shared by the DataModule and the analyses."""

from __future__ import annotations

import numpy as np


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

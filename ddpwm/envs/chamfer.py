"""Chamfer distance between particle sets, batched in torch: the Rope and Granular evaluation metric.

``CD(A, B) = mean_a min_b |a - b| + mean_b min_a |a - b|`` with Euclidean (not squared) distances, in the
units of the points (table units for our envs). This is the sum of the two mean nearest-neighbour distances,
goal -> current plus current -> goal, as DINO-WM scores Rope and Granular. Identical sets give exactly 0.
"""

from __future__ import annotations

import numpy as np
import torch


def chamfer_distance(a: torch.Tensor | np.ndarray, b: torch.Tensor | np.ndarray, chunk: int = 8) -> torch.Tensor:
    """Chamfer distance of point sets ``a`` (B, N, D) or (N, D) and ``b`` (B, M, D) or (M, D).

    Returns (B,) float64 (a 0-d tensor for unbatched input). ``chunk`` bounds memory: the (chunk, N, M)
    distance matrix is the largest tensor built. Distances are computed exactly (no matmul expansion, whose
    cancellation would make identical sets come out slightly above zero).
    """
    ta = torch.as_tensor(a, dtype=torch.float64)
    tb = torch.as_tensor(b, dtype=torch.float64)
    unbatched = ta.ndim == 2 and tb.ndim == 2
    if ta.ndim == 2:
        ta = ta.unsqueeze(0)
    if tb.ndim == 2:
        tb = tb.unsqueeze(0)
    if ta.ndim != 3 or tb.ndim != 3 or ta.shape[-1] != tb.shape[-1]:
        raise ValueError(
            f"chamfer_distance expects (B, N, D) and (B, M, D) point sets, got {tuple(ta.shape)} and {tuple(tb.shape)}"
        )
    if ta.shape[1] == 0 or tb.shape[1] == 0:
        raise ValueError(f"chamfer_distance needs non-empty point sets, got {tuple(ta.shape)} and {tuple(tb.shape)}")
    ta, tb = _broadcast_batch(ta, tb)  # a single goal set scores a batch of states, and vice versa
    out = []
    for i in range(0, ta.shape[0], chunk):
        d = torch.cdist(ta[i : i + chunk], tb[i : i + chunk], compute_mode="donot_use_mm_for_euclid_dist")  # (b, N, M)
        out.append(d.min(dim=2).values.mean(dim=1) + d.min(dim=1).values.mean(dim=1))  # (b,)
    cd = torch.cat(out)
    return cd[0] if unbatched else cd


def _broadcast_batch(ta: torch.Tensor, tb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Broadcast the batch dimension only (the sets may have different sizes N and M)."""
    batch = torch.broadcast_shapes(ta.shape[:1], tb.shape[:1])
    return ta.expand(batch[0], -1, -1), tb.expand(batch[0], -1, -1)

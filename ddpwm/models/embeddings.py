"""Per-step action / proprio embeddings and the 404-d token layout ``[visual | proprio | action]``.

DINO-WM embeds each model step's action (frameskip x env action) and proprio with a ``Conv1d(k=1)``, i.e. a
per-step linear map, to 10 dims each and tiles them onto every patch token. ``nn.Linear`` over the last axis is
the same map without the transposes.
"""

from __future__ import annotations

import torch
import torch.nn as nn


class StepEmbedding(nn.Module):
    """Linear embedding of a per-step vector: (B, T, in_dim) -> (B, T, emb_dim)."""

    def __init__(self, in_dim: int, emb_dim: int = 10):
        super().__init__()
        self.in_dim, self.emb_dim = in_dim, emb_dim
        self.proj = nn.Linear(in_dim, emb_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"expected last dim {self.in_dim}, got shape {tuple(x.shape)}")
        return self.proj(x)

    @torch.no_grad()
    def make_orthogonal_(self, generator: torch.Generator | None = None) -> None:
        """Set the map to a random one with orthonormal columns (every singular value 1) and zero bias: a
        well-conditioned embedding, so ``invert`` of a predicted embedding does not amplify its error. With
        ``emb_dim < in_dim`` the rows are orthonormal instead (a projection: some directions are dropped)."""
        nn.init.orthogonal_(self.proj.weight, generator=generator)  # (emb_dim, in_dim), W^T W = I when emb >= in
        self.proj.bias.zero_()

    def invert(self, y: torch.Tensor) -> torch.Tensor:
        """Least-squares inverse: embeddings (..., emb_dim) -> the vectors (..., in_dim) they embed, exact for an
        embedded vector when the map has full column rank; a predicted embedding is projected onto the map's range.
        The distance between two inverted embeddings is in the input's units whatever scale training gave the map."""
        if y.shape[-1] != self.emb_dim:
            raise ValueError(f"expected last dim {self.emb_dim}, got shape {tuple(y.shape)}")
        w = self.proj.weight.float()  # (emb_dim, in_dim)
        return (y.float() - self.proj.bias.float()) @ torch.linalg.pinv(w).T  # (..., in_dim)


def tile_tokens(visual: torch.Tensor, *per_step: torch.Tensor) -> torch.Tensor:
    """Concatenate per-step vectors onto every patch token.

    visual (B, T, N, Dv), each per_step (B, T, d_j) -> (B, T, N, Dv + sum d_j).
    """
    B, T, N, _ = visual.shape
    tiles = [p.unsqueeze(2).expand(B, T, N, p.shape[-1]) for p in per_step]
    return torch.cat([visual, *tiles], dim=-1)

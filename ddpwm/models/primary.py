"""Step 3 of DDP-WM: the Sparse Primary Dynamics Predictor with the adaptive sparse size (Appendix E).

k = max(k_min, max over the batch of the changed count) (capped at N). Every sample's changed patches are taken
and the rest of its k slots is filled with randomly chosen *static* patches: random scores in [0, 1) plus 2 on
changed patches, then top-k, so the changed ones always come first and the fill is uniform over static ones.
The padding only makes the batch rectangular: in attention, keys at padding slots are masked out (each token
may still attend to itself), so the prediction of the changed tokens does not depend on the padding nor on k,
hence not on the other samples of the batch. The position embedding is added to the gathered tokens, and the
ViT (dim 404, 6 layers, 16 heads of 64, MLP 2048) outputs the next-frame foreground tokens directly.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from ddpwm.models.blocks import Transformer


@dataclass
class PrimaryConfig:
    depth: int = 6
    heads: int = 16
    head_dim: int = 64
    mlp_dim: int = 2048
    dropout: float = 0.1
    k_min: int = 32
    # True (the official release): the k selected patches are all predicted by the primary and attend to each
    # other, the static padding too, and the LRM corrects only the other N - k; False: padding masked and discarded
    pad_as_foreground: bool = False


def sparse_size(counts, k_min: int, num_patches: int | None = None) -> int:
    """The adaptive sparse size (Appendix E): k = max(k_min, max of the per-sample changed ``counts`` over the
    batch), at most ``num_patches``. ``counts``: a (B,) tensor or array (a tensor costs one host sync)."""
    k = max(k_min, int(counts.max()))
    return k if num_patches is None else min(num_patches, k)


def select_sparse(
    mask: torch.Tensor, k_min: int, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Adaptive sparse selection.

    mask (B, N) bool -> idx (B, k) long patch indices (distinct per row, changed patches first),
    is_fg (B, k) bool (True where idx is a changed patch, False at static padding).
    """
    B, N = mask.shape
    k = sparse_size(mask.sum(dim=1), k_min, N)  # one host sync: k sets the shape
    noise_device = generator.device if generator is not None else mask.device  # a CPU generator may drive CUDA
    scores = torch.rand(B, N, generator=generator, device=noise_device).to(mask.device) + 2.0 * mask  # (B, N)
    idx = scores.topk(k, dim=1).indices  # (B, k)
    return idx, mask.gather(1, idx)


def gather_tokens(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, N, D), idx (B, k) -> x[b, idx[b]] (B, k, D)."""
    return x.gather(1, idx.unsqueeze(-1).expand(*idx.shape, x.shape[-1]))


def scatter_tokens(base: torch.Tensor, idx: torch.Tensor, src: torch.Tensor) -> torch.Tensor:
    """Out-of-place: a copy of base (B, N, D) with rows idx (B, k) replaced by src (B, k, D)."""
    return base.scatter(1, idx.unsqueeze(-1).expand_as(src), src)


class PrimaryPredictor(nn.Module):
    def __init__(self, cfg: PrimaryConfig, dim: int, num_patches: int):
        super().__init__()
        self.cfg = cfg
        self.pos = nn.Parameter(torch.zeros(num_patches, dim))
        nn.init.trunc_normal_(self.pos, std=0.02)
        self.vit = Transformer(dim, cfg.depth, cfg.heads, cfg.head_dim, cfg.mlp_dim, cfg.dropout)

    def forward(self, fused: torch.Tensor, idx: torch.Tensor, is_fg: torch.Tensor) -> torch.Tensor:
        """fused (B, N, D), idx / is_fg (B, k) -> predicted next-frame tokens at idx (B, k, D)."""
        k = idx.shape[1]
        x = gather_tokens(fused, idx) + self.pos[idx]  # (B, k, D)
        eye = torch.eye(k, dtype=torch.bool, device=idx.device)
        attn_mask = (is_fg[:, None, :] | eye).unsqueeze(1)  # (B, 1, k, k): keys = changed tokens + self
        return self.vit(x, attn_mask)

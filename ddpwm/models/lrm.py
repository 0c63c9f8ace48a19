"""Stage 4 of DDP-WM: the Low-Rank Correction Module (Eq. 3).

    z'_{t+1,bg} = z'_{t,bg} + CA(Q = z'_{t,bg} + e_pos, K = V = z'_{t+1,fg})

One cross-attention layer (4 heads, no dropout). Keys are the primary predictor's outputs at *changed* patches
only: its static padding slots are masked out. A sample without any changed patch gets no update. The queries
are computed for all N patches (one dense op, cheaper than a ragged gather); ``assemble`` keeps the result only
at background patches. The LayerNorms of the reference sit on the query and key inputs (pre-LN), so the
residual of Eq. 3 is exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from ddpwm.models.blocks import CrossAttention
from ddpwm.models.primary import gather_tokens, scatter_tokens


@dataclass
class LRMConfig:
    heads: int = 4
    dropout: float = 0.0
    head_dim: int | None = None  # None: token dim / heads (404 / 4 = 101, the reference); 64 suits fused kernels


def assemble(background: torch.Tensor, fg: torch.Tensor, idx: torch.Tensor, is_fg: torch.Tensor) -> torch.Tensor:
    """Next frame: background (B, N, D) everywhere except the changed patches idx[is_fg], which get fg (B, k, D)."""
    src = torch.where(is_fg.unsqueeze(-1), fg, gather_tokens(background, idx))  # padding slots keep background
    return scatter_tokens(background, idx, src)


class LowRankCorrection(nn.Module):
    def __init__(self, cfg: LRMConfig, dim: int, num_patches: int):
        super().__init__()
        self.cfg = cfg
        self.pos = nn.Parameter(torch.zeros(num_patches, dim))
        nn.init.trunc_normal_(self.pos, std=0.02)
        self.ca = CrossAttention(dim, cfg.heads, cfg.dropout, cfg.head_dim)

    def forward(self, fused: torch.Tensor, fg: torch.Tensor, is_fg: torch.Tensor) -> torch.Tensor:
        """fused (B, N, D), fg (B, k, D), is_fg (B, k) -> corrected tokens (B, N, D) (use at background only)."""
        has_fg = is_fg.any(dim=1)  # (B,)
        keys = is_fg | ~has_fg[:, None]  # rows without foreground attend to all (then zeroed) instead of NaN
        upd = self.ca.update(fused, fg, q_pos=self.pos, attn_mask=keys[:, None, None, :])  # (B, N, D)
        return fused + upd * has_fg[:, None, None]

"""Step 4 of DDP-WM: the Low-Rank Correction Module (Eq. 3).

    z'_{t+1,bg} = z'_{t,bg} + CA(Q = z'_{t,bg} + e_pos, K = V = z'_{t+1,fg})

Residual base (``residual``): ``"current"`` (default) adds the update to the current frame's own tokens z_t, the
queries staying the history-fused z'_t; ``"fused"`` is Eq. 3 to the letter. Why the default differs: the
fusion is trained in the localizer stage through the localizer's BCE only, so with a history of 2 or more frames z'_t drifts
away from z_t, and a background built on z'_t was measured worse than copying z_t (docs/reproduction.md, "LRM
residual base"). One cross-attention over the foreground cannot undo a per-token
drift; on the z_t base the LRM starts from the naive-sparse copy and only has to learn the context-driven update.
With history 1 the fusion is the identity and both bases are the same.

One cross-attention layer (4 heads, no dropout). Keys are the primary predictor's outputs at *changed* patches
only: its static padding slots are masked out. A sample without any changed patch gets no update. The queries
are computed for all N patches (one dense op, cheaper than a ragged gather); ``assemble`` keeps the result only
at background patches. The LayerNorms of the reference sit on the query and key inputs (pre-LN), so the
residual of Eq. 3 is exact.

Options for the official release's layout (``ddpwm.interop``; defaults are the above): ``norm="post"`` is its
post-norm layer ``LN(base + CA(...))``, and ``key_pos=True`` adds the position embedding of each foreground
token's patch to its key (the values stay the tokens), as its ``ape`` on both queries and keys.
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
    residual: str = "current"  # "current": z_t + CA(z'_t, fg); "fused": Eq. 3 literally, z'_t + CA(z'_t, fg)
    norm: str = "pre"  # "post": LN(base + CA(z'_t + e_pos, fg)), the official release's post-norm layer
    key_pos: bool = False  # True: keys = fg + e_pos of their patches (official release)

    def __post_init__(self):
        if self.residual not in ("current", "fused"):
            raise ValueError(f"lrm.residual must be 'current' or 'fused', got {self.residual!r}")
        if self.norm not in ("pre", "post"):
            raise ValueError(f"lrm.norm must be 'pre' or 'post', got {self.norm!r}")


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
        self.ca = CrossAttention(dim, cfg.heads, cfg.dropout, cfg.head_dim, norm=cfg.norm)

    def forward(
        self, fused: torch.Tensor, fg: torch.Tensor, is_fg: torch.Tensor, current: torch.Tensor | None = None,
        idx: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """fused (B, N, D) queries, fg (B, k, D), is_fg (B, k), current (B, N, D) the current frame's tokens (the
        residual base with ``residual="current"``), idx (B, k) the patches of fg (needed with ``key_pos``)
        -> corrected tokens (B, N, D) (use at background only)."""
        if self.cfg.residual == "current" and current is None:
            raise ValueError("LowRankCorrection(residual='current') needs the current frame's tokens")
        if self.cfg.key_pos and idx is None:
            raise ValueError("LowRankCorrection(key_pos=True) needs the patch indices idx of the foreground tokens")
        base = current if self.cfg.residual == "current" else fused  # (B, N, D)
        has_fg = is_fg.any(dim=1)  # (B,)
        keys = is_fg | ~has_fg[:, None]  # rows without foreground attend to all (then zeroed) instead of NaN
        k_pos = self.pos[idx] if self.cfg.key_pos else None  # (B, k, D)
        upd = self.ca.update(fused, fg, q_pos=self.pos, attn_mask=keys[:, None, None, :], k_pos=k_pos)  # (B, N, D)
        if self.cfg.norm == "post":  # a sample without foreground keeps its base
            return torch.where(has_fg[:, None, None], self.ca.residual(base, upd), base)
        return base + upd * has_fg[:, None, None]

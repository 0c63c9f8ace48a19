"""Step 1 of DDP-WM: the Historical Information Fusion module (Eq. 1).

    z'_t = z_t + CA(Q = z_t + e_q, K = V = Z_hist + e_spatial + e_temporal)

One cross-attention layer over full tokens. As in Eq. 1 and the reference, ``Z_hist`` holds the frames before the
current one, ``z_{t-h+1} .. z_{t-1}``; with a single frame (the first step of a rollout, or num_hist = 1 as in
Wall) there is no history and ``z'_t = z_t``. ``include_current=True`` puts the current frame into K/V too.
The temporal embedding is indexed from the end, so the current frame always has index num_hist - 1 whatever the
history length. The LayerNorms sit inside the attention branch (pre-LN), so the residual of Eq. 1 is exact.

Options for the official release's layout (``ddpwm.interop``; defaults are the above): ``norm="post"`` is its
post-norm layer, ``LN(z_t + CA(Q = z_t + e_q, K = Z_hist + e_spatial + e_temporal, V = Z_hist))`` (positions on
the keys only); ``temporal_index="start"`` indexes the temporal embedding from the oldest frame of the window
(frame j of a shorter window gets index j, as its ``hist_time_embeds[:h - 1]``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from ddpwm.models.blocks import CrossAttention


@dataclass
class FusionConfig:
    heads: int = 4
    dropout: float = 0.1
    include_current: bool = False
    head_dim: int | None = None  # None: token dim / heads (404 / 4 = 101, the reference); 64 suits fused kernels
    norm: str = "pre"  # "post": the official release's post-norm layer, positions on the keys only
    temporal_index: str = "end"  # "start": the official release's indexing from the oldest window frame

    def __post_init__(self):
        if self.norm not in ("pre", "post"):
            raise ValueError(f"fusion.norm must be 'pre' or 'post', got {self.norm!r}")
        if self.temporal_index not in ("end", "start"):
            raise ValueError(f"fusion.temporal_index must be 'end' or 'start', got {self.temporal_index!r}")


class HistoryFusion(nn.Module):
    def __init__(self, cfg: FusionConfig, dim: int, num_patches: int, num_hist: int):
        super().__init__()
        self.cfg, self.num_hist = cfg, num_hist
        self.query_pos = nn.Parameter(torch.zeros(num_patches, dim))  # e_q
        self.spatial_pos = nn.Parameter(torch.zeros(num_patches, dim))  # e_spatial
        self.temporal_pos = nn.Parameter(torch.zeros(num_hist, dim))  # e_temporal
        for p in (self.query_pos, self.spatial_pos, self.temporal_pos):
            nn.init.trunc_normal_(p, std=0.02)
        self.ca = CrossAttention(dim, cfg.heads, cfg.dropout, cfg.head_dim, norm=cfg.norm)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens (B, h, N, D) with 1 <= h <= num_hist, current frame last -> fused current frame (B, N, D)."""
        B, h, N, D = tokens.shape
        if not 1 <= h <= self.num_hist:
            raise ValueError(f"history length {h} outside 1..num_hist={self.num_hist}")
        current = tokens[:, -1]  # (B, N, D)
        hist = tokens if self.cfg.include_current else tokens[:, :-1]  # (B, h', N, D)
        hp = hist.shape[1]
        if hp == 0:
            return current
        # window frame j has temporal index num_hist - h + j ("end") or j ("start")
        start = 0 if self.cfg.temporal_index == "start" else self.num_hist - h
        temporal = self.temporal_pos[start : start + hp, None, :]  # (h', 1, D)
        if self.cfg.norm == "post":  # positions on the keys only
            pos = (self.spatial_pos + temporal).reshape(hp * N, D)
            return self.ca(current, hist.reshape(B, hp * N, D), q_pos=self.query_pos, k_pos=pos)
        kv = hist + self.spatial_pos + temporal  # (B, h', N, D)
        return self.ca(current, kv.reshape(B, hp * N, D), q_pos=self.query_pos)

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
        return self.forward_grouped(None, tokens, 1)

    def forward_grouped(self, shared: torch.Tensor | None, own: torch.Tensor, group: int) -> torch.Tensor:
        """``forward`` of the window [shared | own]: shared (G, P, N, D) leading history frames common to each group
        of ``group`` consecutive rows of own (G * group, Q, N, D), whose last frame is the current one. The keys and
        values of the shared frames are computed once per group (None: P = 0, the plain forward)."""
        P = 0 if shared is None else shared.shape[1]
        R, Q, N, D = own.shape
        h = P + Q
        if not 1 <= h <= self.num_hist:
            raise ValueError(f"history length {h} outside 1..num_hist={self.num_hist}")
        current = own[:, -1]  # (R, N, D)
        own_hist = own if self.cfg.include_current else own[:, :-1]  # (R, Q', N, D)
        hp = P + own_hist.shape[1]
        if hp == 0:
            return current
        # window frame j has temporal index num_hist - h + j ("end") or j ("start")
        start = 0 if self.cfg.temporal_index == "start" else self.num_hist - h
        pos = self.spatial_pos + self.temporal_pos[start : start + hp, None, :]  # (h', N, D)
        post = self.cfg.norm == "post"  # positions on the keys only

        def kv(frames: torch.Tensor, frame_pos: torch.Tensor):  # (B, f, N, D), (f, N, D) -> keys, values
            B, f = frames.shape[:2]
            if post:
                return self.ca.context_kv(frames.reshape(B, f * N, D), frame_pos.reshape(f * N, D))
            return self.ca.context_kv((frames + frame_pos).reshape(B, f * N, D))

        parts = []
        if P:
            ks, vs = kv(shared, pos[:P])
            parts.append((ks.repeat_interleave(group, dim=0), vs.repeat_interleave(group, dim=0)))
        if hp > P:
            parts.append(kv(own_hist, pos[P:]))
        k, v = parts[0] if len(parts) == 1 else (torch.cat([p[0] for p in parts], 2), torch.cat([p[1] for p in parts], 2))
        return self.ca.residual(current, self.ca.update_kv(current, k, v, q_pos=self.query_pos))

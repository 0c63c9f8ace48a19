"""Step 2 of DDP-WM: the Dynamic Localization Network and the mask rule (Eq. 2).

The visual part of each fused token is projected 384 -> 192 and its proprio and action dims (10 + 10) are
concatenated back, giving 212-d tokens, as in the reference; the ViT runs at width 212 with 3 heads of 64
(attention width 192) and MLP 768 (= 4 x 192), then a 3-layer MLP head gives 4 logits per patch, one per 2x2
sub-patch (layout: see ``ddpwm.models.labels``). Mask: m_i = 1 iff max_j sigmoid(logit_ij) > tau.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn

from ddpwm.models.blocks import Transformer


@dataclass
class LocalizerConfig:
    proj_dim: int = 192  # the visual projection (the paper's "embed dim 192")
    depth: int = 6
    heads: int = 3
    head_dim: int = 64
    mlp_ratio: float = 4.0  # MLP hidden = mlp_ratio * proj_dim
    dropout: float = 0.1
    tau: float = 0.5
    prior: float = 0.01  # initial change probability of the head (its bias), as RetinaNet's prior init
    head_hidden: int | None = None  # hidden width of the 3-layer head; None: proj_dim (the official: the ViT width)
    head_act: str = "gelu"  # "relu": the official release's head

    def __post_init__(self):
        if self.head_act not in ("gelu", "relu"):
            raise ValueError(f"localizer.head_act must be 'gelu' or 'relu', got {self.head_act!r}")


def mask_from_logits(logits: torch.Tensor, tau: float) -> torch.Tensor:
    """Eq. 2: logits (B, N, 4) -> changed-patch mask (B, N) bool, any sub-patch probability > tau."""
    return (torch.sigmoid(logits) > tau).any(dim=-1)


class DynamicLocalizer(nn.Module):
    def __init__(self, cfg: LocalizerConfig, visual_dim: int, extra_dim: int, num_patches: int):
        super().__init__()
        self.cfg, self.visual_dim = cfg, visual_dim
        width = cfg.proj_dim + extra_dim  # 192 + 10 + 10 = 212
        self.proj = nn.Linear(visual_dim, cfg.proj_dim)
        self.pos = nn.Parameter(torch.zeros(num_patches, width))
        nn.init.trunc_normal_(self.pos, std=0.02)
        mlp = int(cfg.mlp_ratio * cfg.proj_dim)
        self.vit = Transformer(width, cfg.depth, cfg.heads, cfg.head_dim, mlp, cfg.dropout)
        hid = cfg.proj_dim if cfg.head_hidden is None else cfg.head_hidden
        act = nn.GELU if cfg.head_act == "gelu" else nn.ReLU
        self.head = nn.Sequential(
            nn.Linear(width, hid), act(),
            nn.Linear(hid, hid), act(),
            nn.Linear(hid, 4),
        )

    def init_head_prior(self) -> None:
        """Start from sparse masks (p = prior): training begins near "nothing moves" instead of at p = 0.5,
        where nearly every patch of a random-init model is flagged and k jumps to N."""
        nn.init.constant_(self.head[-1].bias, -math.log((1 - self.cfg.prior) / self.cfg.prior))

    def forward(self, fused: torch.Tensor) -> torch.Tensor:
        """fused (B, N, Dv + extra) -> sub-patch change logits (B, N, 4)."""
        vis, extra = fused[..., : self.visual_dim], fused[..., self.visual_dim :]
        x = torch.cat([self.proj(vis), extra], dim=-1) + self.pos  # (B, N, 212)
        return self.head(self.vit(x))

    def mask(self, logits: torch.Tensor) -> torch.Tensor:
        return mask_from_logits(logits, self.cfg.tau)

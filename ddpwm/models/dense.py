"""The DINO-WM dense baseline: a ViT over all tokens of the history window with a frame-causal block mask.

Tokens of frames 0..T-1 (T <= num_hist) get a learned position embedding over (frame, patch); attention is full
within a frame and causal across frames; the output at frame t is the prediction of frame t + 1. Training uses
teacher forcing: the true frames 0..T-1 in, frames 1..T as targets, all in one pass.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from ddpwm.models.blocks import Transformer, init_weights
from ddpwm.models.world_model import WorldModel, WorldModelConfig


@dataclass
class DenseConfig(WorldModelConfig):
    depth: int = 6
    heads: int = 16
    head_dim: int = 64
    mlp_dim: int = 2048
    dropout: float = 0.1


def frame_causal_mask(num_frames: int, num_patches: int, device=None) -> torch.Tensor:
    """(T*N, T*N) bool, True where query frame >= key frame."""
    frame = torch.arange(num_frames, device=device).repeat_interleave(num_patches)  # (T*N,)
    return frame[:, None] >= frame[None, :]


class DenseWM(WorldModel):
    kind = "dense"

    def __init__(self, cfg: DenseConfig, encoder: nn.Module | None = None):
        super().__init__(cfg, encoder)
        D, N = cfg.token_dim, cfg.num_patches
        self.pos = nn.Parameter(torch.zeros(cfg.num_hist * N, D))  # (frames x patches, D)
        self.vit = Transformer(D, cfg.depth, cfg.heads, cfg.head_dim, cfg.mlp_dim, cfg.dropout)
        nn.init.trunc_normal_(self.pos, std=0.02)
        for m in (self.proprio_encoder, self.action_encoder, self.vit):
            init_weights(m)
        self._masks: dict = {}

    def _mask(self, T: int, device) -> torch.Tensor:
        key = (T, str(device))
        if key not in self._masks:
            self._masks[key] = frame_causal_mask(T, self.cfg.num_patches, device)
        return self._masks[key]

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens (B, T, N, D), T <= num_hist -> predictions (B, T, N, D); output t predicts frame t + 1."""
        B, T, N, D = tokens.shape
        if not 1 <= T <= self.num_hist:
            raise ValueError(f"dense predictor takes 1..num_hist={self.num_hist} frames, got {T}")
        x = tokens.reshape(B, T * N, D) + self.pos[: T * N]
        mask = None if T == 1 else self._mask(T, tokens.device)  # one frame: full attention, fused kernels
        return self.vit(x, mask).view(B, T, N, D)

    def predict_next(self, tokens: torch.Tensor) -> dict:
        nxt = self(tokens)[:, -1]
        return {**self.split(nxt), "tokens": nxt} if self.cfg.token_feedback else self.split(nxt)

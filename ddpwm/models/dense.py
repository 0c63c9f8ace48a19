"""The DINO-WM dense baseline: a ViT over all tokens of the history window with frame-causal attention.

Tokens of frames 0..T-1 (T <= num_hist) get a learned position embedding over (frame, patch); attention is full
within a frame and causal across frames; the output at frame t is the prediction of frame t + 1. Training uses
teacher forcing: the true frames 0..T-1 in, frames 1..T as targets, all in one pass.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from ddpwm.models.blocks import FrameCausalTransformer, init_weights
from ddpwm.models.world_model import WorldModel, WorldModelConfig


@dataclass
class DenseConfig(WorldModelConfig):
    depth: int = 6
    heads: int = 16
    head_dim: int = 64
    mlp_dim: int = 2048
    dropout: float = 0.1


def frame_causal_mask(num_frames: int, num_patches: int, device=None) -> torch.Tensor:
    """(T*N, T*N) bool, True where query frame >= key frame (the attention's pattern; the model itself computes it
    frame by frame, ``SelfAttention.attend_frames``, and the interop with DINO-WM's masked ViT uses this)."""
    frame = torch.arange(num_frames, device=device).repeat_interleave(num_patches)  # (T*N,)
    return frame[:, None] >= frame[None, :]


def relay_positions(pos: torch.Tensor, old_hist: int, new_hist: int) -> torch.Tensor:
    """The (frame, patch) position embedding (old_hist * N, D) of a dense model laid out for ``new_hist`` frames:
    (new_hist * N, D), the last frames aligned (the current frame keeps its embedding, the one before it the one
    before, ...); new frames earlier than the old model's first take that first frame's embedding. How a model
    trained at one history length starts one at another (``warm_start``)."""
    if pos.shape[0] % old_hist:
        raise ValueError(f"relay_positions: {pos.shape[0]} position rows are not {old_hist} frames of patches")
    frames = pos.view(old_hist, pos.shape[0] // old_hist, pos.shape[1])  # (H_old, N, D)
    src = (torch.arange(new_hist) - (new_hist - old_hist)).clamp(min=0)  # new frame f <- old frame f - shift
    return frames[src].reshape(new_hist * frames.shape[1], pos.shape[1])  # (H_new * N, D)


class DenseWM(WorldModel):
    kind = "dense"

    def __init__(self, cfg: DenseConfig, encoder: nn.Module | None = None):
        super().__init__(cfg, encoder)
        D, N = cfg.token_dim, cfg.num_patches
        self.pos = nn.Parameter(torch.zeros(cfg.num_hist * N, D))  # (frames x patches, D)
        self.vit = FrameCausalTransformer(D, cfg.depth, cfg.heads, cfg.head_dim, cfg.mlp_dim, cfg.dropout)
        nn.init.trunc_normal_(self.pos, std=0.02)
        for m in (self.proprio_encoder, self.action_encoder, self.vit):
            init_weights(m)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens (B, T, N, D), T <= num_hist -> predictions (B, T, N, D); output t predicts frame t + 1."""
        B, T, N, D = tokens.shape
        if not 1 <= T <= self.num_hist:
            raise ValueError(f"dense predictor takes 1..num_hist={self.num_hist} frames, got {T}")
        x = tokens.reshape(B, T * N, D) + self.pos[: T * N]
        return self.vit(x, N).view(B, T, N, D)

    def predict_next(self, tokens: torch.Tensor) -> dict:
        B, T, N, D = tokens.shape
        if not 1 <= T <= self.num_hist:
            raise ValueError(f"dense predictor takes 1..num_hist={self.num_hist} frames, got {T}")
        return self._next(self._last_frame(None, tokens.reshape(B, T * N, D) + self.pos[: T * N], 1, T))

    def predict_next_grouped(self, shared: torch.Tensor | None, own: torch.Tensor, group: int) -> dict:
        """The frame-causal mask makes the shared leading frames' activations independent of the later ones: they
        run once per group (G rows instead of G * group), and every row's own frames attend to their keys and
        values at each layer."""
        if shared is None:
            return self.predict_next(own)
        (G, P, N, D), (R, Q) = shared.shape, own.shape[:2]
        T = P + Q
        if T > self.num_hist:
            raise ValueError(f"dense predictor takes 1..num_hist={self.num_hist} frames, got {T}")
        xs = shared.reshape(G, P * N, D) + self.pos[: P * N]
        return self._next(self._last_frame(xs, own.reshape(R, Q * N, D) + self.pos[P * N : T * N], group, T))

    def _next(self, nxt: torch.Tensor) -> dict:
        return {**self.split(nxt), "tokens": nxt} if self.cfg.token_feedback else self.split(nxt)

    def _last_frame(self, xs: torch.Tensor | None, xo: torch.Tensor, group: int, T: int) -> torch.Tensor:
        """The ViT's output at the window's last frame (R, N, D), inference only.

        xs (G, Ls, D): tokens (+ positions) of the leading frames common to each group of ``group`` rows of
        xo (R, Lo, D), the rows' own frames (None: none shared). The result equals ``self(tokens)[:, -1]`` on the
        full window: the same ops on the same rows, with two savings. The shared rows run once per group: under
        the frame-causal attention they see only each other. In the last block only the last frame's queries,
        MLP and final norm are computed: the other outputs of the last block are never used.
        """
        N = self.cfg.num_patches
        P = 0 if xs is None else xs.shape[1] // N  # shared frames
        blocks = self.vit.blocks
        for i, blk in enumerate(blocks):
            last = i == len(blocks) - 1
            qo, ko, vo = blk.attn.project(blk.ln1(xo))  # (R, h, Lo, hd)
            if xs is not None:
                qs, ks, vs = blk.attn.project(blk.ln1(xs))  # (G, h, Ls, hd)
                k = torch.cat([ks.repeat_interleave(group, dim=0), ko], dim=2)  # (R, h, T*N, hd)
                v = torch.cat([vs.repeat_interleave(group, dim=0), vo], dim=2)
                if not last:
                    xs = xs + blk.attn.attend_frames(qs, ks, vs, N)
                    xs = xs + blk.mlp(blk.ln2(xs))
            else:
                k, v = ko, vo
            first = P
            if last:  # only the last frame's outputs are needed
                qo, xo, first = qo[:, :, -N:], xo[:, -N:], T - 1
            xo = xo + blk.attn.attend_frames(qo, k, v, N, first)
            xo = xo + blk.mlp(blk.ln2(xo))
        return self.vit.ln_f(xo)

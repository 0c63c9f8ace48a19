"""Transformer building blocks shared by every predictor: pre-LN self/cross attention and MLP.

Attention is computed with ``F.scaled_dot_product_attention`` so the fused kernels are used wherever the
device has them. The inner attention width (``heads * head_dim``) may differ from the token width, as in the
ViT of DINO-WM (404-d tokens, 16 heads of 64) and the localizer of DDP-WM (212-d tokens, 3 heads of 64).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


class MLP(nn.Module):
    """Linear -> GELU -> dropout -> Linear -> dropout."""

    def __init__(self, dim: int, hidden: int, dropout: float = 0.0):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)
        self.drop = nn.Dropout(dropout)
        self.fc1_has_gelu = False  # True once fc1 applies the GELU itself (ddpwm.models.precision.pack_linears)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.fc1(x)
        return self.drop(self.fc2(self.drop(h if self.fc1_has_gelu else F.gelu(h))))


def attention(q, k, v, attn_mask=None, dropout_p: float = 0.0, pad_to: int = 1) -> torch.Tensor:
    """SDPA on (B, h, L, hd) tensors; with ``pad_to`` > 1 the head dim is zero-padded to a multiple of it.

    Zero dims add nothing to q.k and give zero outputs that are cut off, and the softmax scale stays
    1 / sqrt(hd), so the result is unchanged; CUDA's fused kernels need hd % 8 == 0 (the reference's
    cross-attention has 4 heads of 101 over 404-d tokens, which would fall back to the unfused math kernel).
    """
    hd = q.shape[-1]
    pad = (-hd) % pad_to
    if pad:
        q, k, v = (F.pad(t, (0, pad)) for t in (q, k, v))
    y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=dropout_p, scale=hd**-0.5)
    return y[..., :hd] if pad else y


def _head_dim(dim: int, heads: int, head_dim: int | None) -> int:
    if head_dim is None:
        if dim % heads:
            raise ValueError(f"attention dim {dim} is not divisible by heads {heads}; give head_dim")
        return dim // heads
    return head_dim


class SelfAttention(nn.Module):
    """Multi-head self-attention with one fused qkv projection.

    ``attn_mask``: bool, True = may attend; broadcastable to (B, heads, L, L).
    """

    def __init__(self, dim: int, heads: int, head_dim: int | None = None, dropout: float = 0.0):
        super().__init__()
        self.heads, self.head_dim = heads, _head_dim(dim, heads, head_dim)
        inner = heads * self.head_dim
        self.qkv = nn.Linear(dim, 3 * inner)
        self.proj = nn.Linear(inner, dim)
        self.dropout = dropout
        self.proj_drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        return self.attend(*self.project(x), attn_mask)

    def project(self, x: torch.Tensor):
        """x (B, L, dim) -> q, k, v (B, h, L, hd), views of one fused projection."""
        B, L, _ = x.shape
        return self.qkv(x).view(B, L, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)

    def attend(self, q, k, v, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        """Queries (B, h, Lq, hd) over keys / values (B, h, Lk, hd) -> the projected output (B, Lq, dim)."""
        B, _, Lq, _ = q.shape
        y = attention(q, k, v, attn_mask, self.dropout if self.training else 0.0,
                      pad_to=8 if q.is_cuda else 1)  # (B, h, Lq, hd)
        return self.proj_drop(self.proj(y.transpose(1, 2).reshape(B, Lq, self.heads * self.head_dim)))

    def attend_frames(self, q, k, v, frame_len: int, first: int = 0) -> torch.Tensor:
        """Frame-causal attention without a mask: the queries (B, h, Lq, hd) of frames ``first``, ``first + 1``, ...
        (``frame_len`` tokens each) attend to the keys / values (B, h, Lk, hd) of frames 0 .. their own -> the
        projected output (B, Lq, dim). It equals ``attend`` with the frame-causal mask (a masked key's weight is
        exactly zero), but the keys a frame may not see are never scored: at 3 frames, 2/3 of the masked work."""
        B, _, Lq, _ = q.shape
        if Lq % frame_len:
            raise ValueError(f"{Lq} queries are not whole frames of {frame_len}")
        drop, pad = self.dropout if self.training else 0.0, 8 if q.is_cuda else 1
        y = q.new_empty(B, Lq, self.heads, self.head_dim)  # (B, Lq, h, hd): each frame's output written once
        for i, s in enumerate(range(0, Lq, frame_len)):
            n = (first + i + 1) * frame_len  # keys of frames 0 .. first + i
            y[:, s : s + frame_len] = attention(q[:, :, s : s + frame_len], k[:, :, :n], v[:, :, :n], None, drop,
                                                pad_to=pad).transpose(1, 2)
        return self.proj_drop(self.proj(y.view(B, Lq, self.heads * self.head_dim)))


class Attention(nn.Module):
    """Multi-head attention of queries ``x`` (B, Lq, dim) over keys/values ``context`` (B, Lk, dim).

    ``attn_mask``: bool, True = may attend; broadcastable to (B, heads, Lq, Lk).
    """

    def __init__(self, dim: int, heads: int, head_dim: int | None = None, dropout: float = 0.0):
        super().__init__()
        self.heads, self.head_dim = heads, _head_dim(dim, heads, head_dim)
        inner = heads * self.head_dim
        self.q = nn.Linear(dim, inner)
        self.kv = nn.Linear(dim, 2 * inner)
        self.proj = nn.Linear(inner, dim)
        self.dropout = dropout
        self.proj_drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, context: torch.Tensor, attn_mask: torch.Tensor | None = None,
                key_pos: torch.Tensor | None = None) -> torch.Tensor:
        """``key_pos`` (broadcastable to context): added to the keys' input only, the values stay ``context``
        (as ``nn.MultiheadAttention(query, key=memory + pos, value=memory)`` of the reference releases)."""
        return self.attend(x, *self.keys_values(context, key_pos), attn_mask)

    def keys_values(self, context: torch.Tensor, key_pos: torch.Tensor | None = None):
        """context (B, Lk, dim) -> keys, values (B, h, Lk, hd). Keys and values of a context shared by several
        query sets (a CEM decision's observed frames) are computed once with this and given to ``attend``."""
        B, Lk, _ = context.shape
        if key_pos is None:
            k, v = self.kv(context).view(B, Lk, 2, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
            return k, v
        wk, wv = self.kv.weight.chunk(2)
        bk, bv = self.kv.bias.chunk(2)
        k = F.linear(context + key_pos, wk, bk).view(B, Lk, self.heads, self.head_dim).transpose(1, 2)
        v = F.linear(context, wv, bv).view(B, Lk, self.heads, self.head_dim).transpose(1, 2)
        return k, v

    def attend(self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
               attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        """Queries from x (B, Lq, dim) over given keys / values (B, h, Lk, hd) -> (B, Lq, dim)."""
        B, Lq, _ = x.shape
        q = self.q(x).view(B, Lq, self.heads, self.head_dim).transpose(1, 2)  # (B, h, Lq, hd)
        y = attention(q, k, v, attn_mask, self.dropout if self.training else 0.0,
                      pad_to=8 if x.is_cuda else 1)  # (B, h, Lq, hd)
        return self.proj_drop(self.proj(y.transpose(1, 2).reshape(B, Lq, self.heads * self.head_dim)))


class Block(nn.Module):
    """Pre-LN transformer block: x + SA(LN x), then x + MLP(LN x)."""

    def __init__(self, dim: int, heads: int, head_dim: int, mlp_dim: int, dropout: float = 0.0):
        super().__init__()
        self.ln1 = nn.LayerNorm(dim)
        self.attn = SelfAttention(dim, heads, head_dim, dropout)
        self.ln2 = nn.LayerNorm(dim)
        self.mlp = MLP(dim, mlp_dim, dropout)

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.ln1(x), attn_mask=attn_mask)
        return x + self.mlp(self.ln2(x))


class Transformer(nn.Module):
    """A stack of pre-LN blocks with a final LayerNorm (the ViT body used by every predictor)."""

    def __init__(self, dim: int, depth: int, heads: int, head_dim: int, mlp_dim: int, dropout: float = 0.0):
        super().__init__()
        self.blocks = nn.ModuleList(Block(dim, heads, head_dim, mlp_dim, dropout) for _ in range(depth))
        self.ln_f = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        for block in self.blocks:
            x = block(x, attn_mask)
        return self.ln_f(x)


class FrameCausalTransformer(Transformer):
    """The ViT body over a window of frames with frame-causal attention (full within a frame, causal across
    frames), computed frame by frame (``SelfAttention.attend_frames``); the parameters are ``Transformer``'s."""

    def forward(self, x: torch.Tensor, frame_len: int) -> torch.Tensor:
        """x (B, T * frame_len, dim) -> (B, T * frame_len, dim)."""
        for blk in self.blocks:
            x = x + blk.attn.attend_frames(*blk.attn.project(blk.ln1(x)), frame_len)
            x = x + blk.mlp(blk.ln2(x))
        return self.ln_f(x)


class CrossAttention(nn.Module):
    """One cross-attention update of ``x`` by ``context``.

    ``norm="pre"`` (default): ``x + CA(Q = LN(x + q_pos), K = V = LN(context))``. Used by HistoryFusion (Eq. 1)
    and the LRM (Eq. 3). The residual is taken on ``x`` itself (not on the position-augmented query), so a zero
    attention output leaves the tokens exactly unchanged.
    ``norm="post"`` (the official DDP-WM release, DETR's post-norm decoder layer without self-attention):
    ``LN(x + CA(Q = x + q_pos, K = context + k_pos, V = context))``; its one LayerNorm is ``ln_out``.
    ``k_pos`` is added to the keys only (in pre mode after ``ln_kv``).
    """

    def __init__(self, dim: int, heads: int, dropout: float = 0.0, head_dim: int | None = None, norm: str = "pre"):
        super().__init__()
        if norm not in ("pre", "post"):
            raise ValueError(f"cross-attention norm must be 'pre' or 'post', got {norm!r}")
        self.norm = norm
        if norm == "pre":
            self.ln_q = nn.LayerNorm(dim)
            self.ln_kv = nn.LayerNorm(dim)
        else:
            self.ln_out = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, head_dim, dropout)  # head_dim None: dim // heads (404 / 4 = 101)

    def forward(
        self,
        x: torch.Tensor,
        context: torch.Tensor,
        q_pos: torch.Tensor | None = None,
        attn_mask: torch.Tensor | None = None,
        k_pos: torch.Tensor | None = None,
    ) -> torch.Tensor:
        return self.residual(x, self.update(x, context, q_pos, attn_mask, k_pos))

    def update(
        self,
        x: torch.Tensor,
        context: torch.Tensor,
        q_pos: torch.Tensor | None = None,
        attn_mask: torch.Tensor | None = None,
        k_pos: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The attention branch alone, same shape as x: CA(LN(x + q_pos), LN(context)) (pre) or
        CA(x + q_pos, context) (post)."""
        return self.update_kv(x, *self.context_kv(context, k_pos), q_pos, attn_mask)

    def context_kv(self, context: torch.Tensor, k_pos: torch.Tensor | None = None):
        """The keys and values (B, h, Lk, hd) of ``context``: what ``update`` computes from it, for reuse."""
        return self.attn.keys_values(self.ln_kv(context) if self.norm == "pre" else context, k_pos)

    def update_kv(self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor, q_pos: torch.Tensor | None = None,
                  attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        """``update`` with the context's keys and values given (``context_kv``)."""
        q = x if q_pos is None else x + q_pos
        return self.attn.attend(self.ln_q(q) if self.norm == "pre" else q, k, v, attn_mask)

    def residual(self, base: torch.Tensor, update: torch.Tensor) -> torch.Tensor:
        """base + update (pre), LN(base + update) (post)."""
        return base + update if self.norm == "pre" else self.ln_out(base + update)


def init_weights(module: nn.Module, std: float = 0.02) -> None:
    """Truncated-normal init of Linear weights (zero bias) and unit LayerNorms, as ViTs are initialised."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=std)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)

"""DDP-WM: history fusion -> dynamic localization -> sparse primary prediction -> low-rank background correction.

``DDPWMConfig(use_lrm=False)`` is the naive-sparse baseline: the same model without the LRM, the background
copied from the current frame. One method per step of the paper; the three training stages call them:

    tokens = wm.embed(z_visual, proprio, action)            # (B, h, N, 404)
    fused = wm.fuse(tokens)                                  # (B, N, 404)         step 1, stage localizer
    logits = wm.localize(fused)                              # (B, N, 4)           step 2, stage localizer
    mask = wm.mask(logits)                                   # (B, N) bool
    fg, idx, is_fg = wm.predict_foreground(fused, mask, g)   # (B, k, 404), (B, k), (B, k)   step 3, stage primary
    nxt = wm.complete_frame(tokens, fused, fg, idx, is_fg)   # (B, N, 404)         step 4, stage lrm (or the copy)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn as nn

from ddpwm.models.blocks import init_weights
from ddpwm.models.history_fusion import FusionConfig, HistoryFusion
from ddpwm.models.localizer import DynamicLocalizer, LocalizerConfig
from ddpwm.models.lrm import LowRankCorrection, LRMConfig, assemble
from ddpwm.models.primary import PrimaryConfig, PrimaryPredictor, select_sparse
from ddpwm.models.world_model import WorldModel, WorldModelConfig, nested

#: the three training stages of DDP-WM in order, and the sub-modules each one trains (frozen in the later ones)
STAGE_MODULES = {
    "localizer": ("proprio_encoder", "action_encoder", "fusion", "localizer"),
    "primary": ("primary",),
    "lrm": ("lrm",),
}


def stage_prefixes(*stages: str) -> tuple[str, ...]:
    """State-dict prefixes of the parameters the given stages train, e.g. ``stage_prefixes("primary")`` ->
    ``("primary.",)``."""
    return tuple(f"{name}." for stage in stages for name in STAGE_MODULES[stage])


@dataclass
class DDPWMConfig(WorldModelConfig):
    use_lrm: bool = True  # False: naive sparse (background copied)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    localizer: LocalizerConfig = field(default_factory=LocalizerConfig)
    primary: PrimaryConfig = field(default_factory=PrimaryConfig)
    lrm: LRMConfig = field(default_factory=LRMConfig)

    def __post_init__(self):
        self.fusion = nested(FusionConfig, self.fusion)
        self.localizer = nested(LocalizerConfig, self.localizer)
        self.primary = nested(PrimaryConfig, self.primary)
        self.lrm = nested(LRMConfig, self.lrm)


class DDPWM(WorldModel):
    """DDP-WM (``kind == "ddpwm"``) or, with ``use_lrm=False``, the naive sparse model (``"naive_sparse"``)."""

    STAGES = tuple(STAGE_MODULES)

    def __init__(self, cfg: DDPWMConfig, encoder: nn.Module | None = None):
        super().__init__(cfg, encoder)
        self.kind = "ddpwm" if cfg.use_lrm else "naive_sparse"
        D, N = cfg.token_dim, cfg.num_patches
        self.fusion = HistoryFusion(cfg.fusion, D, N, cfg.num_hist)
        self.localizer = DynamicLocalizer(cfg.localizer, cfg.visual_dim, cfg.proprio_emb_dim + cfg.action_emb_dim, N)
        self.primary = PrimaryPredictor(cfg.primary, D, N)
        self.lrm = LowRankCorrection(cfg.lrm, D, N) if cfg.use_lrm else None
        for m in (self.proprio_encoder, self.action_encoder, self.fusion, self.localizer, self.primary, self.lrm):
            if m is not None:
                init_weights(m)
        self.localizer.init_head_prior()

    def stage_modules(self, stage: str) -> list[nn.Module]:
        """Modules trained in a stage (``STAGE_MODULES``): localizer = embeddings + fusion + localizer; primary; lrm."""
        if stage not in STAGE_MODULES:
            raise ValueError(f"stage must be one of {self.STAGES}, got {stage!r}")
        if stage == "lrm" and self.lrm is None:
            raise ValueError("stage 'lrm' needs use_lrm=True (this is the naive sparse model)")
        return [getattr(self, name) for name in STAGE_MODULES[stage]]

    # ---- the paper's steps -------------------------------------------------------------------------------
    def fuse(self, tokens: torch.Tensor) -> torch.Tensor:
        """Eq. 1: tokens (B, h, N, D), current frame last -> fused current frame (B, N, D)."""
        return self.fusion(tokens)

    def localize(self, fused: torch.Tensor) -> torch.Tensor:
        """fused (B, N, D) -> sub-patch change logits (B, N, 4)."""
        return self.localizer(fused)

    def mask(self, logits: torch.Tensor) -> torch.Tensor:
        """Eq. 2: logits (B, N, 4) -> changed patches (B, N) bool."""
        return self.localizer.mask(logits)

    def select(self, mask: torch.Tensor, generator: torch.Generator | None = None):
        """Adaptive sparse selection: mask (B, N) -> idx (B, k), is_fg (B, k); k = ``sparse_size`` of the mask.
        With ``primary.pad_as_foreground`` every selected slot counts as foreground (official release)."""
        idx, is_fg = select_sparse(mask, self.cfg.primary.k_min, generator)
        if self.cfg.primary.pad_as_foreground:
            is_fg = torch.ones_like(is_fg)
        return idx, is_fg

    def predict_foreground(self, fused: torch.Tensor, mask: torch.Tensor, generator: torch.Generator | None = None):
        """fused (B, N, D), mask (B, N) -> fg (B, k, D) next-frame tokens at idx (B, k), is_fg (B, k).

        Only the slots with is_fg are foreground predictions; the others are static padding.
        """
        idx, is_fg = self.select(mask, generator)
        return self.primary(fused, idx, is_fg), idx, is_fg

    def correct_background(
        self, fused: torch.Tensor, fg: torch.Tensor, idx: torch.Tensor, is_fg: torch.Tensor, current: torch.Tensor
    ) -> torch.Tensor:
        """Eq. 3 + assembly: the next frame (B, N, D), foreground from fg, background corrected by the LRM
        (queries from ``fused``; residual base ``current`` (B, N, D), the current frame, or ``fused``: lrm.residual)."""
        return assemble(self.lrm(fused, fg, is_fg, current, idx), fg, idx, is_fg)

    def complete_frame(self, tokens, fused, fg, idx, is_fg) -> torch.Tensor:
        """Next frame (B, N, D): LRM-corrected background, or (naive sparse) the current frame's tokens copied."""
        if self.lrm is None:
            return assemble(tokens[:, -1], fg, idx, is_fg)
        return self.correct_background(fused, fg, idx, is_fg, tokens[:, -1])

    def foreground_proprio(self, fg: torch.Tensor, is_fg: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
        """Next proprio embedding (B, Dp): mean of the primary's proprio outputs over the changed slots; a sample
        with no changed patch keeps its current proprio (nothing moves), like the copied background."""
        dv, dp = self.visual_dim, self.cfg.proprio_emb_dim
        w = is_fg.to(fg.dtype).unsqueeze(-1)  # (B, k, 1)
        n = w.sum(1)  # (B, 1)
        mean = (fg[..., dv : dv + dp] * w).sum(1) / n.clamp(min=1)
        return torch.where(n > 0, mean, current[:, 0, dv : dv + dp])

    def step(self, tokens: torch.Tensor, generator: torch.Generator | None = None,
             fused: torch.Tensor | None = None) -> dict:
        """One full model step with every intermediate: tokens (B, h, N, D) -> dict of
        fused (B, N, D), logits (B, N, 4), mask (B, N), fg (B, k, D), idx (B, k), is_fg (B, k), next (B, N, D).
        ``fused``: the fused current frame when already computed (``predict_next_grouped``)."""
        if fused is None:
            fused = self.fuse(tokens)
        logits = self.localize(fused)
        mask = self.mask(logits)
        fg, idx, is_fg = self.predict_foreground(fused, mask, generator)
        nxt = self.complete_frame(tokens, fused, fg, idx, is_fg)
        return dict(fused=fused, logits=logits, mask=mask, fg=fg, idx=idx, is_fg=is_fg, next=nxt)

    def predict_next(self, tokens: torch.Tensor, fused: torch.Tensor | None = None) -> dict:
        out = self.step(tokens, fused=fused)
        if self.cfg.token_feedback:  # the frame fed back whole, proprio read from patch 0
            return {**self.split(out["next"]), "tokens": out["next"]}
        proprio = self.foreground_proprio(out["fg"], out["is_fg"], tokens[:, -1])
        return {"visual": out["next"][..., : self.visual_dim], "proprio": proprio}

    def predict_next_grouped(self, shared: torch.Tensor | None, own: torch.Tensor, group: int) -> dict:
        """The history fusion's keys and values of the shared frames are computed once per group; everything after
        the fusion depends on the row's own current frame. ``tokens[:, -1]``, the current frame, is all the later
        steps read of the window, so ``own`` stands in for it."""
        return self.predict_next(own, fused=self.fusion.forward_grouped(shared, own, group))

"""The three training stages of DDP-WM (paper Appendix G), one LightningModule each.

1. ``LocalizerModule``: HistoryFusion + DynamicLocalizer (+ the action/proprio embeddings), trained jointly with
   BCE-with-logits (``pos_weight`` 10) on the (B, N, 4) sub-patch change labels.
2. ``PrimaryModule``: loads and freezes stage 1; trains the PrimaryPredictor with MSE on the foreground tokens
   (visual + proprio dims) selected by the frozen localizer.
3. ``LRMModule``: loads and freezes stages 1-2; trains the LowRankCorrection with MSE on the background tokens.

As the reference, every stage trains over every history length h = 1..num_hist of a window (``history=all``):
frames 0..h-1 (with their actions) predict frame h. The h sub-batches are concatenated into one batch, which
gives the gradient of the summed losses in one pass (the reference accumulates them one by one).
``history=last`` uses h = num_hist only.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
import torch.nn as nn
import torch.nn.functional as F

from ddpwm.models.ddpwm import DDPWM, DDPWMConfig, stage_prefixes
from ddpwm.models.embeddings import tile_tokens
from ddpwm.models.labels import subpatch_change_labels
from ddpwm.models.lrm import assemble
from ddpwm.models.primary import gather_tokens, sparse_size
from ddpwm.training.base import StageModule
from ddpwm.training.metrics import mask_metrics, masked_mse

HISTORY_MODES = ("all", "last")


class DDPWMStageModule(StageModule):
    """Shared by the three DDP-WM stages: the model, the history windows, labels and mask metrics.

    Args (beyond ``StageModule``'s):
        history: "all" (every history length 1..num_hist, as the reference) or "last" (num_hist only).
        labels: ``{"mode": "pixel" | "feature", "threshold": float | None, "granularity": "subpatch" | "patch"}``
            for ``subpatch_change_labels`` ("patch": the patch-level localizer of Table 7).
    """

    #: model parameters (prefixes) and model-config keys loaded from the previous stage
    loaded_prefixes: ClassVar[tuple[str, ...]] = ()
    loaded_model_keys: ClassVar[tuple[str, ...]] = ()

    def __init__(self, model: dict, encoder: dict, settings: dict, optimizer: dict, scheduler: dict | None = None,
                 init_from: str | None = None, experiment_dir: str | None = None, history: str = "all",
                 labels: dict | None = None, **stage_args: Any):
        if history not in HISTORY_MODES:
            raise ValueError(f"module.history must be one of {HISTORY_MODES}, got {history!r}")
        labels = dict({"mode": "pixel", "threshold": None, "granularity": "subpatch"}, **(labels or {}))
        super().__init__(model, encoder, settings, optimizer, scheduler, init_from, experiment_dir,
                         history=history, labels=labels, **stage_args)
        cfg = self.model_config("ddpwm", "DDP-WM")
        self.model = DDPWM(DDPWMConfig(**{**cfg, **self.model_sizes()}))
        self.hparams["model"] = {"kind": "ddpwm", **self.model.cfg.to_dict()}
        if self.loaded_prefixes:
            self.load_previous(self.loaded_prefixes, self.loaded_model_keys)
        self.freeze_all_but_trainable()
        self.train_mask_metrics = mask_metrics("train/")
        self.val_mask_metrics = mask_metrics("val/")

    # ---- windows -------------------------------------------------------------------------------------------
    def history_lengths(self) -> list[int]:
        H = self.settings["num_hist"]
        return list(range(1, H + 1)) if self.hparams.history == "all" else [H]

    def windows(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The sub-batches of every history length, concatenated (M = len(history_lengths) * B).

        Returns fused (M, N, D) current frames after Eq. 1, current (M, N, D) their tokens before fusion,
        target (M, N, Dv + Dp) the next frames' visual + proprio-embedding dims, labels (M, N, 4) or None.
        """
        visual, proprio, action = self.inputs(batch)
        H = self.settings["num_hist"]
        if visual.shape[1] < H + 1:
            raise ValueError(f"stage {self.stage!r} needs windows of num_hist + 1 = {H + 1} frames, "
                             f"got {visual.shape[1]} (data.num_pred must be >= 1)")
        tokens = self.model.embed(visual[:, :H], proprio[:, :H], action[:, :H])  # (B, H, N, D)
        with torch.no_grad():  # targets: the next frames' tokens without the action dims
            target = tile_tokens(visual[:, 1 : H + 1], self.model.proprio_encoder(proprio[:, 1 : H + 1]))
        hs = self.history_lengths()
        fused = torch.cat([self.model.fuse(tokens[:, :h]) for h in hs])  # (M, N, D)
        return {
            "fused": fused,
            "current": torch.cat([tokens[:, h - 1] for h in hs]),  # (M, N, D)
            "target": torch.cat([target[:, h - 1] for h in hs]),  # (M, N, Dv + Dp)
            "labels": self.change_labels(batch, visual, hs),
        }

    def change_labels(self, batch, visual: torch.Tensor, hs: list[int]) -> torch.Tensor | None:
        """Ground-truth sub-patch labels (M, N, 4) of frame h-1 -> h for each h (None without images in
        pixel mode, where only the localizer stage needs them and fails with a message)."""
        mode, thr = self.hparams.labels["mode"], self.hparams.labels["threshold"]
        grid = self.model.cfg.grid
        if mode == "pixel":
            if "visual" not in batch:
                if self.stage == "localizer":
                    raise KeyError("labels.mode=pixel needs batch['visual']: with the feature cache set "
                                   "data.return_visual=true, or use module.labels.mode=feature")
                return None
            images = batch["visual"]
            prev = torch.cat([images[:, h - 1] for h in hs])
            nxt = torch.cat([images[:, h] for h in hs])
            return subpatch_change_labels(prev, nxt, grid, "pixel", thr, image_size=self.settings["image_size"],
                                          granularity=self.hparams.labels.get("granularity", "subpatch"))
        prev = torch.cat([visual[:, h - 1] for h in hs])
        nxt = torch.cat([visual[:, h] for h in hs])
        return subpatch_change_labels(prev, nxt, grid, "feature", thr)

    def log_mask(self, split: str, mask: torch.Tensor, labels: torch.Tensor | None, batch_size: int) -> None:
        """Mask IoU / precision / recall / F1 (epoch-accumulated) and the changed-token counts."""
        counts = mask.sum(1)  # (M,) flagged patches per sample
        k = sparse_size(counts, self.model.cfg.primary.k_min, mask.shape[1])
        values = {"changed": counts.float().mean(), "k": torch.tensor(float(k))}
        if labels is not None:
            truth = labels.amax(-1) > 0  # (M, N) a patch is changed if any sub-patch is
            values["label_changed"] = truth.sum(1).float().mean()
            metrics = getattr(self, f"{split}_mask_metrics")
            metrics.update(mask.flatten().long(), truth.flatten().long())
            self.log_dict(metrics, on_step=False, on_epoch=True, batch_size=batch_size)
        self.log_metrics(split, values, batch_size)

    def foreground(self, fused: torch.Tensor):
        """The frozen localizer's mask and the adaptive-size selection: mask (M, N), idx / is_fg (M, k)."""
        logits = self.model.localize(fused)
        mask = self.model.mask(logits)
        return mask, *self.model.select(mask)


class LocalizerModule(DDPWMStageModule):
    """Stage 1: fusion + localizer + action/proprio embeddings, BCE-with-logits with ``pos_weight``."""

    stage = "localizer"

    def __init__(self, *args, pos_weight: float = 10.0, **kwargs):
        super().__init__(*args, pos_weight=pos_weight, **kwargs)
        self.register_buffer("pos_weight", torch.tensor(float(pos_weight)), persistent=False)

    def trainable_modules(self) -> list[nn.Module]:
        mods = self.model.stage_modules("localizer")
        # with num_hist = 1 there is no history to fuse (z'_t = z_t): the fusion layer gets no gradient
        return [m for m in mods if not (m is self.model.fusion and self.settings["num_hist"] == 1)]

    def shared_step(self, batch, split):
        w = self.windows(batch)
        logits = self.model.localize(w["fused"])  # (M, N, 4)
        loss = F.binary_cross_entropy_with_logits(logits, w["labels"], pos_weight=self.pos_weight)
        B = batch["action"].shape[0]
        self.log_metrics(split, {"loss": loss, "bce": loss}, B)
        self.log_mask(split, self.model.mask(logits.detach()), w["labels"], B)
        return loss


class PrimaryModule(DDPWMStageModule):
    """Stage 2: the sparse primary predictor on the frozen localizer's foreground; MSE on foreground tokens."""

    stage = "primary"
    loaded_prefixes = stage_prefixes("localizer")
    loaded_model_keys = ("fusion", "localizer", "proprio_emb_dim", "action_emb_dim")

    def trainable_modules(self) -> list[nn.Module]:
        return self.model.stage_modules("primary")

    def shared_step(self, batch, split):
        with torch.no_grad():  # stage 1 is frozen
            w = self.windows(batch)
            mask, idx, is_fg = self.foreground(w["fused"])
        fg = self.model.primary(w["fused"], idx, is_fg)  # (M, k, D)
        d = w["target"].shape[-1]  # visual + proprio dims
        loss = masked_mse(fg[..., :d], gather_tokens(w["target"], idx), is_fg)
        with torch.no_grad():  # the naive-sparse frame: background copied from the current frame
            nxt = assemble(w["current"], fg, idx, is_fg)[..., :d]
            bg = masked_mse(nxt, w["target"], ~mask)
            frame = F.mse_loss(nxt, w["target"])
        B = batch["action"].shape[0]
        self.log_metrics(split, {"loss": loss, "fg_mse": loss, "bg_mse": bg, "frame_mse": frame}, B)
        self.log_mask(split, mask, w["labels"], B)
        return loss


class LRMModule(DDPWMStageModule):
    """Stage 3: the low-rank correction of the background from the frozen stages 1-2; MSE on background tokens."""

    stage = "lrm"
    loaded_prefixes = stage_prefixes("localizer", "primary")
    loaded_model_keys = ("fusion", "localizer", "primary", "proprio_emb_dim", "action_emb_dim")

    def trainable_modules(self) -> list[nn.Module]:
        return self.model.stage_modules("lrm")

    def shared_step(self, batch, split):
        with torch.no_grad():  # stages 1-2 are frozen
            w = self.windows(batch)
            mask, idx, is_fg = self.foreground(w["fused"])
            fg = self.model.primary(w["fused"], idx, is_fg)  # (M, k, D)
        nxt = self.model.correct_background(w["fused"], fg, idx, is_fg, w["current"])  # (M, N, D)
        d = w["target"].shape[-1]
        loss = masked_mse(nxt[..., :d], w["target"], ~mask)
        with torch.no_grad():
            copy = masked_mse(w["current"][..., :d], w["target"], ~mask)  # naive sparse: background copied
            fg_mse = masked_mse(fg[..., :d], gather_tokens(w["target"], idx), is_fg)
            frame = F.mse_loss(nxt[..., :d], w["target"])
        B = batch["action"].shape[0]
        self.log_metrics(split, {"loss": loss, "bg_mse": loss, "bg_mse_copy": copy, "fg_mse": fg_mse,
                                 "frame_mse": frame}, B)
        self.log_mask(split, mask, w["labels"], B)
        return loss

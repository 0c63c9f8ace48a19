"""The DINO-WM dense baseline's training stage: teacher forcing over the history window.

Frames 0..H-1 (each with its action) go through the frame-causal ViT in one pass; output t is compared with
frame t+1 on all channels but the action's (visual + proprio embedding), MSE, targets detached as in DINO-WM.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ddpwm.models.dense import DenseConfig, DenseWM
from ddpwm.models.embeddings import tile_tokens
from ddpwm.models.labels import subpatch_change_labels
from ddpwm.training.base import StageModule
from ddpwm.training.metrics import masked_mse


class DenseModule(StageModule):
    """Trains ``DenseWM`` (and its action/proprio embeddings). Logs fg/bg MSE of the last predicted frame at
    the pixel-labelled changed / static patches when images are in the batch, for comparison with DDP-WM."""

    stage = "dense"

    def __init__(self, model: dict, encoder: dict, settings: dict, optimizer: dict, scheduler: dict | None = None,
                 init_from: str | None = None, experiment_dir: str | None = None, label_threshold: float | None = None,
                 lr: float | None = None):
        super().__init__(model, encoder, settings, optimizer, scheduler, init_from, experiment_dir, lr=lr,
                         label_threshold=label_threshold)
        cfg = self.model_config("dense", "the dense baseline")
        self.model = DenseWM(DenseConfig(**{**cfg, **self.model_sizes()}))
        self.hparams["model"] = {"kind": "dense", **self.model.cfg.to_dict()}
        self.freeze_all_but_trainable()

    def trainable_modules(self) -> list[nn.Module]:
        return [self.model]

    def shared_step(self, batch, split):
        visual, proprio, action = self.inputs(batch)
        H = self.settings["num_hist"]
        if visual.shape[1] < H + 1:
            raise ValueError(f"stage 'dense' needs windows of num_hist + 1 = {H + 1} frames, got {visual.shape[1]}")
        tokens = self.model.embed(visual[:, :H], proprio[:, :H], action[:, :H])  # (B, H, N, D)
        pred = self.model(tokens)  # (B, H, N, D): output t predicts frame t + 1
        target = tile_tokens(visual[:, 1 : H + 1], self.model.proprio_encoder(proprio[:, 1 : H + 1])).detach()
        d = target.shape[-1]  # all channels but the action's
        loss = F.mse_loss(pred[..., :d], target)
        values = {"loss": loss, "frame_mse": loss}
        if "visual" in batch:
            with torch.no_grad():
                img = batch["visual"]
                changed = subpatch_change_labels(img[:, H - 1], img[:, H], self.model.cfg.grid, "pixel",
                                                 self.hparams.label_threshold, image_size=self.settings["image_size"])
                changed = changed.amax(-1) > 0  # (B, N)
                last, tgt = pred[:, -1, :, :d], target[:, -1]
                values["fg_mse"] = masked_mse(last, tgt, changed)
                values["bg_mse"] = masked_mse(last, tgt, ~changed)
                values["label_changed"] = changed.sum(1).float().mean()
        self.log_metrics(split, values, batch["action"].shape[0])
        return loss

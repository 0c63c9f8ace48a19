"""The DINO-WM dense baseline's training stage: teacher forcing over the history window.

Frames 0..H-1 (each with its action) go through the frame-causal ViT in one pass; output t is compared with
frame t+1 on all channels but the action's (visual + proprio embedding), MSE, targets detached as in DINO-WM.
``proprio_weight`` adds the z-scored proprio term the DDP-WM primary stage has (the same readout the planner
uses: the mean over patches), so the two models can be compared with it; ``warm_start`` fine-tunes a trained
dense checkpoint instead of a fresh model.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ddpwm import checkpoints as ck
from ddpwm.models.dense import DenseConfig, DenseWM
from ddpwm.models.embeddings import tile_tokens
from ddpwm.models.labels import subpatch_change_labels
from ddpwm.training.base import StageModule
from ddpwm.training.metrics import check_proprio_weight, masked_mse, zscored_proprio_mse


class DenseModule(StageModule):
    """Trains ``DenseWM`` (and its action/proprio embeddings). Logs fg/bg MSE of the last predicted frame at
    the pixel-labelled changed / static patches when images are in the batch, for comparison with DDP-WM."""

    stage = "dense"

    def __init__(self, model: dict, encoder: dict, settings: dict, optimizer: dict, scheduler: dict | None = None,
                 init_from: str | None = None, experiment_dir: str | None = None, label_threshold: float | None = None,
                 lr: float | None = None, proprio_weight: float = 0.0, warm_start: str | None = None):
        proprio_weight = check_proprio_weight(proprio_weight)
        extra = {"proprio_weight": proprio_weight} if proprio_weight else {}
        if warm_start:
            extra["warm_start"] = str(warm_start)
        super().__init__(model, encoder, settings, optimizer, scheduler, init_from, experiment_dir, lr=lr,
                         label_threshold=label_threshold, **extra)
        self.proprio_weight = proprio_weight
        cfg = self.model_config("dense", "the dense baseline")
        self.model = DenseWM(DenseConfig(**{**cfg, **self.model_sizes()}))
        self.hparams["model"] = {"kind": "dense", **self.model.cfg.to_dict()}
        if warm_start:
            self.load_warm_start(str(warm_start))
        self.freeze_all_but_trainable()

    def load_warm_start(self, path: str) -> None:
        """Start from the weights of ``path``, a dense checkpoint of the same encoder, data settings and
        architecture (refused otherwise)."""
        ckpt = ck.read_checkpoint(path, "warm_start=")
        ck.check_compatible(path, ckpt["hyper_parameters"], stage="dense", data=self.settings,
                            encoder_key=self.hparams.encoder["cache_key"], model=self.hparams.model)
        ck.load_parts(self.model, ckpt, ("",), path)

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
        if self.proprio_weight:
            values["proprio_mse"] = zscored_proprio_mse(self.model.proprio_encoder, self.model.split(pred[..., :d])[
                "proprio"], self.model.split(target)["proprio"])  # (B, H, Dp) each
            loss = loss + self.proprio_weight * values["proprio_mse"]
            values["loss"] = loss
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

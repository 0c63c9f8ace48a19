"""The DINO-WM dense baseline's training stage: teacher forcing over the history window.

Frames 0..H-1 (each with its action) go through the frame-causal ViT in one pass; output t is compared with
frame t+1 on all channels but the action's (visual + proprio embedding), MSE, targets detached as in DINO-WM.
``proprio_weight`` adds the z-scored proprio term the DDP-WM primary stage has (the same readout the planner
uses: the mean over patches), so the two models can be compared with it; ``warm_start`` fine-tunes a trained
dense checkpoint instead of a fresh model.

``rollout_steps`` n > 1 (train.yaml's ``rollout.steps``, as the DDP-WM primary and lrm stages have): after the
teacher-forced step, each window is continued n - 1 steps on the model's own predictions, fed back as the planner
feeds them (``WorldModel.rollout``: the predicted visual tokens and proprio with the real next action, the last
num_hist frames as the window), and the loss is the mean of the n steps' losses (windows of num_hist + n frames).
``rollout_detach`` cuts the gradient at each fed-back frame.
"""

from __future__ import annotations

import logging

import torch
import torch.nn as nn
import torch.nn.functional as F

from ddpwm import checkpoints as ck
from ddpwm.models.dense import DenseConfig, DenseWM, relay_positions
from ddpwm.models.embeddings import tile_tokens
from ddpwm.models.labels import subpatch_change_labels
from ddpwm.training.base import StageModule
from ddpwm.training.metrics import check_proprio_weight, check_rollout_steps, masked_mse, zscored_proprio_mse

log = logging.getLogger(__name__)


class DenseModule(StageModule):
    """Trains ``DenseWM`` (and its action/proprio embeddings). Logs fg/bg MSE of the last predicted frame at
    the pixel-labelled changed / static patches when images are in the batch, for comparison with DDP-WM."""

    stage = "dense"

    def __init__(self, model: dict, encoder: dict, settings: dict, optimizer: dict, scheduler: dict | None = None,
                 init_from: str | None = None, experiment_dir: str | None = None, label_threshold: float | None = None,
                 lr: float | None = None, proprio_weight: float = 0.0, warm_start: str | None = None,
                 rollout_steps: int = 1, rollout_detach: bool = False):
        proprio_weight = check_proprio_weight(proprio_weight)
        rollout_steps = check_rollout_steps(rollout_steps)
        extra = {"proprio_weight": proprio_weight} if proprio_weight else {}
        if warm_start:
            extra["warm_start"] = str(warm_start)
        if rollout_steps > 1:
            extra.update(rollout_steps=rollout_steps, rollout_detach=bool(rollout_detach))
        super().__init__(model, encoder, settings, optimizer, scheduler, init_from, experiment_dir, lr=lr,
                         label_threshold=label_threshold, **extra)
        self.proprio_weight = proprio_weight
        self.rollout_steps, self.rollout_detach = rollout_steps, bool(rollout_detach)
        cfg = self.model_config("dense", "the dense baseline")
        self.model = DenseWM(DenseConfig(**{**cfg, **self.model_sizes()}))
        self.hparams["model"] = {"kind": "dense", **self.model.cfg.to_dict()}
        if warm_start:
            self.load_warm_start(str(warm_start))
        self.freeze_all_but_trainable()

    def load_warm_start(self, path: str) -> None:
        """Start from the weights of ``path``, a dense checkpoint of the same encoder, data settings and
        architecture (refused otherwise) but for the history length: only the (frame, patch) position embedding
        depends on it, and it is re-laid for this run's frames (``relay_positions``: the current frame keeps its
        embedding)."""
        ckpt = ck.read_checkpoint(path, "warm_start=")
        meta = ckpt["hyper_parameters"]
        old_hist, new_hist = int(meta["data"].get("num_hist") or 0), self.settings["num_hist"]
        data = {**self.settings, "num_hist": meta["data"].get("num_hist")}
        model = {k: v for k, v in self.hparams.model.items() if k != "num_hist"}
        ck.check_compatible(path, meta, stage="dense", data=data, encoder_key=self.hparams.encoder["cache_key"],
                            model=model)
        if old_hist != new_hist:
            log.info("warm_start %s was trained at num_hist %s, this run has %s: its position embedding is re-laid",
                     path, old_hist, new_hist)
            state = dict(ckpt["state_dict"])
            state["model.pos"] = relay_positions(state["model.pos"], old_hist, new_hist)
            ckpt = {**ckpt, "state_dict": state}
        ck.load_parts(self.model, ckpt, ("",), path)

    def trainable_modules(self) -> list[nn.Module]:
        return [self.model]

    def step_loss(self, pred: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Token MSE (+ the proprio term) of predictions (B, ..., N, D) against targets (B, ..., N, d), d = all
        channels but the action's."""
        d = target.shape[-1]
        mse = F.mse_loss(pred[..., :d], target)
        values = {"frame_mse": mse}
        if not self.proprio_weight:
            return mse, values
        values["proprio_mse"] = zscored_proprio_mse(self.model.proprio_encoder, self.model.split(pred[..., :d])[
            "proprio"], self.model.split(target)["proprio"])  # (B, ..., Dp) each
        return mse + self.proprio_weight * values["proprio_mse"], values

    def shared_step(self, batch, split):
        visual, proprio, action = self.inputs(batch)
        H, n = self.settings["num_hist"], self.rollout_steps
        if visual.shape[1] < H + n:
            raise ValueError(f"stage 'dense' needs windows of num_hist + rollout_steps = {H + n} frames, got "
                             f"{visual.shape[1]} (data.num_pred must be >= module.rollout_steps = {n})")
        tokens = self.model.embed(visual[:, :H], proprio[:, :H], action[:, :H])  # (B, H, N, D)
        pred = self.model(tokens)  # (B, H, N, D): output t predicts frame t + 1
        target = tile_tokens(visual[:, 1 : H + n], self.model.proprio_encoder(proprio[:, 1 : H + n])).detach()
        d = target.shape[-1]  # all channels but the action's
        loss, values = self.step_loss(pred, target[:, :H])
        if n > 1:
            steps = [loss] + self.rollout_losses(tokens, pred[:, -1], action, target)
            loss = torch.stack(steps).mean()
            values.update({f"loss_step{t}": v for t, v in enumerate(steps, 1)})
        values["loss"] = loss
        if "visual" in batch:
            with torch.no_grad():
                img = batch["visual"]
                changed = subpatch_change_labels(img[:, H - 1], img[:, H], self.model.cfg.grid, "pixel",
                                                 self.hparams.label_threshold, image_size=self.settings["image_size"])
                changed = changed.amax(-1) > 0  # (B, N)
                last, tgt = pred[:, -1, :, :d], target[:, H - 1]
                values["fg_mse"] = masked_mse(last, tgt, changed)
                values["bg_mse"] = masked_mse(last, tgt, ~changed)
                values["label_changed"] = changed.sum(1).float().mean()
        self.log_metrics(split, values, batch["action"].shape[0])
        return loss

    def rollout_losses(self, tokens: torch.Tensor, first: torch.Tensor, action: torch.Tensor,
                       target: torch.Tensor) -> list[torch.Tensor]:
        """Losses of rollout steps 2..n: tokens (B, H, N, D) the real window, first (B, N, D) its prediction of
        frame H, target (B, H + n - 1, N, d) frames 1..H + n - 1."""
        H, n = self.settings["num_hist"], self.rollout_steps
        m, d = self.model, target.shape[-1]
        act_emb = m.action_encoder(action[:, H : H + n - 1])  # (B, n - 1, Da_emb): the real next actions
        frames, out, losses = list(tokens.unbind(1)), first, []
        for t in range(1, n):
            nxt = out.detach() if self.rollout_detach else out  # (B, N, D)
            if m.cfg.token_feedback:  # the whole predicted frame, its action dims replaced
                frames.append(tile_tokens(nxt[:, None, :, :d], act_emb[:, t - 1 : t])[:, 0])
            else:  # its visual tokens and the mean proprio (WorldModel.rollout)
                z = m.split(nxt[..., :d])
                frames.append(tile_tokens(z["visual"][:, None], z["proprio"][:, None], act_emb[:, t - 1 : t])[:, 0])
            out = m(torch.stack(frames[-H:], 1))[:, -1]  # (B, N, D): frame H + t
            losses.append(self.step_loss(out, target[:, H + t - 1])[0])
        return losses

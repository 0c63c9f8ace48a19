"""Stage ``encoder``: self-supervised pretraining of the observation model on a task's frames and actions.

``python pretrain.py env=wall data.data_dir=...`` trains a :class:`~ddpwm.models.encoders.ssl.SSLViT` from the
dataset's images and actions only -- no simulator state, since a real robot log has none -- and writes the frozen
encoder as ``<output_dir>/encoder.pt`` (after every epoch, atomically), selectable afterwards as
``encoder=ssl ckpt=<output_dir>/encoder.pt``. Settings: ``ddpwm/conf/pretrain.yaml``; the measurements behind
the choices below, with their commands: docs/encoder.md.

Objective (the chosen one is the default; the others stay selectable for comparison). A batch holds windows of
T frames of one episode each (the datamodule's ``num_hist + num_pred`` frames, ``frameskip`` env steps apart).

* ``tc`` -- temporal-distance contrastive. For each offset k, frame i of a window is the anchor and frame i+k of
  the same window its positive; the frames of all other windows are the negatives. The critic is the
  planning cost itself, ``logit = -MSE(z_i, z_j) / (tau * k)`` over all patch tokens. Under a random-walk data
  policy p(s_{t+k} | s_t) is Gaussian with variance growing like k, and InfoNCE's optimal critic is
  log p(s_{t+k} | s_t) / p(s_{t+k}) + const = -|s_{t+k} - s_t|^2 / (2 k sigma^2) + const, so the token MSE is
  pushed towards the squared state distance: exactly the landscape a CEM planner wants. The negatives prevent
  collapse (a collapsed encoder has uniform logits, loss log M); tau is learned.
* ``idm`` -- linear inverse dynamics: for every frame pair i < j of a window, a unit-norm linear readout of each
  patch's token difference predicts the summed (z-scored) action between them, times ``idm_scale``. Additive
  over time, it makes the readout a global coordinate of the agent carried by every patch, and the token
  distance is at least the predicted displacement. The regression target cannot collapse.
* ``sparse`` (added to either, weight ``sparse_weight``) -- keeps the paper's premise (Fig. 1b): the share of
  the token change between consecutive frames that falls in patches whose pixels did not change is penalised.
  The mask comes from the images themselves, so this stays self-supervised. Options: a warm-up
  (``sparse_start_step``, ``sparse_ramp_steps``: no sparse term until then, then a linear ramp) and frame pairs
  up to ``sparse_max_offset`` frames apart instead of consecutive frames only.

* ``jepa`` / ``vc`` / ``recon`` -- action-conditioned latent prediction against an EMA target, VICReg variance and
  covariance, linear per-patch pixel reconstruction: the terms for what the agent does not control, in
  :mod:`ddpwm.training.encoder_objectives` (off by default; docs/encoder.md compares them).

Why the default is tc + idm + sparse (weight 1 each, ``idm_scale`` 0.25). tc alone learns to find the agent and
a sharp local metric but leaves far pairs flat: its negatives lie mostly beyond the few pixels a random walk
covers in a window, and InfoNCE does not order them. idm alone gives the far-field order in principle but learns
nothing until something finds the agent. Together the coordinate appears after a few hundred steps, as a sudden
drop of the idm loss -- but not in every run: check that ``train/idm`` fell before using an encoder, and train
longer or reseed if not (without it the cost has far less long-range order). The sparse term then costs no
long-range order and brings the change back into the moved patches.

PointMaze (its settings: ``pretrain:`` in ddpwm/conf/env/pointmaze.yaml). The ball moves fast: windows one env
step apart give the contrastive term learnable positives. There the idm target (summed actions) is not the
displacement of a ball with inertia, the idm loss never drops and the far-field order comes from tc alone; the
sparse term applied from the start keeps tc from forming the coordinate at all, so it waits until tc has spread
the coordinate over the tokens, then ramps up. Sparsity over one frame did not carry over to the landscape's
model step of several env steps, so there the term covers frame pairs up to that many frames apart, which also
kept more of the far-field order.

The xavier-initialised patch embedding matters: with a small init a small agent's pixels barely register next to
the position embedding; the fixed sine-cosine position embedding was adopted on the same argument.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import hydra
import lightning as L
import torch
import torch.nn.functional as F
from torch import nn

from ddpwm.models.encoders.ssl import SSLEncoderConfig, SSLViT, changed_patches, save_encoder_checkpoint
from ddpwm.training.encoder_objectives import (
    LatentPredictor,
    PatchPixelDecoder,
    ema_copy,
    ema_update,
    jepa_loss,
    recon_loss,
    vc_loss,
)
from ddpwm.utils.config import to_plain


def token_mse_matrix(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise mean squared error between two sets of token maps: (M, N, D), (M', N, D) -> (M, M')."""
    fa, fb = a.flatten(1), b.flatten(1)  # (M, N*D), (M', N*D)
    # ||x - y||^2 = |x|^2 + |y|^2 - 2 x.y : one matmul instead of an (M, M', N*D) difference tensor
    sq = fa.pow(2).sum(1, keepdim=True) + fb.pow(2).sum(1)[None] - 2.0 * fa @ fb.T  # (M, M')
    return sq.clamp_min(0.0) / fa.shape[1]


class LinearInverseDynamics(nn.Module):
    """Linear inverse dynamics: the summed action between frames i < j of a window, from their token difference.

    One unit-norm linear readout per action dimension, shared by all patches, ``u_n(z) = W z_n`` with
    ``|W_a| = 1``; every patch n predicts ``u_n(z_j) - u_n(z_i)``. So every token carries the agent's coordinate
    (a LayerNormed token is too short to hold it in the agent's patch alone, and all patches must agree), and
    since ``|dz_n| >= |du_n|``, the token distance of far-apart frames grows with the displacement: no flat cost."""

    def __init__(self, embed_dim: int, action_dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(action_dim, embed_dim) * 0.02)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        w = F.normalize(self.weight, dim=1)  # (A, D)
        return z @ w.T  # (..., N, D) -> (..., N, A)


class EncoderPretrainModule(L.LightningModule):
    """Self-supervised pretraining of the patch encoder (see the module docstring for the objectives).

    Args (the ``module`` node of ddpwm/conf/pretrain.yaml and common.yaml):
        encoder: the ``encoder=ssl`` group: its ``image_size`` and ``patch_size`` shape the ViT.
        vit: the other :class:`SSLEncoderConfig` fields (embed_dim, depth, num_heads, mlp_ratio, seed).
        settings: data settings (env_id, frameskip, num_hist, action_dim of one env action, proprio_dim); the
            ``idm`` head predicts frameskip x action_dim values.
        optimizer: a ``_partial_`` optimizer node; scheduler: an optional ``_partial_`` LR-scheduler node
            (null = linear warm-up over ``warmup_steps``, then constant).
        tc_weight / idm_weight / sparse_weight: weights of the three terms (0 switches a term off).
        sparse_start_step / sparse_ramp_steps: warm-up of the sparse term: its weight is 0 before optimizer step
            ``sparse_start_step``, then rises linearly to ``sparse_weight`` over ``sparse_ramp_steps`` steps
            (0 = at once). 0 / 0 (the default) applies it from the first step.
        sparse_max_offset: the sparse term covers frame pairs 1 .. this many frames apart (1: consecutive
            frames only). A cost landscape's one model step may span several training frames
            (``data.frameskip`` below the task's): a change that is local over one frame need not be over five.
        idm_scale: length in token space of one summed z-scored action unit (the idm target's scale): larger
            makes the agent's coordinate a larger share of the token distance.
        jepa_weight: weight of action-conditioned latent prediction against an EMA target encoder
            (:mod:`ddpwm.training.encoder_objectives`); jepa_horizon: steps each start frame is rolled out;
            ema_momentum: the target's EMA momentum per optimizer step; predictor: the
            :class:`~ddpwm.training.encoder_objectives.LatentPredictor`'s depth, num_heads, mlp_ratio.
        vc_weight / cov_weight: VICReg variance (per patch position, hinge at ``vc_target_std``) and
            covariance terms on the online tokens, against collapse.
        recon_weight: weight of the linear per-patch pixel reconstruction.
        recon_blur_sigma / recon_blur_weight: with sigma > 0 the reconstruction target also holds each patch's
            mean colour in the frame blurred by a Gaussian of that std (pixels at ``image_size``), weighted as
            the blurred pixel encoder's (``encoder=pixels encoder.blur_sigma=... encoder.blur_weight=...``).
        init_tau: initial temperature of the contrastive critic (learned, in log space).
        change_threshold: pixel change (in [0, 1]) above which a patch counts as changed, for ``sparse``.
        export_path: where to write the frozen encoder; null = ``<trainer.default_root_dir>/encoder.pt``.
        model, init_from, experiment_dir: the world-model stages' arguments, accepted and not used: this stage
            trains no world model and starts from no previous stage (pretrain.yaml passes none of them).
    """

    def __init__(
        self,
        encoder: dict[str, Any],
        vit: dict[str, Any],
        settings: dict[str, Any],
        optimizer: dict[str, Any],
        scheduler: dict[str, Any] | None = None,
        tc_weight: float = 1.0,
        idm_weight: float = 0.0,
        idm_scale: float = 1.0,
        sparse_weight: float = 0.0,
        sparse_start_step: int = 0,
        sparse_ramp_steps: int = 0,
        sparse_max_offset: int = 1,
        jepa_weight: float = 0.0,
        jepa_horizon: int = 3,
        ema_momentum: float = 0.996,
        predictor: dict[str, Any] | None = None,
        vc_weight: float = 0.0,
        cov_weight: float = 0.0,
        vc_target_std: float = 1.0,
        recon_weight: float = 0.0,
        recon_blur_sigma: float = 0.0,
        recon_blur_weight: float = 1.0,
        init_tau: float = 0.1,
        change_threshold: float = 0.02,
        warmup_steps: int = 50,
        export_path: str | None = None,
        model: Any = None,
        init_from: str | None = None,
        experiment_dir: str | None = None,
    ) -> None:
        super().__init__()
        encoder, vit, settings = to_plain(encoder), to_plain(vit), to_plain(settings)
        self.save_hyperparameters(
            {
                "stage": "encoder",
                "encoder": encoder,
                "vit": vit,
                "settings": settings,
                "optimizer": to_plain(optimizer),
                "scheduler": to_plain(scheduler),
                "tc_weight": float(tc_weight),
                "idm_weight": float(idm_weight),
                "idm_scale": float(idm_scale),
                "sparse_weight": float(sparse_weight),
                "sparse_start_step": int(sparse_start_step),
                "sparse_ramp_steps": int(sparse_ramp_steps),
                "sparse_max_offset": int(sparse_max_offset),
                "jepa_weight": float(jepa_weight),
                "jepa_horizon": int(jepa_horizon),
                "ema_momentum": float(ema_momentum),
                "predictor": to_plain(predictor) or {},
                "vc_weight": float(vc_weight),
                "cov_weight": float(cov_weight),
                "vc_target_std": float(vc_target_std),
                "recon_weight": float(recon_weight),
                "recon_blur_sigma": float(recon_blur_sigma),
                "recon_blur_weight": float(recon_blur_weight),
                "init_tau": float(init_tau),
                "change_threshold": float(change_threshold),
                "warmup_steps": int(warmup_steps),
                "export_path": export_path,
            }
        )
        if max(tc_weight, idm_weight, jepa_weight, recon_weight) <= 0:
            raise ValueError(
                f"EncoderPretrainModule: one of tc_weight ({tc_weight}), idm_weight ({idm_weight}), jepa_weight "
                f"({jepa_weight}) or recon_weight ({recon_weight}) must be > 0; the sparse and vc terms alone "
                "are minimised by encoders that carry nothing of the scene"
            )
        if jepa_horizon < 1:
            raise ValueError(f"EncoderPretrainModule: jepa_horizon must be >= 1, got {jepa_horizon}")
        if not 0.0 <= ema_momentum < 1.0:
            raise ValueError(f"EncoderPretrainModule: ema_momentum must be in [0, 1), got {ema_momentum}")
        if sparse_start_step < 0 or sparse_ramp_steps < 0:
            raise ValueError(
                f"EncoderPretrainModule: sparse_start_step ({sparse_start_step}) and sparse_ramp_steps "
                f"({sparse_ramp_steps}) must be >= 0"
            )
        if sparse_max_offset < 1:
            raise ValueError(f"EncoderPretrainModule: sparse_max_offset must be >= 1, got {sparse_max_offset}")
        shape = {"image_size": encoder.get("image_size"), "patch_size": encoder.get("patch_size")}
        missing = [k for k, v in shape.items() if v is None]
        if missing:
            raise ValueError(f"pretrain.py: encoder.{missing[0]} must be set (use encoder=ssl)")
        self.enc_cfg = SSLEncoderConfig.from_dict({**vit, **shape}, source="module.vit + encoder")
        self.encoder = SSLViT(self.enc_cfg)
        self.log_tau = nn.Parameter(torch.tensor(math.log(init_tau)))
        self.env_action_dim = int(settings["action_dim"])
        self.idm_head = (
            LinearInverseDynamics(self.enc_cfg.embed_dim, self.env_action_dim)
            if idm_weight > 0
            else None
        )
        self.predictor = self.target_encoder = None
        if jepa_weight > 0:
            frameskip = int(settings.get("frameskip") or 1)
            self.predictor = LatentPredictor(
                self.enc_cfg.embed_dim, frameskip * self.env_action_dim, **(to_plain(predictor) or {})
            )
            self.target_encoder = ema_copy(self.encoder)
        self.pixel_decoder = (
            PatchPixelDecoder(self.enc_cfg.embed_dim, self.enc_cfg.image_size, self.enc_cfg.patch_size,
                              recon_blur_sigma, recon_blur_weight)
            if recon_weight > 0
            else None
        )

    # ---- objective -------------------------------------------------------------------------------------
    def encode_windows(self, visual: torch.Tensor) -> torch.Tensor:
        """(B, T, 3, S, S) frames -> (B, T, N, D) patch tokens."""
        return self.encode_with(self.encoder, visual)

    @staticmethod
    def encode_with(encoder: nn.Module, visual: torch.Tensor) -> torch.Tensor:
        B, T = visual.shape[:2]
        return encoder(visual.flatten(0, 1)).unflatten(0, (B, T))  # (B, T, N, D)

    def tc_loss(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Temporal-distance InfoNCE over all offsets k of the windows: (B, T, N, D) -> (loss, top-1 acc)."""
        B, T = z.shape[:2]
        if T < 2:
            raise ValueError(f"tc objective needs windows of >= 2 frames, got T={T}")
        tau = self.log_tau.exp().clamp_min(1e-4)
        losses, accs = [], []
        for k in range(1, T):
            anchors = z[:, : T - k].flatten(0, 1)  # (B*(T-k), N, D)
            cands = z[:, k:].flatten(0, 1)  # (B*(T-k), N, D)
            mse = token_mse_matrix(anchors, cands)  # (M, M)
            # relative to the batch's mean cost (no gradient): the logits do not vanish while the frames' tokens
            # still differ little (a small agent on a large static scene), and tau stays scale-free
            scale = mse.mean().detach().clamp_min(1e-8)
            logits = -mse / (scale * tau * k)  # (M, M)
            # the other frames of the anchor's own window are no negatives (one of them is the anchor itself)
            window = torch.arange(B, device=z.device).repeat_interleave(T - k)  # (M,)
            same = window[:, None] == window[None]
            logits = logits.masked_fill(same & ~torch.eye(len(window), dtype=torch.bool, device=z.device), -torch.inf)
            target = torch.arange(logits.shape[0], device=z.device)
            losses.append(0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target)))
            accs.append((logits.argmax(1) == target).float().mean())
        return torch.stack(losses).mean(), torch.stack(accs).mean()

    def idm_loss(self, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Linear inverse dynamics over every frame pair i < j of the windows: tokens (B, T, N, D), z-scored
        actions (B, T-1, frameskip * A) -> scalar. The target is the sum of the env actions between the frames;
        each pair's squared error is divided by its number of env steps (the target's variance grows so)."""
        B, T = z.shape[:2]
        if action.shape[:2] != (B, T - 1) or action.shape[2] % self.env_action_dim:
            raise ValueError(f"idm: {T} frames need actions (B, {T - 1}, frameskip * {self.env_action_dim}), "
                             f"got {tuple(action.shape)}")
        fs = action.shape[2] // self.env_action_dim
        step_sum = action.unflatten(2, (fs, self.env_action_dim)).sum(2)  # (B, T-1, A)
        cum = F.pad(step_sum.cumsum(1), (0, 0, 1, 0)) * self.hparams.idm_scale  # (B, T, A): from frame 0 to t
        u = self.idm_head(z)  # (B, T, N, A)
        i, j = torch.triu_indices(T, T, offset=1, device=z.device)  # all pairs i < j
        err = (u[:, j] - u[:, i]) - (cum[:, j] - cum[:, i]).unsqueeze(2).to(u.dtype)  # (B, P, N, A)
        norm = (j - i).to(u.dtype)[:, None] * fs * self.hparams.idm_scale**2  # (P, 1)
        return (err.pow(2).sum(-1) / norm).mean()

    def sparse_loss(self, z: torch.Tensor, visual: torch.Tensor) -> torch.Tensor:
        """Share of the token-change energy outside the pixel-changed patches, between frames k = 1 ..
        ``sparse_max_offset`` apart (1: consecutive frames), averaged over all such pairs: -> scalar."""
        T = z.shape[1]
        shares = []
        for k in range(1, min(self.hparams.sparse_max_offset, T - 1) + 1):
            moved = changed_patches(
                visual[:, :-k].flatten(0, 1), visual[:, k:].flatten(0, 1),
                self.enc_cfg.image_size, self.enc_cfg.patch_size, self.hparams.change_threshold,
            )  # (M, N), M = B * (T - k)
            energy = (z[:, k:] - z[:, :-k]).pow(2).sum(-1).flatten(0, 1)  # (M, N)
            static = (energy * (~moved)).sum(1)
            shares.append(static / (energy.sum(1) + 1e-6))  # (M,)
        return torch.cat(shares).mean()

    def sparse_weight_at(self, step: int) -> float:
        """Weight of the sparse term at optimizer step ``step`` (the warm-up of ``sparse_start_step`` /
        ``sparse_ramp_steps``): 0 before the start, then a linear ramp up to ``sparse_weight``."""
        hp = self.hparams
        since = step - hp.sparse_start_step
        if since < 0:
            return 0.0
        ramp = hp.sparse_ramp_steps
        return hp.sparse_weight * (1.0 if ramp == 0 else min(1.0, (since + 1) / ramp))

    def current_step(self) -> int:
        """The trainer's optimizer step, or 0 outside a trainer (a module used on its own)."""
        return int(self.trainer.global_step) if self._trainer is not None else 0

    def losses(self, batch: dict[str, torch.Tensor], step: int | None = None) -> dict[str, torch.Tensor]:
        """All terms of the objective and their weighted sum ``loss``; ``step`` (default: the trainer's
        optimizer step) sets the sparse term's warm-up weight."""
        visual = batch["visual"]  # (B, T, 3, S, S)
        z = self.encode_windows(visual)  # (B, T, N, D)
        hp = self.hparams
        out: dict[str, torch.Tensor] = {}
        total = z.new_zeros(())
        if hp.tc_weight > 0:
            out["tc"], out["tc_acc"] = self.tc_loss(z)
            out["tau"] = self.log_tau.exp().detach()
            total = total + hp.tc_weight * out["tc"]
        if hp.idm_weight > 0:
            out["idm"] = self.idm_loss(z, batch["action"])
            total = total + hp.idm_weight * out["idm"]
        if hp.jepa_weight > 0:
            if batch["action"].shape[-1] != self.predictor.action_embed.in_features:
                raise ValueError(
                    f"jepa: the predictor takes actions of width {self.predictor.action_embed.in_features} "
                    f"(settings.frameskip x action_dim), the batch has {batch['action'].shape[-1]}"
                )
            with torch.no_grad():
                target = self.encode_with(self.target_encoder, visual)  # (B, T, N, D)
            out["jepa"] = jepa_loss(self.predictor, z, target, batch["action"], hp.jepa_horizon)
            total = total + hp.jepa_weight * out["jepa"]
        if hp.vc_weight > 0 or hp.cov_weight > 0:
            out["vc_var"], out["vc_cov"] = vc_loss(z.flatten(0, 1), hp.vc_target_std)
            total = total + hp.vc_weight * out["vc_var"] + hp.cov_weight * out["vc_cov"]
        if hp.recon_weight > 0:
            out["recon"] = recon_loss(self.pixel_decoder, z.flatten(0, 1), visual.flatten(0, 1))
            total = total + hp.recon_weight * out["recon"]
        if hp.sparse_weight > 0:
            weight = self.sparse_weight_at(self.current_step() if step is None else step)
            out["sparse"] = self.sparse_loss(z, visual)
            out["sparse_w"] = out["sparse"].new_tensor(weight)
            total = total + weight * out["sparse"]
        out["loss"] = total
        return out

    # ---- Lightning -------------------------------------------------------------------------------------
    def on_train_batch_end(self, outputs: Any, batch: Any, batch_idx: int) -> None:
        if self.target_encoder is not None:  # after the optimizer step
            ema_update(self.target_encoder, self.encoder, self.hparams.ema_momentum)

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        out = self.losses(batch)
        self.log_dict({f"train/{k}": v for k, v in out.items()}, prog_bar=True, batch_size=batch["visual"].shape[0])
        return out["loss"]

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        # validation batches come in order, so their windows share few episodes: val/tc then scores a harder,
        # within-episode discrimination than train/tc (compare val runs with each other, not with train)
        out = self.losses(batch)
        self.log_dict({f"val/{k}": v for k, v in out.items()}, batch_size=batch["visual"].shape[0])

    def configure_optimizers(self):
        params = [p for p in self.parameters() if p.requires_grad]
        opt = hydra.utils.instantiate(self.hparams.optimizer)(params=params)
        if self.hparams.scheduler:
            sched = hydra.utils.instantiate(self.hparams.scheduler)(optimizer=opt)
        else:
            warmup = max(1, self.hparams.warmup_steps)
            sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: min(1.0, (step + 1) / warmup))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    def export_path(self) -> Path:
        if self.hparams.export_path:
            return Path(self.hparams.export_path)
        return Path(self.trainer.default_root_dir) / "encoder.pt"

    def export_encoder(self, path: str | Path | None = None) -> Path:
        """Write the current encoder as a frozen-encoder checkpoint (``encoder=ssl ckpt=...``)."""
        hp = self.hparams
        meta = {
            "objective": {"tc": hp.tc_weight, "idm": hp.idm_weight, "sparse": hp.sparse_weight,
                          "jepa": hp.jepa_weight, "jepa_horizon": hp.jepa_horizon, "vc": hp.vc_weight,
                          "cov": hp.cov_weight, "recon": hp.recon_weight,
                          "recon_blur_sigma": hp.recon_blur_sigma, "recon_blur_weight": hp.recon_blur_weight,
                          "sparse_start_step": hp.sparse_start_step, "sparse_ramp_steps": hp.sparse_ramp_steps,
                          "sparse_max_offset": hp.sparse_max_offset},
            "global_step": int(self.global_step) if self._trainer is not None else 0,
            "settings": dict(hp.settings),
        }
        return save_encoder_checkpoint(self.encoder, path or self.export_path(), meta=meta)

    def on_train_epoch_end(self) -> None:
        if self.trainer.is_global_zero:
            self.export_encoder()

"""Stage ``encoder``: self-supervised pretraining of the observation model on a task's frames and actions.

``python train.py stage=encoder env=wall data.data_dir=...`` trains a :class:`~ddpwm.models.encoders.ssl.SSLViT`
from the dataset's images and actions only -- no simulator state, since a real robot log has none -- and
writes the frozen encoder as ``<output_dir>/encoder.pt`` (after every epoch, atomically), selectable afterwards
as ``encoder=pretrained ckpt=<output_dir>/encoder.pt``.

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

Which one, by measurement. ViT 64 px / 8 px patches (64 tokens), dim 96 x 3 layers, 16 windows of 6 frames per
step, AdamW 2e-3; datasets of random-policy episodes at 64 px (Wall 400 x 50 steps, PointMaze 300 x 100). Numbers
of ``python -m ddpwm.analysis.landscape`` (seed 0): Spearman of cost vs true distance / share of flat far pairs /
share of the one-step change energy in the patches whose pixels changed (7.6 % of the patches on Wall, 7.4 % on
PointMaze: what an even spread would give). 2 CPU cores shared with other jobs throughout.

    Wall       pixels 0.17 / 0.69 / 1.00    random DINOv2 stand-in (196 px) 0.23 / 0.47 / 1.00
               random-init ViT (this one)   0.05 / 0.52 / 1.00
               tc alone, 200 steps          0.23 / 0.61 / 0.97
               idm alone, 200 steps         0.09 / 0.54 / 0.65   (the readout never found the agent)
               tc + idm, 200 steps          0.34 / 0.43 / 0.91
               tc + idm, 600 steps          0.90 / 0.19 / 0.39   (the idm readout alone: 0.95)
               tc + idm + sparse, 600 steps 0.93 / 0.14 / 0.85
               the default, train.py, 800   0.94 / 0.15 / 0.87   (14 min wall-clock, shared)
      the default again on 300 x 50 episodes (2026-12-13, 2 shared cores; same objective and 800 steps):
               experiment=wall_cpu, seed 0 (the demo)            0.97 / 0.17 / 0.89   (12.3 min, load 4)
               experiment=wall_cpu, seed 42, at step 657         0.93 / 0.23 / 0.90   (idm loss dropped ~300)
               stage=encoder env=wall, seed 0, window_stride 1   0.42 / 0.50 / 0.97   (5.0 min; the idm loss
                                                                   never dropped: no coordinate formed)
               the same, 1600 steps                              0.85 / 0.32 / 0.92   (19.3 min, load 4; the idm
                                                                   loss dropped between steps 1400 and 1500)
    PointMaze  pixels 0.26 / 0.45 / 1.00    random DINOv2 stand-in (196 px) 0.27 / 0.46 / 1.00
               tc + idm, frameskip 5, 800   0.83 / 0.50 / 0.10
               tc + idm, frameskip 1, 500   0.89 / 0.24 / 0.26
               the default, frameskip 1, 600 (train.py, 11 min)  0.63 / 0.47 / 0.99
               sparse 0.2, frameskip 1, 500 (train.py, 7 min)    0.86 / 0.35 / 0.28
               sparse 0.5, frameskip 1, 500, seed 0 (5.6 min)    0.86 / 0.39 / 0.82
               the same, seed 1 (4.6 min)                        0.59 / 0.45 / 0.99   (no coordinate formed)
      frameskip 1, 800 steps, seed 1, the sparse term off until step 400, then ramped up over 200 steps to
               weight 0.5                                        0.85 / 0.32 / 0.26   (5.3 min)
               0.5, over frame pairs 1..5 apart                  0.96 / 0.19 / 0.36   (5.1 min)
               2.0, over frame pairs 1..5 apart                  0.92 / 0.42 / 0.93   (5.7 min)
               the same, seed 0                                  0.89 / 0.41 / 0.91   (5.3 min)
               2.0, consecutive frames only                      0.82 / 0.41 / 0.95   (4.5 min)
               2.0, frame pairs 1..5 apart, no warm-up           0.62 / 0.45 / 1.00   (5.6 min)
               the default (conf/stage_env), train.py, seed 42   0.94 / 0.30 / 0.94   (4.3 min)
               the same, seed 2 (data and init)                  0.87 / 0.43 / 0.97   (5.4 min)
    Push-T     pixels 0.27 / 0.47 / 1.00 (distance over agent xy + block xy, 300 x 100 episodes)
               the default, experiment=pusht_cpu, 800 steps      0.49 / 0.35 / 0.76   (9.5 min; not good enough
                                                                   yet: untuned for Push-T)

tc alone learns to find the agent and a sharp local metric but leaves far pairs flat: its negatives lie mostly
beyond the few pixels a random walk covers in a window, and InfoNCE does not order them. idm alone gives the
far-field order in principle but learns nothing until something finds the agent. Together the coordinate
appears after ~300-600 steps (a sudden drop of the idm loss) -- in 4 of the 5 Wall runs above; in one it had
not by step 800, and the cost then has far less long-range order (0.42): check that ``train/idm`` fell (to ~0.5
from ~2) before using an encoder, and train longer (that run formed it by step 1500: 0.85) or reseed if not. The sparse term then costs no Spearman and
brings the change back into the moved patches, so the default is tc + idm + sparse, weight 1 each,
``idm_scale`` 0.25. On PointMaze the ball moves fast (the data's velocities): windows one env step apart
(``data.frameskip=1`` for this stage) gave the contrastive term learnable positives. There the idm target
(summed actions) is not the displacement of a ball with inertia, the idm loss never drops, the far-field order
comes from tc alone, and the sparse term applied from the start keeps tc from forming the coordinate at all
(0.63, and 0.59 at weight 0.5 with seed 1; seed 0 formed it: 0.86 / 0.82, so luck). So on PointMaze
(conf/stage_env/encoder_pointmaze.yaml) the sparse term waits until step 400, when tc has spread the coordinate
over the tokens (the static share of the one-frame change is then ~0.6), and ramps up to weight 2 by step 600.
Without the warm-up the same objective gives 0.62 again. Sparsity over one frame did not carry over to the
landscape's model step of 5 env steps (at weight 0.5: training static share 0.33, measured change_share 0.26),
so the term covers frame pairs up to 5 apart (``sparse_max_offset=5``), what the landscape measures; that also
kept more of the far-field order (0.96 vs 0.85 at weight 0.5, 0.92 vs 0.82 at weight 2). Weight 2 then
concentrates the change (0.36 -> 0.93), but flat far pairs rise to ~0.3-0.4 (0.19 at weight 0.5). The
xavier-initialised patch embedding mattered (0.28 -> 0.34 on Wall at 200 steps): with a 0.02 init a small
agent's pixels barely register next to the position embedding; the fixed sine-cosine position embedding was
adopted on the same argument (not measured alone).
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

    Args (the root config's ``module`` node plus conf/stage/encoder.yaml):
        encoder: the ``encoder=pretrained`` group: its ``image_size`` and ``patch_size`` shape the ViT.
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
        init_tau: initial temperature of the contrastive critic (learned, in log space).
        change_threshold: pixel change (in [0, 1]) above which a patch counts as changed, for ``sparse``.
        export_path: where to write the frozen encoder; null = ``<trainer.default_root_dir>/encoder.pt``.
        model, init_from, experiment_dir: passed by the shared root config to every stage; this stage trains
            no world model and starts from no previous stage, so they are not used.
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
                "init_tau": float(init_tau),
                "change_threshold": float(change_threshold),
                "warmup_steps": int(warmup_steps),
                "export_path": export_path,
            }
        )
        if tc_weight <= 0 and idm_weight <= 0:
            raise ValueError(
                f"EncoderPretrainModule: tc_weight ({tc_weight}) or idm_weight ({idm_weight}) must be > 0; the "
                "sparse term alone is minimised by a constant encoder"
            )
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
            raise ValueError(f"stage encoder: encoder.{missing[0]} must be set (use encoder=pretrained)")
        self.enc_cfg = SSLEncoderConfig.from_dict({**vit, **shape}, source="module.vit + encoder")
        self.encoder = SSLViT(self.enc_cfg)
        self.log_tau = nn.Parameter(torch.tensor(math.log(init_tau)))
        self.env_action_dim = int(settings["action_dim"])
        self.idm_head = (
            LinearInverseDynamics(self.enc_cfg.embed_dim, self.env_action_dim)
            if idm_weight > 0
            else None
        )

    # ---- objective -------------------------------------------------------------------------------------
    def encode_windows(self, visual: torch.Tensor) -> torch.Tensor:
        """(B, T, 3, S, S) frames -> (B, T, N, D) patch tokens."""
        B, T = visual.shape[:2]
        return self.encoder(visual.flatten(0, 1)).unflatten(0, (B, T))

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
        if hp.sparse_weight > 0:
            weight = self.sparse_weight_at(self.current_step() if step is None else step)
            out["sparse"] = self.sparse_loss(z, visual)
            out["sparse_w"] = out["sparse"].new_tensor(weight)
            total = total + weight * out["sparse"]
        out["loss"] = total
        return out

    # ---- Lightning -------------------------------------------------------------------------------------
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
        """Write the current encoder as a frozen-encoder checkpoint (``encoder=pretrained ckpt=...``)."""
        hp = self.hparams
        meta = {
            "objective": {"tc": hp.tc_weight, "idm": hp.idm_weight, "sparse": hp.sparse_weight,
                          "sparse_start_step": hp.sparse_start_step, "sparse_ramp_steps": hp.sparse_ramp_steps,
                          "sparse_max_offset": hp.sparse_max_offset},
            "global_step": int(self.global_step) if self._trainer is not None else 0,
            "settings": dict(hp.settings),
        }
        return save_encoder_checkpoint(self.encoder, path or self.export_path(), meta=meta)

    def on_train_epoch_end(self) -> None:
        if self.trainer.is_global_zero:
            self.export_encoder()

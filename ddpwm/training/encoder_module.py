"""Stage ``encoder``: self-supervised pretraining of the observation model on a task's frames and actions.

``python train.py stage=encoder env=wall data.data_dir=...`` trains a :class:`~ddpwm.models.ssl_encoder.SSLViT`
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
* ``idm`` -- inverse dynamics: a small head predicts the (z-scored) action chunk between consecutive frames
  from their patch tokens; no negatives needed, the regression target cannot collapse.
* ``sparse`` (added to either, weight ``sparse_weight``) -- keeps the paper's premise (Fig. 1b): the share of
  the token change between consecutive frames that falls in patches whose pixels did not change is penalised.
  The mask comes from the images themselves, so this stays self-supervised.

Which one, by measurement (``python -m ddpwm.analysis.landscape``, see the stage config for the numbers): the
objective weights default to the best measured combination and conf/stage/encoder.yaml records the
comparison.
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

from ddpwm.models.ssl_encoder import SSLEncoderConfig, SSLViT, changed_patches, save_encoder_checkpoint
from ddpwm.utils.config import to_plain


def token_mse_matrix(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise mean squared error between two sets of token maps: (M, N, D), (M', N, D) -> (M, M')."""
    fa, fb = a.flatten(1), b.flatten(1)  # (M, N*D), (M', N*D)
    # ||x - y||^2 = |x|^2 + |y|^2 - 2 x.y : one matmul instead of an (M, M', N*D) difference tensor
    sq = fa.pow(2).sum(1, keepdim=True) + fb.pow(2).sum(1)[None] - 2.0 * fa @ fb.T  # (M, M')
    return sq.clamp_min(0.0) / fa.shape[1]


class InverseDynamicsHead(nn.Module):
    """(z_t, z_{t+1}) patch tokens -> the action chunk between them. Each token pair is squeezed to a few
    channels and the grid is flattened, so the head sees *where* things moved, not only that they did."""

    def __init__(self, num_patches: int, embed_dim: int, action_dim: int, channels: int = 16, hidden: int = 256):
        super().__init__()
        self.squeeze = nn.Linear(2 * embed_dim, channels)
        self.mlp = nn.Sequential(
            nn.GELU(), nn.Linear(num_patches * channels, hidden), nn.GELU(), nn.Linear(hidden, action_dim)
        )

    def forward(self, z0: torch.Tensor, z1: torch.Tensor) -> torch.Tensor:
        h = self.squeeze(torch.cat([z0, z1], dim=-1))  # (B, N, C)
        return self.mlp(h.flatten(1))  # (B, Da)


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
        sparse_weight: float = 0.0,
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
                "sparse_weight": float(sparse_weight),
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
        shape = {"image_size": encoder.get("image_size"), "patch_size": encoder.get("patch_size")}
        missing = [k for k, v in shape.items() if v is None]
        if missing:
            raise ValueError(f"stage encoder: encoder.{missing[0]} must be set (use encoder=pretrained)")
        self.enc_cfg = SSLEncoderConfig.from_dict({**vit, **shape}, source="module.vit + encoder")
        self.encoder = SSLViT(self.enc_cfg)
        self.log_tau = nn.Parameter(torch.tensor(math.log(init_tau)))
        action_dim = int(settings["frameskip"]) * int(settings["action_dim"])
        self.idm_head = (
            InverseDynamicsHead(self.encoder.num_patches, self.enc_cfg.embed_dim, action_dim)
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
        """Inverse dynamics MSE: tokens (B, T, N, D), actions (B, T-1, Da) -> scalar."""
        if action.shape[1] != z.shape[1] - 1:
            raise ValueError(f"idm: {z.shape[1]} frames need {z.shape[1] - 1} actions, got {tuple(action.shape)}")
        pred = self.idm_head(z[:, :-1].flatten(0, 1), z[:, 1:].flatten(0, 1))  # (B*(T-1), Da)
        return F.mse_loss(pred, action.flatten(0, 1).to(pred.dtype))

    def sparse_loss(self, z: torch.Tensor, visual: torch.Tensor) -> torch.Tensor:
        """Share of consecutive-frame token-change energy outside the pixel-changed patches: -> scalar."""
        moved = changed_patches(
            visual[:, :-1].flatten(0, 1), visual[:, 1:].flatten(0, 1),
            self.enc_cfg.image_size, self.enc_cfg.patch_size, self.hparams.change_threshold,
        )  # (M, N)
        energy = (z[:, 1:] - z[:, :-1]).pow(2).sum(-1).flatten(0, 1)  # (M, N)
        static = (energy * (~moved)).sum(1)
        return (static / (energy.sum(1) + 1e-6)).mean()

    def losses(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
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
            out["sparse"] = self.sparse_loss(z, visual)
            total = total + hp.sparse_weight * out["sparse"]
        out["loss"] = total
        return out

    # ---- Lightning -------------------------------------------------------------------------------------
    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        out = self.losses(batch)
        self.log_dict({f"train/{k}": v for k, v in out.items()}, prog_bar=True, batch_size=batch["visual"].shape[0])
        return out["loss"]

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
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
            "objective": {"tc": hp.tc_weight, "idm": hp.idm_weight, "sparse": hp.sparse_weight},
            "global_step": int(self.global_step) if self._trainer is not None else 0,
            "settings": dict(hp.settings),
        }
        return save_encoder_checkpoint(self.encoder, path or self.export_path(), meta=meta)

    def on_train_epoch_end(self) -> None:
        if self.trainer.is_global_zero:
            self.export_encoder()

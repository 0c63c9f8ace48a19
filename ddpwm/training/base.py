"""What every stage's LightningModule shares: the self-describing hyperparameters, the frozen encoder, inputs
from a batch, loading + freezing the previous stage, the optimizer, and the check of the data against the model.

Batch contract (docs/ARCHITECTURE.md, Data): ``visual`` (B, T, 3, S, S) uint8 and/or ``tokens`` (B, T, N, Dv),
``proprio`` (B, T, P), ``action`` (B, T-1, Da) with T = num_hist + 1 for the world-model stages.
"""

from __future__ import annotations

import logging
from typing import Any, ClassVar

import hydra
import lightning as L
import torch
import torch.nn as nn

from ddpwm import checkpoints as ck
from ddpwm.models.encoders import build_encoder
from ddpwm.models.encoders.base import keep_out_of_state_dict
from ddpwm.utils.config import to_plain

log = logging.getLogger(__name__)


def data_settings(settings: dict[str, Any], encoder: nn.Module) -> dict[str, Any]:
    """The data settings stored in a checkpoint, from the stage config's ``settings`` and the built encoder.

    ``settings``: env_id, frameskip, num_hist, action_dim (one env action), proprio_dim.
    ``action_dim`` of the result is the model-step action (frameskip x env action), as ``WorldModel.action_dim``.
    """
    required = ("env_id", "frameskip", "num_hist", "action_dim", "proprio_dim")
    missing = [k for k in required if settings.get(k) is None]
    if missing:
        raise ValueError(f"module.settings is missing {missing} (expected keys {list(required)})")
    fs = int(settings["frameskip"])
    return {
        "env_id": str(settings["env_id"]),
        "frameskip": fs,
        "num_hist": int(settings["num_hist"]),
        "image_size": int(encoder.image_size),
        "action_dim": fs * int(settings["action_dim"]),
        "env_action_dim": int(settings["action_dim"]),
        "proprio_dim": int(settings["proprio_dim"]),
    }


class StageModule(L.LightningModule):
    """Base of the stage modules. Sub-classes set ``stage``, build ``self.model`` and implement ``shared_step``;
    the frozen encoder is ``self.encoder_module``, kept out of the state dict.

    Args:
        model: model config (``model.<kind>`` of ``ddpwm/conf/model/default.yaml``), without the sizes taken
            from the encoder and data.
        encoder: observation-model config (``ddpwm/conf/encoder``).
        settings: data settings (see ``data_settings``).
        optimizer: a ``_partial_`` optimizer node (``torch.optim.AdamW``, lr 7e-4, wd 0.01 by default).
        lr: this stage's learning rate, replacing ``optimizer.lr`` (train.yaml's ``lr.<kind>``; null keeps it);
            the checkpoint's ``optimizer`` records the one used.
        scheduler: an optional ``_partial_`` LR-scheduler node (null = constant learning rate).
        init_from: the previous stage's checkpoint, or a later stage's of the same chain (stages with a previous
            stage); null = best in experiment_dir.
        experiment_dir: folder of this experiment's stage run folders.
    """

    stage: ClassVar[str] = ""

    def __init__(
        self,
        model: dict,
        encoder: dict,
        settings: dict,
        optimizer: dict,
        scheduler: dict | None = None,
        init_from: str | None = None,
        experiment_dir: str | None = None,
        lr: float | None = None,
        **stage_args: Any,
    ):
        super().__init__()
        model, encoder, settings = to_plain(model), to_plain(encoder), to_plain(settings)
        optimizer = to_plain(optimizer) if lr is None else {**to_plain(optimizer), "lr": float(lr)}
        # the frozen observation model: a submodule (moves with the module) that is never saved, since the
        # ``encoder`` hyperparameters rebuild it and its cache_key proves it is the same
        self.encoder_module = build_encoder(encoder)
        keep_out_of_state_dict(self, ck.ENCODER_PREFIX.rstrip("."))
        self.settings = data_settings(settings, self.encoder_module)
        self.previous_path: str | None = None
        if ck.PREVIOUS_STAGE[self.stage] is not None:
            if not init_from and not experiment_dir:
                raise ValueError(f"stage {self.stage!r} needs init_from=PATH or experiment_dir (previous stage)")
            self.previous_path = str(ck.previous_stage_checkpoint(self.stage, init_from, experiment_dir or "."))
        encoder_meta = dict(encoder, cache_key=self.encoder_module.cache_key(), name=self.encoder_module.name)
        self.save_hyperparameters(
            {
                "stage": self.stage,
                "model": model,  # replaced by the full model config once the model is built
                "encoder": encoder_meta,
                "data": self.settings,
                "stats": None,  # filled from the datamodule in setup()
                "optimizer": to_plain(optimizer),
                "scheduler": to_plain(scheduler),
                "init_from": self.previous_path,
                **to_plain(stage_args),
            }
        )

    # ---- model ---------------------------------------------------------------------------------------------
    def model_sizes(self) -> dict[str, int]:
        """The model-config fields fixed by the encoder and the data."""
        return {
            "num_patches": int(self.encoder_module.num_patches),
            "visual_dim": int(self.encoder_module.embed_dim),
            "proprio_dim": self.settings["proprio_dim"],
            "action_dim": self.settings["action_dim"],
            "num_hist": self.settings["num_hist"],
        }

    def model_config(self, kind: str, what: str) -> dict[str, Any]:
        """The ``model`` hyperparameters without their ``kind``, which must be ``kind`` (``what`` this stage
        trains, for the message)."""
        cfg = dict(self.hparams.model)
        found = cfg.pop("kind", kind)
        if found != kind:
            raise ValueError(f"stage {self.stage!r} trains {what}: model.kind must be {kind!r}, got {found!r}")
        return cfg

    def trainable_modules(self) -> list[nn.Module]:
        """Modules this stage trains; every other parameter is frozen (and its module kept in eval mode)."""
        raise NotImplementedError

    def freeze_all_but_trainable(self) -> None:
        trainable = self.trainable_modules()
        keep = {id(p) for m in trainable for p in m.parameters()}
        for p in self.parameters():
            p.requires_grad_(id(p) in keep)
        self._frozen = [m for m in self.model.children() if all(id(p) not in keep for p in m.parameters())]
        self.keep_frozen_in_eval()

    def keep_frozen_in_eval(self) -> None:
        """Put the frozen parts in eval mode (no dropout): they run as they will at inference. Done when they are
        frozen, because Lightning (>= 2.2) never calls ``train()`` during fit: it keeps each submodule's mode as
        built (nn.Module's default: training) and restores it after validation."""
        for m in getattr(self, "_frozen", []):
            m.eval()

    def train(self, mode: bool = True):
        """Frozen parts stay in eval mode while the stage's modules train."""
        super().train(mode)
        self.keep_frozen_in_eval()
        return self

    def load_previous(self, prefixes: tuple[str, ...], model_keys: tuple[str, ...]) -> dict[str, Any]:
        """Load the parameters under ``prefixes`` (``model.``-relative) from the previous stage's checkpoint.

        The checkpoint may be of the previous stage or a later one of the chain, which holds its modules too
        (``init_from=<zoo entry>/model.ckpt``). Refuses a checkpoint of an earlier or unrelated stage, of another
        encoder, other data settings, or other configs of the loaded components (``model_keys`` of the model
        config). Returns its hyperparameters.
        """
        path = self.previous_path
        ckpt = ck.read_checkpoint(path)
        meta = ckpt["hyper_parameters"]
        prev = ck.PREVIOUS_STAGE[self.stage]
        ck.check_compatible(
            path,
            meta,
            stage=meta["stage"] if ck.holds_stage(meta.get("stage"), prev) else prev,
            data=self.settings,
            encoder_key=self.hparams.encoder["cache_key"],
            model={k: self.hparams.model.get(k) for k in model_keys},
        )
        ck.load_parts(self.model, ckpt, prefixes, path)
        self.previous_meta = meta
        log.info("Loaded and froze %s from %s", ", ".join(p.rstrip(".") for p in prefixes), path)
        return meta

    # ---- data ----------------------------------------------------------------------------------------------
    def setup(self, stage: str) -> None:
        """Check the datamodule against the model and record its normalisation stats in the hyperparameters."""
        dm = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if dm is None:
            return
        found = {
            "env_id": dm.meta.get("env_id"),
            "frameskip": dm.frameskip,
            "num_hist": dm.num_hist,
            "image_size": dm.image_size,
            "action_dim": dm.action_dim,
            "proprio_dim": dm.proprio_dim,
        }
        bad = [f"{k}: data {v!r}, model {self.settings[k]!r}" for k, v in found.items() if v != self.settings[k]]
        if bad:
            raise ValueError(f"dataset {dm.data_dir} does not match the {self.stage} stage config: " + "; ".join(bad))
        stats = to_plain(dm.stats)
        if self.previous_path is not None:
            prev_stats = getattr(self, "previous_meta", {}).get("stats")
            if prev_stats is not None and prev_stats != stats:
                log.warning("normalisation stats differ from the previous stage's (%s): another dataset split?",
                            self.previous_path)
        self.hparams["stats"] = stats

    def inputs(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """batch -> visual tokens (B, T, N, Dv) (feature cache or frozen encoder), proprio (B, T, P), action."""
        if "tokens" in batch:
            visual = batch["tokens"].float()
        elif "visual" in batch:
            B, T = batch["visual"].shape[:2]
            with torch.no_grad():
                visual = self.encoder_module(batch["visual"].flatten(0, 1))  # (B*T, N, Dv)
            visual = visual.view(B, T, *visual.shape[1:])
        else:
            raise KeyError(f"batch has neither 'tokens' nor 'visual' (keys {sorted(batch)})")
        return visual, batch["proprio"].float(), batch["action"].float()

    # ---- optimisation --------------------------------------------------------------------------------------
    def configure_optimizers(self):
        params = [p for p in self.parameters() if p.requires_grad]
        optimizer = hydra.utils.instantiate(self.hparams.optimizer)(params=params)
        if not self.hparams.scheduler:
            return optimizer
        scheduler = hydra.utils.instantiate(self.hparams.scheduler)(optimizer=optimizer)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def training_step(self, batch, batch_idx):
        return self.shared_step(batch, "train")

    def validation_step(self, batch, batch_idx):
        return self.shared_step(batch, "val")

    def shared_step(self, batch: dict[str, torch.Tensor], split: str) -> torch.Tensor:
        raise NotImplementedError

    def log_metrics(self, split: str, values: dict[str, torch.Tensor], batch_size: int) -> None:
        on_step = split == "train"
        for k, v in values.items():
            self.log(f"{split}/{k}", v, on_step=on_step, on_epoch=True, prog_bar=k == "loss",
                     batch_size=batch_size, sync_dist=True)

"""Logging helpers: hyperparameters (the resolved config) to every logger."""

from __future__ import annotations

import logging

from lightning.pytorch import LightningModule, Trainer
from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)


def log_hyperparameters(cfg: DictConfig, module: LightningModule, trainer: Trainer) -> None:
    """Send the resolved config and the parameter counts to all loggers of ``trainer``."""
    if not trainer.loggers:
        return
    hparams = OmegaConf.to_container(cfg, resolve=True)
    hparams.pop("hydra", None)
    hparams["params/total"] = sum(p.numel() for p in module.parameters())
    hparams["params/trainable"] = sum(p.numel() for p in module.parameters() if p.requires_grad)
    hparams["params/frozen"] = hparams["params/total"] - hparams["params/trainable"]
    for logger in trainer.loggers:
        logger.log_hyperparams(hparams)

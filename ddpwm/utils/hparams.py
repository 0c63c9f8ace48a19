"""Logging helpers: hyperparameters (the resolved config) to every logger."""

from __future__ import annotations

import logging

from lightning.pytorch import LightningModule, Trainer
from lightning.pytorch.loggers import MLFlowLogger
from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)


def flatten(d: dict, parent: str = "") -> dict:
    """Nested dict -> ``{"a/b": value}``, the key scheme Lightning's MLFlowLogger uses for parameters."""
    out = {}
    for k, v in d.items():
        key = f"{parent}/{k}" if parent else str(k)
        out.update(flatten(v, key) if isinstance(v, dict) else {key: v})
    return out


def log_hyperparameters(cfg: DictConfig, module: LightningModule, trainer: Trainer, resume: bool = False) -> None:
    """Send the resolved config and the parameter counts to all loggers of ``trainer``.

    MLflow refuses to change a logged parameter, so a resumed MLflow run gets only the parameters it does not
    have yet, and those whose value changed (``max_epochs``, ``ckpt_path``, ...) as ``resume.<name>``.
    """
    if not trainer.loggers:
        return
    hparams = OmegaConf.to_container(cfg, resolve=True)
    hparams.pop("hydra", None)
    hparams["params/total"] = sum(p.numel() for p in module.parameters())
    hparams["params/trainable"] = sum(p.numel() for p in module.parameters() if p.requires_grad)
    hparams["params/frozen"] = hparams["params/total"] - hparams["params/trainable"]
    for logger in trainer.loggers:
        if resume and isinstance(logger, MLFlowLogger):
            logged = logger.experiment.get_run(logger.run_id).data.params
            # values as the logger stores them (str, truncated to 250 characters)
            flat = {k: str(v)[:250] for k, v in flatten(hparams).items()}
            new = {k if k not in logged else f"resume.{k}": v for k, v in flat.items() if logged.get(k) != v}
            if new:
                logger.log_hyperparams(new)
        else:
            logger.log_hyperparams(hparams)

"""Train one stage of a world model, or the DDP-WM chain.

    python train.py stage=localizer | primary | lrm | dense | decoder     (env=pusht by default)
    python train.py stage=all                  # localizer -> primary -> lrm in one command
    python train.py stage=primary ckpt_path=last          # resume an interrupted stage in its run folder
    python train.py stage=all debug=smoke      # seconds on a fresh checkout; makes its own tiny dataset

Each stage writes to ``outputs/<experiment_name>/<stage>/`` (config.yaml, checkpoints/, logger runs); a stage
finds the previous one there unless ``init_from=PATH`` is given. The LightningModule of a stage is whatever its
``module._target_`` names, so a new stage is a new ``conf/stage/*.yaml`` and no change here.
"""

from __future__ import annotations

import logging
from pathlib import Path

import hydra
import lightning as L
from omegaconf import DictConfig, open_dict

from ddpwm.utils.config import save_config, torch_threads
from ddpwm.utils.hparams import log_hyperparameters
from ddpwm.utils.instantiators import instantiate_callbacks, instantiate_loggers

log = logging.getLogger("train")
CONF_DIR = Path(__file__).resolve().parent / "conf"


def train(cfg: DictConfig) -> dict[str, float]:
    """Train the stage of ``cfg``; returns the final logged metrics (floats)."""
    with torch_threads(cfg.get("torch_threads")):
        return _train(cfg)


def _train(cfg: DictConfig) -> dict[str, float]:
    output_dir = Path(cfg.paths.output_dir)
    resume = cfg.get("ckpt_path") == "last"
    if resume and not (output_dir / "checkpoints" / "last.ckpt").is_file():
        raise FileNotFoundError(f"ckpt_path=last: no {output_dir / 'checkpoints' / 'last.ckpt'} to resume from")
    if cfg.get("seed") is not None:
        L.seed_everything(cfg.seed, workers=True)

    if cfg.data.get("data_dir") is None:
        from ddpwm.training.smoke_data import ensure_smoke_dataset

        with open_dict(cfg):
            cfg.data.data_dir = str(ensure_smoke_dataset(cfg))
    save_config(cfg, output_dir / "config.yaml")

    log.info("Stage %s -> %s", cfg.stage.name, output_dir)
    datamodule: L.LightningDataModule = hydra.utils.instantiate(cfg.data)
    module: L.LightningModule = hydra.utils.instantiate(cfg.module)
    callbacks = instantiate_callbacks(cfg.get("callbacks"))
    loggers = instantiate_loggers(cfg.get("logger"), output_dir, resume=resume)
    trainer: L.Trainer = hydra.utils.instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False)
    log_hyperparameters(cfg, module, trainer, resume=resume)

    if cfg.get("train", True):
        trainer.fit(module, datamodule=datamodule, ckpt_path=cfg.get("ckpt_path"), weights_only=True)
    return {k: float(v) for k, v in trainer.callback_metrics.items()}


def compose_stage(overrides: list[str], stage: str) -> DictConfig:
    """The config of ``stage`` under the same overrides (Hydra already initialised, or ``conf/`` is used)."""
    from hydra.core.global_hydra import GlobalHydra

    overrides = [o for o in overrides if not o.lstrip("+~").startswith("stage=")] + [f"stage={stage}"]
    if GlobalHydra.instance().is_initialized():
        return hydra.compose(config_name="train", overrides=overrides)
    with hydra.initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return hydra.compose(config_name="train", overrides=overrides)


def run(cfg: DictConfig, overrides: list[str]) -> dict[str, float]:
    """One stage, or each stage of ``stage.chain`` in turn, composed with the same overrides."""
    if not cfg.stage.get("chain"):
        return train(cfg)
    if cfg.get("init_from") or cfg.get("ckpt_path") not in (None, "last"):
        raise ValueError("a chain finds each previous stage in its experiment folder: give init_from / a ckpt_path"
                         " file to single stages only (ckpt_path=last resumes the chain)")
    metrics: dict[str, float] = {}
    for stage in cfg.stage.chain:
        stage_cfg = compose_stage(overrides, stage)
        last = Path(stage_cfg.paths.output_dir) / "checkpoints" / "last.ckpt"
        if stage_cfg.get("ckpt_path") == "last" and not last.is_file():
            with open_dict(stage_cfg):  # resuming a chain: the stages it had not reached start afresh
                stage_cfg.ckpt_path = None
        stage_metrics = train(stage_cfg)
        metrics.update({f"{stage}/{k}": v for k, v in stage_metrics.items()})
    return metrics


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> float | None:
    from hydra.core.hydra_config import HydraConfig

    metrics = run(cfg, list(HydraConfig.get().overrides.task))
    log.info("Final metrics: %s", metrics)
    return metrics.get(cfg.get("optimized_metric")) if cfg.get("optimized_metric") else None


if __name__ == "__main__":
    main()

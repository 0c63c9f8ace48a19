"""Train one stage of a world model, or the DDP-WM chain.

    python train.py stage=localizer | primary | lrm | dense | decoder     (env=pusht by default)
    python train.py stage=all                  # localizer -> primary -> lrm in one command
    python train.py stage=primary ckpt_path=last          # resume an interrupted stage in its run folder
    python train.py stage=all ckpt_path=last              # resume a chain: finished stages are skipped
    python train.py stage=all debug=smoke      # seconds on a fresh checkout; makes its own tiny dataset

Each stage writes to ``outputs/<experiment_name>/<stage>/`` (config.yaml, checkpoints/, logger runs); a stage
finds the previous one there unless ``init_from=PATH`` is given. The LightningModule of a stage is whatever its
``module._target_`` names, so a new stage is a new ``conf/stage/*.yaml`` and no change here.

SIGTERM or Ctrl-C stops a stage after the batch in progress with ``last.ckpt`` holding that state and exits with
128 + the signal number; a stage that ran to its end writes ``finished.json`` (docs/RELIABILITY.md).
"""

from __future__ import annotations

import logging
import signal
import sys
from pathlib import Path

import hydra
import lightning as L
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig, open_dict

from ddpwm.conf import config_dir
from ddpwm.utils.config import save_config, torch_threads
from ddpwm.utils.hparams import log_hyperparameters
from ddpwm.utils.instantiators import instantiate_callbacks, instantiate_loggers
from ddpwm.utils.io import write_json_atomic
from ddpwm.utils.loggers import rewind_loggers

log = logging.getLogger("train")
FINISHED_FILE = "finished.json"


def train(cfg: DictConfig) -> dict[str, float]:
    """Train the stage of ``cfg``; returns the final logged metrics (floats)."""
    with torch_threads(cfg.get("torch_threads")):
        return _train(cfg)


def _train(cfg: DictConfig) -> dict[str, float]:
    output_dir = Path(cfg.paths.output_dir)
    ckpt_path, progress = resume_checkpoint(cfg)
    resume = cfg.get("ckpt_path") == "last"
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
    if progress is not None:
        rewind_loggers(loggers, progress)
    trainer: L.Trainer = hydra.utils.instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False)
    log_hyperparameters(cfg, module, trainer, resume=resume)

    if cfg.get("train", True):
        try:
            trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path, weights_only=True)
        except SIGTERMException:
            raise interruption(callbacks) from None
        write_finished(cfg, trainer)
    return {k: float(v) for k, v in trainer.callback_metrics.items()}


def resume_checkpoint(cfg: DictConfig) -> tuple[str | None, dict | None]:
    """The checkpoint ``ckpt_path`` names (``last`` = this stage's ``last.ckpt``), checked to be a readable
    checkpoint of this stage, and its progress (epoch, step) -> ``(path, progress)``; ``(None, None)`` if unset."""
    from ddpwm.training.checkpointing import checkpoint_progress
    from ddpwm.training.checkpoints import CheckpointError, read_training_checkpoint

    given = cfg.get("ckpt_path")
    if given is None:
        return None, None
    path = Path(cfg.paths.output_dir) / "checkpoints" / "last.ckpt" if given == "last" else Path(given)
    if given == "last" and not path.is_file():
        raise FileNotFoundError(f"ckpt_path=last: no {path} to resume from (train the stage first, without "
                                f"ckpt_path, or give ckpt_path=FILE)")
    ckpt = read_training_checkpoint(path, what=f"checkpoint to resume (ckpt_path={given})")
    stage = ckpt["hyper_parameters"]["stage"]
    if stage != cfg.stage.name:
        raise CheckpointError(
            f"ckpt_path={given}: {path} is a checkpoint of stage {stage!r}, but this run trains stage "
            f"{cfg.stage.name!r}. ckpt_path resumes the same stage; a previous stage is given with init_from=PATH")
    return str(path), checkpoint_progress(ckpt)


def interruption(callbacks) -> Exception:
    """The ``TrainingInterrupted`` a ``StageCheckpoint`` recorded when SIGTERM/SIGINT stopped the fit."""
    from ddpwm.training.checkpointing import StageCheckpoint, TrainingInterrupted

    for cb in callbacks:
        if isinstance(cb, StageCheckpoint) and getattr(cb, "interrupted", None) is not None:
            return cb.interrupted
    return TrainingInterrupted("stopped by SIGTERM (no StageCheckpoint in the callbacks: nothing was saved)",
                               signal.SIGTERM)


def finished_marker(output_dir: str | Path) -> Path:
    """``<stage folder>/finished.json``: written when a stage's fit ran to its end (not when interrupted)."""
    return Path(output_dir) / FINISHED_FILE


def write_finished(cfg: DictConfig, trainer: L.Trainer) -> None:
    """Record that this stage finished, with the limits it ran to (a chain resume skips it while they hold)."""
    if trainer.interrupted or not trainer.is_global_zero:
        return
    write_json_atomic(finished_marker(cfg.paths.output_dir), {
        "stage": cfg.stage.name, "epoch": int(trainer.current_epoch), "global_step": int(trainer.global_step),
        "limits": stage_limits(cfg), "should_stop": bool(trainer.should_stop),
    })


def stage_limits(cfg: DictConfig) -> dict:
    return {k: cfg.trainer.get(k) for k in ("max_epochs", "max_steps", "min_epochs", "min_steps")}


def stage_finished(cfg: DictConfig) -> bool:
    """Whether this stage already ran to its end in its folder, under the same limits, and ``last.ckpt`` is that
    final state."""
    import json

    from ddpwm.training.checkpointing import checkpoint_progress
    from ddpwm.training.checkpoints import CheckpointError, read_training_checkpoint

    marker = finished_marker(cfg.paths.output_dir)
    last = Path(cfg.paths.output_dir) / "checkpoints" / "last.ckpt"
    if not marker.is_file() or not last.is_file():
        return False
    try:
        record = json.loads(marker.read_text())
        progress = checkpoint_progress(read_training_checkpoint(last))
    except (ValueError, OSError, CheckpointError):
        return False
    return (record.get("stage") == cfg.stage.name and record.get("limits") == stage_limits(cfg)
            and record.get("global_step") == progress["global_step"])


def compose_stage(overrides: list[str], stage: str) -> DictConfig:
    """The config of ``stage`` under the same overrides (Hydra already initialised, or ``conf/`` is used)."""
    from hydra.core.global_hydra import GlobalHydra

    overrides = [o for o in overrides if not o.lstrip("+~").startswith("stage=")] + [f"stage={stage}"]
    if GlobalHydra.instance().is_initialized():
        return hydra.compose(config_name="train", overrides=overrides)
    with hydra.initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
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
        if stage_cfg.get("ckpt_path") == "last":
            if stage_finished(stage_cfg):  # resuming a chain: a finished stage is kept as it is
                log.info("Stage %s already finished in %s: skipped", stage, stage_cfg.paths.output_dir)
                continue
            if not last.is_file():
                with open_dict(stage_cfg):  # the stages the chain had not reached start afresh
                    stage_cfg.ckpt_path = None
        stage_metrics = train(stage_cfg)
        metrics.update({f"{stage}/{k}": v for k, v in stage_metrics.items()})
    return metrics


@hydra.main(version_base="1.3", config_path=str(config_dir()), config_name="train")
def main(cfg: DictConfig) -> float | None:
    from hydra.core.hydra_config import HydraConfig

    from ddpwm.training.checkpointing import TrainingInterrupted

    try:
        metrics = run(cfg, list(HydraConfig.get().overrides.task))
    except TrainingInterrupted as e:
        log.error("%s", e)
        sys.exit(128 + int(e.signum))
    log.info("Final metrics: %s", metrics)
    return metrics.get(cfg.get("optimized_metric")) if cfg.get("optimized_metric") else None


if __name__ == "__main__":
    main()

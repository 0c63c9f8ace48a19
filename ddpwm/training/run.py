"""Fit one training stage from its composed config: what ``train.py`` (each world-model stage) and ``pretrain.py``
(the encoder) both run.

``fit(cfg)`` seeds, makes the smoke dataset when ``data.data_dir`` is null, writes ``config.yaml``, instantiates
``cfg.data``, ``cfg.module``, callbacks, loggers and ``cfg.trainer``, fits (resuming ``ckpt_path``: ``last`` =
this stage's ``last.ckpt``, in the same folder and logger run) and records ``finished.json`` when the fit ran to
its end. SIGTERM or Ctrl-C stops the fit after the batch in progress with ``last.ckpt`` holding that state and
raises ``TrainingInterrupted``; ``exit_on_interrupt`` turns that into exit status 128 + the signal number
(docs/RELIABILITY.md).
"""

from __future__ import annotations

import json
import logging
import signal
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import hydra
import lightning as L
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig, open_dict

from ddpwm.utils.config import save_config, torch_threads
from ddpwm.utils.hparams import log_hyperparameters
from ddpwm.utils.instantiators import instantiate_callbacks, instantiate_loggers
from ddpwm.utils.io import write_json_atomic
from ddpwm.utils.loggers import rewind_loggers

log = logging.getLogger("ddpwm.training.run")
FINISHED_FILE = "finished.json"
T = TypeVar("T")


def fit(cfg: DictConfig) -> dict[str, float]:
    """Train the stage of ``cfg`` in ``paths.output_dir``; returns the final logged metrics (floats)."""
    with torch_threads(cfg.get("torch_threads")):
        return _fit(cfg)


def _fit(cfg: DictConfig) -> dict[str, float]:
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
            with warnings.catch_warnings():
                # the frozen earlier stages are in eval mode on purpose (StageModule.keep_frozen_in_eval)
                warnings.filterwarnings("ignore", message=r"Found \d+ module\(s\) in eval mode at the start of training")
                trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path, weights_only=True)
        except SIGTERMException:
            raise interruption(callbacks) from None
        write_finished(cfg, trainer)
    return {k: float(v) for k, v in trainer.callback_metrics.items()}


def exit_on_interrupt(fn: Callable[..., T], *args) -> T:
    """``fn(*args)``; a ``TrainingInterrupted`` (SIGTERM/SIGINT, state saved) exits with 128 + the signal number."""
    from ddpwm.training.checkpointing import TrainingInterrupted

    try:
        return fn(*args)
    except TrainingInterrupted as e:
        log.error("%s", e)
        sys.exit(128 + int(e.signum))


def resume_checkpoint(cfg: DictConfig) -> tuple[str | None, dict | None]:
    """The checkpoint ``ckpt_path`` names (``last`` = this stage's ``last.ckpt``), checked to be a readable
    checkpoint of this stage, and its progress (epoch, step) -> ``(path, progress)``; ``(None, None)`` if unset."""
    from ddpwm.training.checkpointing import checkpoint_progress
    from ddpwm.checkpoints import CheckpointError, read_training_checkpoint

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
    from lightning.pytorch.callbacks import EarlyStopping

    ckpt_cb = trainer.checkpoint_callback
    best = getattr(ckpt_cb, "best_model_path", "") or None
    score = getattr(ckpt_cb, "best_model_score", None)
    stopped = [int(cb.stopped_epoch) for cb in trainer.callbacks if isinstance(cb, EarlyStopping) and cb.stopped_epoch]
    write_json_atomic(finished_marker(cfg.paths.output_dir), {
        "stage": cfg.stage.name, "epoch": int(trainer.current_epoch), "global_step": int(trainer.global_step),
        "limits": stage_limits(cfg), "should_stop": bool(trainer.should_stop),
        "early_stopped_epoch": stopped[0] if stopped else None,
        "best_checkpoint": Path(best).name if best else None,
        "best_score": None if score is None else float(score),
    })


def stage_limits(cfg: DictConfig) -> dict:
    return {k: cfg.trainer.get(k) for k in ("max_epochs", "max_steps", "min_epochs", "min_steps")}


def stage_finished(cfg: DictConfig) -> bool:
    """Whether this stage already ran to its end in its folder, under the same limits, and ``last.ckpt`` is that
    final state."""
    from ddpwm.training.checkpointing import checkpoint_progress
    from ddpwm.checkpoints import CheckpointError, read_training_checkpoint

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

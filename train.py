"""Train one stage of a world model, or the DDP-WM chain (the encoder is pretrained by ``pretrain.py``).

    python train.py stage=localizer | primary | lrm | dense | decoder     (env=pusht by default)
    python train.py stage=all                  # localizer -> primary -> lrm in one command
    python train.py stage=primary ckpt_path=last          # resume an interrupted stage in its run folder
    python train.py stage=all ckpt_path=last              # resume a chain: finished stages are skipped
    python train.py stage=all debug=smoke      # seconds on a fresh checkout; makes its own tiny dataset

Each stage writes to ``outputs/<experiment_name>/<stage>/`` (config.yaml, checkpoints/, logger runs); a stage
finds the previous one there unless ``init_from=PATH`` is given. The LightningModule of a stage is whatever its
``module._target_`` names, so a new stage is a new ``ddpwm/conf/stage/*.yaml`` and no change here. Fitting,
resuming and stopping on a signal are ``ddpwm.training.run`` (shared with ``pretrain.py``).
"""

from __future__ import annotations

import logging
from pathlib import Path

import hydra
from omegaconf import DictConfig, open_dict

from ddpwm.conf import config_dir
from ddpwm.training.run import exit_on_interrupt, fit, stage_finished

log = logging.getLogger("train")
train = fit  # one stage of a composed config (the tests and the planning fixtures call train.train)


def compose_stage(overrides: list[str], stage: str) -> DictConfig:
    """The config of ``stage`` under the same overrides (Hydra already initialised, or ``ddpwm/conf`` is used)."""
    from hydra.core.global_hydra import GlobalHydra

    overrides = [o for o in overrides if not o.lstrip("+~").startswith("stage=")] + [f"stage={stage}"]
    if GlobalHydra.instance().is_initialized():
        return hydra.compose(config_name="train", overrides=overrides)
    with hydra.initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        return hydra.compose(config_name="train", overrides=overrides)


def run(cfg: DictConfig, overrides: list[str]) -> dict[str, float]:
    """One stage, or each stage of ``stage.chain`` in turn, composed with the same overrides."""
    if not cfg.stage.get("chain"):
        return fit(cfg)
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
        stage_metrics = fit(stage_cfg)
        metrics.update({f"{stage}/{k}": v for k, v in stage_metrics.items()})
    return metrics


@hydra.main(version_base="1.3", config_path=str(config_dir()), config_name="train")
def main(cfg: DictConfig) -> float | None:
    from hydra.core.hydra_config import HydraConfig

    metrics = exit_on_interrupt(run, cfg, list(HydraConfig.get().overrides.task))
    log.info("Final metrics: %s", metrics)
    return metrics.get(cfg.get("optimized_metric")) if cfg.get("optimized_metric") else None


if __name__ == "__main__":
    main()

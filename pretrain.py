"""Pretrain the project's self-supervised ViT encoder on a task's frames and actions (no world model).

    python pretrain.py env=wall data.data_dir=DATASET     # -> outputs/wall/encoder/encoder.pt
    python pretrain.py experiment=wall_cpu                # -> outputs/wall_cpu/encoder/encoder.pt, where
                                                          #    train.py experiment=wall_cpu finds it
    python pretrain.py experiment=wall_cpu ckpt_path=last # resume an interrupted run in its folder
    python pretrain.py debug=smoke                        # seconds; makes its own tiny dataset

Writes ``outputs/<experiment_name>/encoder/``: ``encoder.pt`` (the frozen encoder, after every epoch, for
``encoder=ssl encoder.ckpt=...``), config.yaml, checkpoints/, logger runs. Settings: ``ddpwm/conf/pretrain.yaml``;
the objective: ``ddpwm.training.encoder_module``; measurements: docs/encoder.md. Fitting, resuming and stopping on
a signal are ``ddpwm.training.run``, as for ``train.py``.
"""

from __future__ import annotations

import logging

import hydra
from omegaconf import DictConfig

from ddpwm.conf import config_dir
from ddpwm.training.run import exit_on_interrupt, fit

log = logging.getLogger("pretrain")


@hydra.main(version_base="1.3", config_path=str(config_dir()), config_name="pretrain")
def main(cfg: DictConfig) -> float | None:
    metrics = exit_on_interrupt(fit, cfg)
    log.info("Final metrics: %s", metrics)
    return metrics.get(cfg.get("optimized_metric")) if cfg.get("optimized_metric") else None


if __name__ == "__main__":
    main()

"""Evaluate a world-model checkpoint by closed-loop MPC (CEM + the sparse MPC cost mask).

    python plan.py ckpt=PATH env=pusht episodes=50
    python plan.py ckpt=PATH env=wall planner=gradient
    python plan.py ckpt=PATH env=pusht dataset=DATA/pusht_val decoder_ckpt=DECODER.ckpt

Writes ``results.json`` (success rate or Chamfer distance with its spread, per-episode outcomes, decision times,
every setting) and ``videos/`` to the run folder (``outputs/plan/<env>/<time>``).

``episodes`` and ``step_budget`` are integers >= 1 or null (the task's default); ``dataset`` is read only by
goal_horizon tasks (Push-T) and is an error elsewhere. Both are checked before the checkpoint is read
(``ddpwm.planning.evaluate.resolve_run_settings``).
"""

from __future__ import annotations

import logging
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from ddpwm.conf import config_dir
from ddpwm.planning.evaluate import evaluate_checkpoint, summary

log = logging.getLogger("plan")


def plan(cfg: DictConfig, out_dir: str | Path) -> dict:
    """Run the evaluation of ``cfg`` into ``out_dir``; returns the results dict."""
    planner = hydra.utils.instantiate(cfg.planner)
    env = OmegaConf.to_container(cfg.env, resolve=True)
    results = evaluate_checkpoint(
        cfg.ckpt, env, planner, out_dir,
        episodes=cfg.episodes, seed=cfg.seed, step_budget=cfg.step_budget, n_exec=cfg.n_exec,
        history=cfg.history, alpha=cfg.alpha, cost_mask=OmegaConf.to_container(cfg.cost_mask),
        batch_episodes=cfg.batch_episodes, max_rollout_batch=cfg.max_rollout_batch,
        record_videos=cfg.record_videos, dataset=cfg.dataset, decoder_ckpt=cfg.decoder_ckpt,
        device=cfg.device, progress=cfg.progress,
    )
    log.info("%s: %s", env["name"], summary(results))
    log.info("results: %s", Path(out_dir) / "results.json")
    if results["videos"]:
        log.info("videos: %s", Path(out_dir) / "videos")
    return results


@hydra.main(version_base="1.3", config_path=str(config_dir()), config_name="plan")
def main(cfg: DictConfig) -> float:
    results = plan(cfg, HydraConfig.get().runtime.output_dir)
    return results["chamfer_mean"] if results["primary_metric"] == "chamfer" else results["success_rate"]


if __name__ == "__main__":
    main()

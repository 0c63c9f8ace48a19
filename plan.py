"""Evaluate a world-model checkpoint by closed-loop MPC (CEM + the sparse MPC cost mask).

    python plan.py ckpt=PATH                                   # the task and image size come from the checkpoint
    python plan.py ckpt=PATH eval.episodes=50 planner=gradient
    python plan.py ckpt=PATH env=pusht dataset=DATA/pusht_val decoder_ckpt=DECODER.ckpt
    python plan.py ckpt=PATH dataset=DATA/wall_val goal_horizon=5     # Wall goals replayed from held-out data

Writes ``results.json`` (success rate or Chamfer distance with its spread, per-episode outcomes, decision times,
every setting) and ``videos/`` to the run folder (``outputs/plan/<env>/<time>``). An interrupted run continues where
it stopped when the same command is run again into its folder (``hydra.run.dir=<the folder>``; ``resume``).

The evaluation's settings are the ``eval`` node (ddpwm/conf/eval/default.yaml, shared with the training callback).
Without ``env=`` the env config is ddpwm/conf/env/<task>.yaml of the checkpoint's task, rendering at its image size;
``env=<task>`` uses that config as it is (override its keys as ``env.kwargs.image_size=64``), and a task other
than the checkpoint's is an error. ``eval.episodes`` and ``eval.step_budget`` are integers >= 1 or null (the
task's default); ``dataset`` is read only by goal_horizon tasks (Push-T, or any task given
``goal_horizon=N``: goals replay N model steps of a held-out trajectory) and is an error elsewhere
(``ddpwm.planning.evaluate.resolve_run_settings``).
"""

from __future__ import annotations

import functools
import logging
import sys
from pathlib import Path
from typing import Any, Sequence

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf, open_dict

from ddpwm.conf import config_dir
from ddpwm.envs import ENV_IDS
from ddpwm.envs import env_id as resolve_env_id
from ddpwm.planning import evaluate
from ddpwm.planning.evaluate import evaluate_checkpoint, summary
from ddpwm.utils.results import append_record

log = logging.getLogger("plan")
CONF = config_dir()
TASKS = {v: k for k, v in ENV_IDS.items()}  # gymnasium id -> task name (ddpwm/conf/env/<name>.yaml)

#: plan.py keys that moved: old -> new. ``history`` is the old name of the plan-time frame count, which clashed
#: with the training option ``history: all``.
RENAMED = {"history": "eval.context_frames", "eval.history": "eval.context_frames",
           **{k: f"eval.{k}" for k in ("episodes", "seed", "step_budget", "n_exec", "alpha", "cost_mask",
                                         "batch_episodes", "max_rollout_batch", "record_videos", "progress")}}


def renamed(keys: Sequence[str]) -> str | None:
    """The message for the first old key among ``keys`` (overrides like ``history=2``, or config keys), naming
    its new name; None when there is none."""
    for raw in keys:
        key = raw.split("=", 1)[0].lstrip("+~")
        old = next((k for k in RENAMED if key == k or key.startswith(k + ".")), None)
        if old is None:
            continue
        new = RENAMED[old] + key[len(old):]
        if old.endswith("history"):
            return (f"plan.py: {key} was renamed {new} (the observed frames given to the model at plan time; "
                    f"'history' is the training option history: all | last)")
        return f"plan.py: {key} is now {new} (the evaluation settings are the eval node, ddpwm/conf/eval/default.yaml)"
    return None


@functools.lru_cache(maxsize=4)
def checkpoint_data(ckpt: str) -> dict[str, Any]:
    """The checkpoint's data settings (``hyper_parameters.data``: env_id, image_size, frameskip, ...)."""
    from ddpwm.checkpoints import read_checkpoint

    return dict(read_checkpoint(ckpt, what="ckpt=")["hyper_parameters"]["data"])


def checkpoint_env(ckpt: str) -> dict[str, Any]:
    """ddpwm/conf/env/<task>.yaml of the checkpoint's task, rendering at the checkpoint's image size."""
    data = checkpoint_data(str(ckpt))
    name = TASKS[resolve_env_id(str(data["env_id"]))]
    env = OmegaConf.to_container(OmegaConf.load(CONF / "env" / f"{name}.yaml"), resolve=True)
    env["kwargs"] = {**(env.get("kwargs") or {}), "image_size": int(data["image_size"])}
    return env


def _plan_task(env_name: str | None, ckpt: str) -> str:
    """The run folder's task name: ``env.name``, else the checkpoint's (an unreadable one is reported by plan)."""
    if env_name:
        return env_name
    try:
        return TASKS[resolve_env_id(str(checkpoint_data(str(ckpt))["env_id"]))]
    except Exception:  # noqa: BLE001 - plan() raises the real error with its message
        return "unknown"


OmegaConf.register_new_resolver("plan_task", _plan_task, replace=True)


def plan(cfg: DictConfig, out_dir: str | Path) -> dict:
    """Run the evaluation of ``cfg`` into ``out_dir``; returns the results dict."""
    message = renamed(list(cfg.keys()) + [f"eval.{k}" for k in cfg.eval.keys()])
    if message:
        raise ValueError(message)
    if cfg.get("record") and not cfg.get("record_setting"):
        raise ValueError(f"record={cfg.record} needs record_setting=<name>: the evaluation protocol the row belongs "
                         f"to (e.g. record_setting=demo; the names are defined in docs/reproduction.md)")
    eval_cfg = hydra.utils.instantiate(cfg.eval)
    if cfg.get("env") is None:
        with open_dict(cfg):
            cfg.env = checkpoint_env(cfg.ckpt)
        log.info("env=%s (%s px) from the checkpoint", cfg.env.name, cfg.env.kwargs.image_size)
    if cfg.get("goal_horizon") is not None:  # goals from dataset= segments of this many model steps
        with open_dict(cfg):
            cfg.env.goal_horizon = int(cfg.goal_horizon)
    planner = hydra.utils.instantiate(cfg.planner)
    env = OmegaConf.to_container(cfg.env, resolve=True)
    results = evaluate_checkpoint(cfg.ckpt, env, planner, out_dir, eval_cfg, dataset=cfg.dataset,
                                  action_prior=cfg.get("action_prior"),
                                  prior_neighbours=cfg.get("action_prior_neighbours"),
                                  decoder_ckpt=cfg.decoder_ckpt, device=cfg.device, resume=cfg.get("resume", True))
    log.info("%s: %s", env["name"], summary(results))
    log.info("results: %s", Path(out_dir) / "results.json")
    if cfg.get("record"):
        append_record(cfg.record, "planning", evaluate.results_record(
            env["name"], results, setting=cfg.record_setting, seed=cfg.get("record_seed"),
            variant=cfg.get("record_variant")))
        log.info("record: %s", cfg.record)
    if results["videos"]:
        log.info("videos: %s", Path(out_dir) / "videos")
    return results


@hydra.main(version_base="1.3", config_path=str(config_dir()), config_name="plan")
def main(cfg: DictConfig) -> float:
    results = plan(cfg, HydraConfig.get().runtime.output_dir)
    return results["chamfer_mean"] if results["primary_metric"] == "chamfer" else results["success_rate"]


if __name__ == "__main__":
    if message := renamed([a for a in sys.argv[1:] if "=" in a and not a.startswith("-")]):
        sys.exit(message)  # before Hydra, whose own error would only say the key is not in the config
    main()

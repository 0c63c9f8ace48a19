"""Evaluate a world-model checkpoint by closed-loop MPC and write ``results.json`` (what plan.py runs).

The checkpoint alone rebuilds the model (``ddpwm.checkpoints.load_world_model``); it is checked against
the requested task before any episode runs, so a checkpoint of another task or action size fails with a message
naming both.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch

from ddpwm.envs import env_id as resolve_env_id
from ddpwm.planning.config import EvalConfig, check_count
from ddpwm.planning.evaluator import MPCEvaluator
from ddpwm.planning.prior import ActionPrior
from ddpwm.planning.progress import to_json
from ddpwm.planning.sparsity import SparsityMeter
from ddpwm.utils.io import file_sha256, write_text_atomic

log = logging.getLogger(__name__)


def check_checkpoint_env(ckpt: str | Path, data: Mapping[str, Any], env: Mapping[str, Any]) -> None:
    """Refuse a checkpoint whose task, action size or proprio size differs from the requested env config."""
    want_id = resolve_env_id(env["id"])
    have_id = resolve_env_id(str(data.get("env_id")))
    if have_id != want_id:
        raise ValueError(
            f"checkpoint {ckpt} was trained on {have_id}, but env={env['name']} ({want_id}) was requested: "
            f"leave env= out (the task then comes from the checkpoint), plan with "
            f"env={Path(have_id).name.split('-')[0].lower()}, or give a checkpoint of that task"
        )
    fs = int(data["frameskip"])
    expected = fs * int(env["action_dim"])
    if int(data["action_dim"]) != expected:
        raise ValueError(
            f"checkpoint {ckpt} has model-step action_dim {data['action_dim']}, but {env['name']} with its frameskip "
            f"{fs} needs {fs} x {env['action_dim']} = {expected}"
        )
    if int(data["proprio_dim"]) != int(env["proprio_dim"]):
        raise ValueError(f"checkpoint {ckpt} has proprio_dim {data['proprio_dim']}, {env['name']} has {env['proprio_dim']}")


def decoder_fn(decoder: torch.nn.Module):
    """A pixel ``Decoder`` as the evaluator's decoder: z (B, T, ...) -> uint8 images (B, T, 3, H, W)."""
    from ddpwm.models.decoder import to_uint8

    def decode(z: dict[str, torch.Tensor]) -> torch.Tensor:
        v = z["visual"]  # (B, T, N, Dv)
        return to_uint8(decoder(v.flatten(0, 1))).unflatten(0, v.shape[:2])

    return decode


def resolve_run_settings(env: Mapping[str, Any], config: EvalConfig, dataset: Any = None) -> dict[str, Any]:
    """plan.py's ``eval`` settings and ``dataset`` checked against the task, before any model loads.

    ``null`` (None) ``eval.episodes``, ``eval.step_budget`` and ``eval.alpha`` mean the task's defaults:
    ``env.eval_episodes`` episodes (50 where the env config has none), ``env.planner.step_budget`` env steps and
    ``env.planner.alpha``. 0, negative or non-integer counts raise ``ValueError`` naming the setting, the value
    and the allowed range (they are never read as "unset").

    ``dataset`` (held-out trajectories) is read only by tasks whose goals replay a trajectory segment (an env
    config with ``goal_horizon``, i.e. Push-T). For those it is opened here: a path that is not a dataset
    folder raises ``FileNotFoundError`` (missing, no ``*.mcap`` shards) or ``NotADirectoryError`` (a file), a
    dataset of another task ``ValueError``, each naming ``dataset=`` and the path. For the other tasks (goals from
    ``env.sample_start_goal``) a given dataset would go unused, so it raises ``ValueError`` saying so: whoever
    passes one expects their goals to come from it, and they would not.

    Returns ``{"config": the EvalConfig with the task's defaults filled in and checked, "dataset": a
    TrajectoryDataset or None}``.
    """
    default_episodes = 50 if env.get("eval_episodes") is None else env["eval_episodes"]
    planner = env.get("planner") or {}
    default_budget = planner.get("step_budget")
    if default_budget is None and config.step_budget is None:
        raise ValueError(f"env={env.get('name')} config has no planner.step_budget: set eval.step_budget=N")
    episodes = check_count("eval.episodes", default_episodes if config.episodes is None else config.episodes,
                           null_means=f"the task's default (env.eval_episodes = {default_episodes})")
    step_budget = check_count("eval.step_budget", default_budget if config.step_budget is None else config.step_budget,
                              null_means=f"the task's default (env.planner.step_budget = {default_budget})")
    alpha = planner.get("alpha") if config.alpha is None else config.alpha
    if alpha is None:
        raise ValueError(f"env={env.get('name')} config has no planner.alpha: set eval.alpha=X")
    resolved = {
        "config": config.replace(episodes=episodes, step_budget=step_budget, alpha=float(alpha)).checked("eval."),
        "dataset": None,
    }
    if dataset is None or dataset == "":
        return resolved
    path = Path(str(dataset)).expanduser()
    if not env.get("goal_horizon"):
        missing = "" if path.exists() else " (and that path does not exist)"
        raise ValueError(
            f"dataset={dataset} was given{missing}, but env={env.get('name')} does not use a dataset: its goals come "
            f"from env.sample_start_goal (its config has goal_horizon: null); only goal_horizon tasks (pusht) replay "
            f"held-out trajectories for their goals. Drop dataset= for this task, or give goal_horizon=N (plan.py) to "
            f"replay N model steps of its trajectories"
        )
    from ddpwm.data import TrajectoryDataset

    if path.is_file():
        raise NotADirectoryError(f"dataset={dataset}: {path} is a file, not a dataset folder (expected a folder of "
                                 f"*.mcap shards)")
    try:
        ds = TrajectoryDataset(path)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"dataset={dataset}: {e} (expected a folder of *.mcap shards, e.g. written by "
                                f"python -m ddpwm.data.collect env={env.get('name')} output_dir=...)") from None
    ds_env = resolve_env_id(str(ds.meta.get("env_id")))
    if ds_env != resolve_env_id(env["id"]):
        raise ValueError(f"dataset={dataset} holds {ds_env} episodes, but env={env['name']} was requested")
    resolved["dataset"] = ds
    return resolved


def evaluate_checkpoint(
    ckpt: str | Path,
    env: Mapping[str, Any],
    planner: Any,
    out_dir: str | Path,
    config: EvalConfig,
    *,
    dataset: str | Path | None = None,
    action_prior: str | Path | None = None,
    prior_neighbours: int | None = None,
    decoder_ckpt: str | Path | None = None,
    device: str = "cpu",
    resume: bool = True,
) -> dict[str, Any]:
    """Plan ``config.episodes`` seeded episodes of ``env`` (a ``ddpwm/conf/env`` mapping) with the checkpoint's model.

    Unset (None) ``episodes``, ``step_budget`` and ``alpha`` of ``config`` come from the env config
    (:func:`resolve_run_settings`, which also checks them and ``dataset`` before the checkpoint is read).
    Writes ``out_dir/results.json`` and ``out_dir/videos/*.mp4``; returns the results dict. An interrupted run
    resumes from ``out_dir/progress.json`` when it is run again into the same folder with the same checkpoint
    (its sha256), goals, decoder and settings (``ddpwm.planning.progress``; ``resume=False`` starts over).

    ``action_prior``: a dataset folder (the training data, never the goals') whose action sequences the planner
    draws ``planner.prior_fraction`` of its candidates from, at each decision from the ``prior_neighbours`` whose
    start frames are nearest the observed one (None: all; :func:`load_action_prior`).
    """
    from ddpwm.checkpoints import checkpoint_file, load_decoder, load_world_model

    run = resolve_run_settings(env, config, dataset)
    model, meta = load_world_model(ckpt, map_location=device)
    data = meta["data"]
    check_checkpoint_env(ckpt, data, env)
    if not meta.get("stats"):
        raise ValueError(f"checkpoint {ckpt} has no normalisation stats (hyper_parameters.stats); it cannot plan")
    prior = load_action_prior(planner, action_prior, meta["stats"], int(data["frameskip"]), env,
                              goals=dataset if run["dataset"] is not None else None, neighbours=prior_neighbours)
    decoder = None
    if decoder_ckpt:
        dec, dec_meta = load_decoder(decoder_ckpt, map_location=device)
        if dec_meta["encoder"].get("cache_key") != meta["encoder"].get("cache_key"):
            raise ValueError(
                f"decoder {decoder_ckpt} was trained on encoder {dec_meta['encoder'].get('name')!r}, the world model on "
                f"{meta['encoder'].get('name')!r}: their features differ"
            )
        decoder = decoder_fn(dec)
    ds = None
    goal_steps = None
    if env.get("goal_horizon"):
        goal_steps = int(data["frameskip"]) * int(env["goal_horizon"])
        ds = run["dataset"]
        if ds is None:
            log.warning("%s goals come from held-out trajectories (dataset=PATH); none given: using "
                        "env.sample_start_goal instead", env["name"])
    evaluator = MPCEvaluator(
        env["id"], planner, meta["stats"], int(data["frameskip"]), run["config"],
        env_kwargs=dict(env.get("kwargs") or {}), dataset=ds, goal_steps=goal_steps if ds is not None else None,
        decoder=decoder, device=device, action_prior=prior,
    )
    model = evaluator.planning_model(model)  # the copy it plans with (eval.dtype): the meter hooks that one
    key = {"checkpoint": str(Path(ckpt).resolve()), "checkpoint_sha256": file_sha256(checkpoint_file(ckpt)),
           "encoder_cache_key": meta["encoder"].get("cache_key"),
           "goal_dataset": str(Path(dataset).resolve()) if ds is not None else None,
           "decoder_checkpoint": str(Path(decoder_ckpt).resolve()) if decoder_ckpt else None, "device": device}
    with SparsityMeter(model) as sparsity:
        out = evaluator.run(model, out_dir=out_dir, resume=resume, key=key, meters={"sparsity": sparsity})
    metrics = out["metrics"]
    results = {
        "primary_metric": "chamfer" if "chamfer_mean" in metrics else "success_rate",
        **metrics,
        "checkpoint": str(Path(ckpt).resolve()),
        "model_kind": meta["kind"],
        "stage": meta["stage"],
        "encoder": meta["encoder"].get("name"),
        "encoder_cache_key": meta["encoder"].get("cache_key"),
        "data": data,
        "decoder_checkpoint": str(decoder_ckpt) if decoder_ckpt else None,
        "goal_dataset": str(dataset) if ds is not None else None,
        "action_prior": prior.describe() if prior else None,
        "settings": out["settings"],
        "device": device,
        "torch_threads": torch.get_num_threads(),
        "decision_times": out["decision_times"],
        **sparsity.summary(),  # changed_mean (the records' k), k_mean, predictions; None for dense models
        "episodes_detail": out["episodes"],
        "videos": out["videos"],
    }
    write_text_atomic(Path(out_dir) / "results.json", json.dumps(results, indent=2, default=to_json) + "\n")
    return results


def load_action_prior(planner: Any, action_prior: str | Path | None, stats: Mapping[str, Any], frameskip: int,
                      env: Mapping[str, Any], goals: str | Path | None = None,
                      neighbours: int | None = None) -> ActionPrior | None:
    """The action sequences of the dataset folder ``action_prior`` for ``planner`` (``ddpwm.planning.prior``).

    Both or neither: a prior folder with ``planner.prior_fraction`` 0 (or a planner without one), or a fraction
    above 0 without a folder, raises ``ValueError`` naming the settings; so does the goals' own folder
    (``goals``) or a dataset of another task. ``neighbours``: each decision draws from the sequences whose start
    frames are the ``neighbours`` nearest its observed frame (None: from all). None when off.
    """
    from ddpwm.planning.normalize import Normalizer
    from ddpwm.planning.prior import action_library, check_prior_source

    fraction = float(getattr(planner, "prior_fraction", 0.0) or 0.0)
    if action_prior in (None, ""):
        if fraction > 0:
            raise ValueError(f"planner.prior_fraction={fraction} draws candidates from the data's action sequences: "
                             f"give their folder as action_prior=<the training data> (or planner.prior_fraction=0)")
        if neighbours is not None:
            raise ValueError(f"action_prior_neighbours={neighbours} needs action_prior=<the training data>")
        return None
    if fraction == 0:
        raise ValueError(f"action_prior={action_prior} was given, but planner.prior_fraction is 0 (or the planner "
                         f"{type(planner).__name__} draws no samples): set planner.prior_fraction, e.g. 0.5")
    check_prior_source(action_prior, goals)
    from ddpwm.data import TrajectoryDataset

    try:
        ds = TrajectoryDataset(Path(str(action_prior)).expanduser())
    except FileNotFoundError as e:
        raise FileNotFoundError(f"action_prior={action_prior}: {e} (expected a folder of *.mcap shards)") from None
    if resolve_env_id(str(ds.meta.get("env_id"))) != resolve_env_id(env["id"]):
        raise ValueError(f"action_prior={action_prior} holds {ds.meta.get('env_id')} episodes, but env={env['name']} "
                         f"is planned")
    library = action_library(ds, frameskip, planner.horizon, Normalizer.from_stats(stats), keys=neighbours is not None)
    ds.close()
    prior = dataclasses.replace(library, neighbours=neighbours, source=str(Path(str(action_prior)).resolve()))
    log.info("action prior: %d sequences of %d model steps from %s%s", len(prior.sequences), planner.horizon,
             action_prior, "" if neighbours is None else f", the {neighbours} nearest the observed frame")
    return prior


def planning_record(task: str, model: str, episodes: Sequence[Mapping[str, Any]], *, setting: str, chamfer: bool,
                    seed: int | None = None, decision_s: float | None = None, k: float | None = None,
                    variant: str | None = None) -> dict:
    """The ``docs/results/planning.json`` record (``ddpwm.utils.results``, table "planning") of an evaluation,
    what plan.py and ``ddpwm.analysis.oracle_plan`` (models ``oracle`` and ``nothing``) write.

    ``setting``: the name of the evaluation protocol the row belongs to (rows of one setting compare);
    ``episodes``: the evaluator's episode dicts (``success``, ``final`` = the env's ``eval_state``); ``chamfer``:
    the task's metric is the Chamfer distance (``successes`` is then null and ``final_distance`` the mean final
    Chamfer distance; else the mean final ``state_dist``); ``seed``: the training seed of the evaluated model;
    ``decision_s``: the mean batched decision time; ``k``: the mean number of patches the localizer flagged per
    predicted frame (``SparsityMeter``; null for models without one); ``variant``: the name of a change to the
    model's training or config against the setting's default (null: none), so that its row sits beside the default's.
    """
    finals = [e["final"].get("chamfer" if chamfer else "state_dist") for e in episodes]
    finals = [float(f) for f in finals if f is not None]
    return {
        "task": task, "setting": str(setting), "model": model, "variant": None if variant is None else str(variant),
        "seed": None if seed is None else int(seed),
        "episodes": len(episodes),
        "successes": None if chamfer else int(sum(bool(e["success"]) for e in episodes)),
        "final_distance": sum(finals) / len(finals) if finals else None,
        "decision_s": None if decision_s is None else float(decision_s),
        "k": None if k is None else float(k),
    }


def results_record(task: str, results: Mapping[str, Any], *, setting: str, seed: int | None = None,
                   variant: str | None = None) -> dict:
    """The planning record of an ``evaluate_checkpoint`` result (what plan.py's ``record=`` and ``ddpwm.demo
    --record`` write): its model kind and episodes, the mean batched decision time and, for a sparse model, the
    mean patches its localizer flagged."""
    return planning_record(task, results["model_kind"], results["episodes_detail"], setting=setting,
                           chamfer=results["primary_metric"] == "chamfer", seed=seed,
                           decision_s=results["decision_time_s"], k=results.get("changed_mean"), variant=variant)


def summary(results: Mapping[str, Any]) -> str:
    """One line: the primary metric with its spread, the budget, and the decision time."""
    n = int(results["episodes"])
    budget = results["settings"]["step_budget_env_steps"]
    if results["primary_metric"] == "chamfer":
        head = f"Chamfer distance {results['chamfer_mean']:.4f} +- {results['chamfer_std']:.4f} over {n} episodes"
    else:
        head = (f"success rate {results['success_rate']:.1%} +- {results['success_rate_stderr']:.1%} "
                f"(binomial s.e.) over {n} episodes")
    return (f"{head}, step budget {budget} env steps, {results['decision_time_s']:.2f} s per batched decision "
            f"({results['decision_time_per_episode_s']:.2f} s per episode)")

"""Does the planner's search or its cost limit it? One CEM decision against a known solution, true dynamics
or a trained world model's.

On data-goal tasks (Push-T's held-out segments, ``sample_instance``) the segment's own actions reach the goal by
construction. For each evaluation instance this scores, with the true simulator (``oracle_plan``'s
``SimulatorWorldModel``) and the very objective the planner optimises (``rollout_cost``: last-frame cost, the
cost mask with ``--cost encoder``):

- the reference: the segment's actions, as model-step actions;
- the zero env action at every step (``zero_action``): what staying put costs, the scale of the two above;
- one CEM plan per ``--cem SxI`` budget, from the start, a single open-loop decision of the goal horizon;

then executes each in the env and applies the task's success test to the final state. Reading it:

- the plan costs more than the reference and fails where the reference succeeds: the **search** is short
  (more samples or iterations, a better initial distribution would help);
- the plan costs less than the reference yet fails: the **cost** does not rank success (the encoder, or alpha);
- the reference itself fails: the env does not replay its own data (``set_state`` fidelity).

``--ckpt`` scores both with a trained world model instead of the simulator (``load_world_model``: its encoder,
the cost mask, the env's alpha), so the same rows say whether a trained model's planning fails in the search or in
the model: a plan the model finds cheaper than the reference that fails in the env is the model's error, exploited
by the search. The decision is made from the one observed start frame, as the closed loop's first decision is, so a
model of any history length is scored the way it plans its first step. Several ``--ckpt`` plan with their mean cost
(``ensemble_cost``): does a plan that fools one model also fool the others?

    python -m ddpwm.analysis.plan_search --env pusht --env-kwargs '{"image_size": 112}' --data DATA \\
        --goal-data HELD --cost state --episodes 10 --cem 100x5 300x10 --json OUT.json
    python -m ddpwm.analysis.plan_search --env pusht --env-kwargs '{"image_size": 112}' \\
        --goal-data HELD --ckpt LRM_CKPT --episodes 10 --cem 100x5 --json OUT.json

Writes one JSON (atomically): the settings, a row per instance and planner, and a summary per planner.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from typing import Any, Callable

import numpy as np
import torch

from ddpwm.analysis.oracle_plan import SimulatorWorldModel, env_settings
from ddpwm.data.split import dataset_stats
from ddpwm.models.encoders import build_encoder
from ddpwm.planning.cem import CEMPlanner
from ddpwm.planning.config import EvalConfig
from ddpwm.planning.cost import cost_mask
from ddpwm.planning.instances import Instance, make_env, sample_instance
from ddpwm.planning.normalize import Normalizer
from ddpwm.planning.rollout import PROPRIO_SPACES, ensemble_cost, rollout_cost
from ddpwm.utils.io import write_text_atomic

REFERENCE = "reference"
ZERO_ACTION = "zero_action"  # the zero env action at every step: what the start costs if nothing is done
DISTANCES = ("pos_dist", "agent_dist", "block_dist", "chamfer")  # summarised where the env reports them


def parse_budget(text: str) -> tuple[int, int]:
    """``"300x30"`` -> (samples, iterations); anything else is refused with the expected form."""
    m = re.fullmatch(r"(\d+)x(\d+)", text.strip())
    if not m or int(m[1]) < 2 or int(m[2]) < 1:
        raise ValueError(f"--cem {text!r}: expected SAMPLESxITERATIONS with samples >= 2, e.g. 300x30")
    return int(m[1]), int(m[2])


def reference_plan(inst: Instance, norm: Normalizer, frameskip: int, horizon: int) -> torch.Tensor:
    """The instance's reference env actions (horizon * frameskip, A) -> normalised model actions (horizon, Da)."""
    ref = inst.reference_actions
    if ref is None:
        raise ValueError(f"instance {inst.index} has no reference actions: plan_search needs data goals "
                         "(--goal-data, a held-out dataset whose segments are replayed)")
    if len(ref) != horizon * frameskip:
        raise ValueError(f"instance {inst.index}: {len(ref)} reference actions, expected horizon {horizon} x "
                         f"frameskip {frameskip} = {horizon * frameskip}")
    return torch.from_numpy(np.stack([norm.model_action(ref[t * frameskip:(t + 1) * frameskip])
                                      for t in range(horizon)]))  # (H, Da)


def execute(env: Any, inst: Instance, actions: torch.Tensor, norm: Normalizer, frameskip: int) -> dict[str, Any]:
    """Run normalised model actions (H, Da) open loop from the instance's start; the env's ``eval_state`` at the
    end (scalars only)."""
    env.reset(seed=inst.seed, options={"state": inst.start_state})
    low, high = env.action_space.low, env.action_space.high
    for step in norm.env_actions(actions, frameskip):  # (H, frameskip, A)
        for a in np.clip(step, low, high):
            env.step(a)
    ev = env.eval_state(inst.goal_state, env.get_state())
    return {k: (bool(v) if k == "success" else float(v)) for k, v in ev.items() if np.isscalar(v)}


def _encode(model: Any, norm: Normalizer, visual: np.ndarray, proprio: np.ndarray,
            state: np.ndarray) -> dict[str, torch.Tensor]:
    """One observation -> the model's z (T = 1); the simulator also keeps the true state it restores."""
    v = torch.as_tensor(np.ascontiguousarray(visual))[None, None].permute(0, 1, 4, 2, 3)  # (1, 1, 3, S, S)
    p = torch.as_tensor(norm.proprio(np.asarray(proprio)[None, None]))  # (1, 1, P)
    if not isinstance(model, SimulatorWorldModel):  # a trained world model: one observed frame, any history
        return model.encode(v, p)
    return model.encode(v, p, state=torch.as_tensor(np.asarray(state, dtype=np.float64))[None, None])


def search_gap(model: Any, env: Any, instances: list[Instance], norm: Normalizer, frameskip: int,
               budgets: list[tuple[int, int]], horizon: int = 5, alpha: float = 0.0,
               mask: Any = None, elite_frac: float = 0.1,
               on_rows: Callable[[list[dict[str, Any]]], None] | None = None,
               proprio_space: str = "embedding", proprio_dims: list[int] | None = None,
               noise_beta: float = 0.0) -> list[dict[str, Any]]:
    """One row per instance and planner (the reference first): its cost under the planner's objective and the
    env's verdict on executing it. ``model``: a ``SimulatorWorldModel``, a trained world model (planned from one
    frame), or a list of trained models sharing their action scaling (their mean cost, ``ensemble_cost``);
    ``mask``: a ``CostMask`` (its threshold and dilation), or None for no mask; ``proprio_space``, ``proprio_dims``:
    ``rollout_cost``'s; ``noise_beta``: the CEM's colored noise over env steps (``CEMPlanner.noise_beta``);
    ``on_rows``: called with the rows so far after each instance (the command writes its file then)."""
    rows = []
    for inst in instances:
        env.reset(seed=inst.seed, options={"state": inst.start_state})
        obs = env.observation()
        objectives, m = [], None
        for member in (model if isinstance(model, list) else [model]):
            z0 = _encode(member, norm, obs["visual"], obs["proprio"], inst.start_state)
            z_goal = _encode(member, norm, inst.goal_visual, inst.goal_proprio, inst.goal_state)
            if mask is not None and m is None:  # from the pixels: the same for every member
                grid = int(round(z0["visual"].shape[-2] ** 0.5))
                m = cost_mask(obs["visual"][None], inst.goal_visual[None], grid, mask.threshold, mask.dilation)
            objectives.append(rollout_cost(member, z0, z_goal, m, alpha, mask_norm=getattr(mask, "norm", "masked"),
                                           proprio_space=proprio_space, proprio_dims=proprio_dims))
        objective = ensemble_cost(objectives)
        ref = reference_plan(inst, norm, frameskip, horizon)
        zero = torch.from_numpy(np.stack([norm.model_action(np.zeros_like(inst.reference_actions[:frameskip]))
                                          for _ in range(horizon)]))  # (H, Da): the zero env action throughout
        plans = [(REFERENCE, ref, 0.0), (ZERO_ACTION, zero.to(ref.dtype), 0.0)]
        for samples, iterations in budgets:
            planner = CEMPlanner(horizon=horizon, num_samples=samples, num_elites=max(1, round(samples * elite_frac)),
                                 iterations=iterations, noise_beta=noise_beta, noise_substeps=frameskip)
            t0 = time.perf_counter()
            res = planner.plan(objective, 1, ref.shape[-1], generator=[torch.Generator().manual_seed(inst.seed)])
            plans.append((f"cem{samples}x{iterations}", res.actions[0], time.perf_counter() - t0))
        costs = objective(torch.stack([a for _, a, _ in plans])[None])[0]  # (len(plans),)
        ref_cost = float(costs[0])
        for (name, actions, seconds), c in zip(plans, costs.tolist()):
            rows.append({"index": inst.index, "seed": inst.seed, "planner": name, "cost": c,
                         "cost_over_reference": c - ref_cost, "seconds": round(seconds, 2),
                         **execute(env, inst, actions, norm, frameskip)})
        if on_rows:
            on_rows(rows)
    return rows


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per planner: successes, the median cost, and how often it is costlier than the reference (search short)
    or cheaper yet failing where the reference succeeds (cost misranks)."""
    ref = {r["index"]: r for r in rows if r["planner"] == REFERENCE}
    out = []
    for name in dict.fromkeys(r["planner"] for r in rows):
        rs = [r for r in rows if r["planner"] == name]
        out.append({
            "planner": name, "episodes": len(rs), "successes": sum(r["success"] for r in rs),
            "median_cost": float(np.median([r["cost"] for r in rs])),
            "costlier_than_reference": sum(r["cost_over_reference"] > 0 for r in rs),
            "cheaper_but_failed": sum(r["cost_over_reference"] <= 0 and not r["success"]
                                      and ref[r["index"]]["success"] for r in rs),
            "seconds_mean": float(np.mean([r["seconds"] for r in rs])),
            # the env's distances to the goal at the end (e.g. Push-T's agent_dist and block_dist), median
            **{f"median_{k}": float(np.median([r[k] for r in rs])) for k in DISTANCES if all(k in r for r in rs)},
        })
    return out


def trained_model(ckpt: str) -> tuple[Any, dict[str, Any], int]:
    """A plannable checkpoint with its encoder attached, its action/proprio statistics and its history length
    (the decision is made from one observed frame whatever the history, as the closed loop's first one)."""
    from ddpwm.checkpoints import load_world_model

    model, meta = load_world_model(ckpt)
    return model, meta["stats"], int(meta["model"].get("num_hist", 1))


def trained_ensemble(ckpts: list[str], error: Callable[[str], Any]) -> tuple[list[Any], dict[str, Any], list[int]]:
    """One checkpoint, or several planned with their mean cost: refused unless they share the first one's action and
    proprio statistics (the same normalised action must mean the same env action to every member)."""
    loaded = [trained_model(c) for c in ckpts]
    stats = loaded[0][1]
    for ckpt, (_, other, _) in zip(ckpts[1:], loaded[1:]):
        for key, value in stats.items():
            if not np.allclose(np.asarray(other.get(key, np.nan), dtype=float), np.asarray(value, dtype=float)):
                error(f"--ckpt {ckpt}: its {key} {other.get(key)} differs from {ckpts[0]}'s {value}; an ensemble's "
                      f"members must be trained on the same action/proprio statistics")
    return [m for m, _, _ in loaded], stats, [h for _, _, h in loaded]


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(prog="python -m ddpwm.analysis.plan_search", description=__doc__.split("\n")[0])
    p.add_argument("--env", default="pusht")
    p.add_argument("--env-kwargs", default="{}", help="JSON, e.g. '{\"image_size\": 112}'")
    p.add_argument("--data", default=None,
                   help="training dataset folder: the action/proprio scaling (with --ckpt: the checkpoint's own)")
    p.add_argument("--goal-data", required=True, help="held-out dataset whose segments give the goals")
    p.add_argument("--goal-horizon", type=int, default=5, help="model steps of a goal segment = the plan's horizon")
    p.add_argument("--cost", default="state", choices=["state", "encoder"])
    p.add_argument("--ckpt", nargs="+", default=None,
                   help="a trained world model's checkpoint (lrm, primary or dense; any history: planned from the "
                        "one observed start frame, as the closed loop's first decision), or several planned with "
                        "their mean cost, instead of the "
                        "simulator, with its own encoder's cost and scaling (--cost and --data are not used)")
    p.add_argument("--encoder", default=None, help="JSON encoder config, required for --cost encoder")
    p.add_argument("--alpha", type=float, default=None, help="proprio weight (--cost encoder; default the env's)")
    p.add_argument("--no-mask", action="store_true", help="--cost encoder without the Eq. 4 cost mask")
    p.add_argument("--proprio-space", default="embedding", choices=PROPRIO_SPACES,
                   help="with --ckpt: the proprio term between the model's embeddings or the z-scored proprio "
                        "(rollout_cost); the simulator's is z-scored either way")
    p.add_argument("--proprio-dims", type=int, nargs="+", default=None,
                   help="the z-scored proprio components of the proprio term (eval.proprio_dims; default all)")
    p.add_argument("--noise-beta", type=float, default=0.0,
                   help="CEM's colored noise over env steps (CEMPlanner.noise_beta; 0 = white)")
    p.add_argument("--cem", nargs="+", default=["100x5", "300x10"], help="SAMPLESxITERATIONS budgets")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=EvalConfig.default().seed)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", required=True, help="output file")
    args = p.parse_args(argv)
    try:
        budgets = [parse_budget(b) for b in args.cem]
    except ValueError as e:
        p.error(str(e))
    if args.cost == "encoder" and not args.encoder and not args.ckpt:
        p.error("--cost encoder needs --encoder JSON")
    if args.ckpt and args.encoder:
        p.error("--ckpt plans with the checkpoint's own encoder's cost: drop --encoder")
    if not args.ckpt and not args.data:
        p.error("--data (the training dataset: the action/proprio scaling) is required without --ckpt")
    torch.set_num_threads(args.threads)
    env_kwargs, frameskip, env_alpha = env_settings(args.env, args.env_kwargs)
    if args.ckpt:  # a trained model plans with its own encoder's cost
        args.cost = "encoder"
    alpha = 0.0 if args.cost == "state" else (env_alpha if args.alpha is None else args.alpha)
    model_history = dynamics = None
    if args.ckpt:  # one model, or several planned with their mean cost
        models, stats, histories = trained_ensemble(args.ckpt, p.error)
        one = len(models) == 1
        model, model_history = (models[0], histories[0]) if one else (models, histories)
        dynamics = args.ckpt[0] if one else list(args.ckpt)
    else:
        stats = dataset_stats(args.data)
        encoder = build_encoder(json.loads(args.encoder)).eval() if args.cost == "encoder" else None
        model = SimulatorWorldModel(args.env, env_kwargs, stats, frameskip, encoder, cost=args.cost)
    norm = Normalizer.from_stats(stats)

    from ddpwm.data import TrajectoryDataset

    goal_ds = TrajectoryDataset(args.goal_data)
    env = make_env(args.env, env_kwargs)
    instances = [sample_instance(env, i, args.seed, goal_ds, frameskip * args.goal_horizon)
                 for i in range(args.episodes)]
    mask = None if args.cost == "state" or args.no_mask else EvalConfig.default().cost_mask
    t0 = time.perf_counter()
    head = {"command": "python -m ddpwm.analysis.plan_search " + " ".join(sys.argv[1:] if argv is None else argv),
            "settings": {"env": args.env, "env_kwargs": env_kwargs, "cost": args.cost, "alpha": alpha,
                         "mask": mask is not None, "goal_horizon": args.goal_horizon, "seed": args.seed,
                         "episodes": args.episodes, "cem": args.cem, "data": args.data, "goal_data": args.goal_data,
                         "dynamics": dynamics or "simulator", "proprio_space": args.proprio_space,
                         "proprio_dims": args.proprio_dims, "noise_beta": args.noise_beta,
                         "model_history": model_history, "observed_frames": 1}}

    def save(rows: list[dict[str, Any]]) -> dict:
        out = {**head, "summary": summarise(rows), "rows": rows, "wall_s": round(time.perf_counter() - t0, 1)}
        write_text_atomic(args.json, json.dumps(out, indent=1) + "\n")
        return out

    out = save(search_gap(model, env, instances, norm, frameskip, budgets, args.goal_horizon, alpha, mask,
                          on_rows=save, proprio_space=args.proprio_space, proprio_dims=args.proprio_dims,
                          noise_beta=args.noise_beta))
    for s in out["summary"]:
        print(json.dumps(s), flush=True)
    return out


if __name__ == "__main__":
    main()

"""Planning with the true dynamics and an encoder's cost: the success a perfect world model would reach.

    python -m ddpwm.analysis.oracle_plan --env wall --encoder '{"kind": "ssl", "ckpt": "encoder.pt", "image_size": 64}' \
        --data DATASET --episodes 10 --samples 100 --iterations 5 --step-budget 50 --out outputs/oracle_plan

A learned world model that fails to plan fails for one of two reasons: its predictions are wrong, or the
planning cost -- MSE between the encoder's patch tokens of the predicted last frame and of the goal -- does not
lead the planner to the goal even when the predictions are exact. This command isolates the second: it runs the
same closed-loop CEM MPC (``MPCEvaluator``, same seeds, cost mask, step budget) with a "world model" whose
rollout steps copies of the simulator and encodes the frames it renders. Its success rate is the ceiling of any
world model trained on that encoder with that planner budget; ``--cost state`` replaces the encoder cost by the
true state MSE (the ceiling of the planner budget alone). ``--cost nothing`` is the floor: no action at all, each
episode scored at its start state against its goal (same instances and seeds), which is what a model must beat on
Rope and Granular.

The model is privileged: it implements the evaluator's ``observe(infos)`` hook, so ``MPCEvaluator`` hands it
the env's info dict (the simulator state) of each frame it encodes, and it works on every task whose env has
``set_state`` (Push-T's block pose is not in its proprio). Called without states (by hand), it rebuilds them
from proprio where that fixes the state (Wall with its fixed layout, PointMaze). ``--cost state`` scores ``state_features`` (positions; Push-T adds the T's angle). Writes
``<out>/<name>/results.json`` per setting and ``<out>/summary.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ddpwm.data.split import dataset_stats
from ddpwm.envs import env_id as resolve_env_id
from ddpwm.models.encoders import build_encoder
from ddpwm.planning.cem import CEMPlanner
from ddpwm.planning.config import EvalConfig
from ddpwm.planning.evaluate import load_action_prior, planning_record
from ddpwm.planning.evaluator import MPCEvaluator
from ddpwm.planning.instances import make_env, sample_instance
from ddpwm.planning.normalize import Normalizer
from ddpwm.utils.io import write_text_atomic
from ddpwm.utils.results import append_record

#: the planning-results model name of each --cost (--cost state: the oracle row of variant "state-cost", the
#: planner's own ceiling: true dynamics and the true state's cost, no encoder, hence no seed)
RECORDED = {"encoder": "oracle", "state": "oracle", "nothing": "nothing"}
STATE_COST_VARIANT = "state-cost"


def state_from_proprio(env_name: str, env: Any) -> Callable[[np.ndarray], np.ndarray]:
    """The function raw proprio -> full simulator state for the tasks where one exists, else a clear error."""
    name = env.name
    if name == "wall":
        if getattr(env, "random_wall", False):
            raise ValueError("oracle_plan: Wall with random_wall=True has a layout the proprio does not carry")
        layout = tuple(float(v) for v in env.layout)
        return lambda p: np.array([p[0], p[1], *layout], dtype=np.float64)
    if name == "pointmaze":
        return lambda p: np.asarray(p, dtype=np.float64)
    raise ValueError(f"oracle_plan: env {env_name!r} ({name}): its proprio does not fix the simulator state "
                     "(rebuilt only for wall, pointmaze); pass state= (MPCEvaluator does, through observe)")


def state_features(env_name: str, states: np.ndarray) -> np.ndarray:
    """(..., state_dim) simulator states -> (..., F) the features ``--cost state`` compares by MSE.

    Wall, PointMaze: the agent's position. Push-T: agent and T positions plus the T's angle as a point on a circle
    of radius SUCCESS_POS / SUCCESS_ANGLE (world units per radian), so the success thresholds (20 units, pi/9)
    weigh alike and the angle does not jump at 2 pi.
    """
    if env_name in ("wall", "pointmaze"):
        return states[..., :2]
    if env_name == "pusht":
        from ddpwm.envs.pusht import SUCCESS_ANGLE, SUCCESS_POS

        r = SUCCESS_POS / SUCCESS_ANGLE
        ang = states[..., 4:5]
        return np.concatenate([states[..., :4], r * np.cos(ang), r * np.sin(ang)], axis=-1)
    raise ValueError(f"oracle_plan: no state cost for env {env_name!r} (wall, pointmaze, pusht)")


class SimulatorWorldModel:
    """The ``WorldModel`` interface over the true simulator, scored in an encoder's token space.

    ``encode`` keeps the frames' simulator states beside the tokens: those of ``state=``, else those ``observe``
    was just given (``MPCEvaluator`` calls it with the frames' env infos before each ``encode``), else rebuilt
    from proprio. ``rollout`` sets an env copy to each row's state, executes the de-normalised, clipped actions
    and encodes the rendered frame of every model step (``cost="state"``: a single token holding
    ``state_features``, so the goal cost is their MSE).
    """

    kind = "simulator"

    def __init__(self, env_id: str, env_kwargs: dict, stats: dict, frameskip: int, encoder: torch.nn.Module | None,
                 cost: str = "encoder", batch: int = 256) -> None:
        if cost not in ("encoder", "state"):
            raise ValueError(f"cost must be 'encoder' or 'state', got {cost!r}")
        if cost == "encoder" and encoder is None:
            raise ValueError("cost='encoder' needs an encoder")
        self.env = make_env(env_id, env_kwargs)
        self.env_name = self.env.name
        if cost == "state":
            state_features(self.env_name, np.zeros(self.env.state_dim))  # fails early on a task without one
        try:
            self.state_of: Callable[[np.ndarray], np.ndarray] | None = state_from_proprio(env_id, self.env)
        except ValueError:
            self.state_of = None  # states must come with encode(..., state=)
        if cost == "state":  # no images needed: skip rendering (dynamics are untouched)
            self.env.observation = lambda: None
        self.norm = Normalizer.from_stats(stats)
        self.frameskip, self.encoder, self.cost, self.batch = frameskip, encoder, cost, batch
        self.action_dim = frameskip * self.env.action_dim
        self.proprio_dim = self.env.proprio_dim
        self.num_hist = 1
        self.sim_seconds = 0.0
        self.encode_seconds = 0.0
        self._observed: np.ndarray | None = None  # (B, T, state_dim) of the frames the next encode gets

    def observe(self, infos: list[list[dict]]) -> None:
        """The evaluator's hook: the env info dicts (B lists of T) of the frames the next ``encode`` call gets."""
        self._observed = np.array([[np.asarray(i["state"], dtype=np.float64) for i in frames] for frames in infos])

    @torch.no_grad()
    def _tokens(self, images: np.ndarray) -> torch.Tensor:
        """(M, S, S, 3) uint8 -> (M, N, D) encoder tokens, in chunks."""
        t0 = time.perf_counter()
        x = torch.as_tensor(images).permute(0, 3, 1, 2)  # (M, 3, S, S)
        out = torch.cat([self.encoder(x[i : i + self.batch]).float() for i in range(0, len(x), self.batch)])
        self.encode_seconds += time.perf_counter() - t0
        return out

    def _pos_token(self, states: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(state_features(self.env_name, states)[..., None, :], dtype=torch.float32)  # (..., 1, F)

    def encode(self, visual: torch.Tensor, proprio: torch.Tensor,
               state: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """(B, T, 3, S, S) frames, (B, T, P) normalised proprio, optional (B, T, state_dim) states -> z."""
        B, T = visual.shape[:2]
        observed, self._observed = self._observed, None
        if state is None and observed is not None:
            if observed.shape[:2] != (B, T):
                raise ValueError(f"observe got the states of {observed.shape[:2]} frames, encode {(B, T)}")
            state = observed
        if state is not None:
            states = np.asarray(state, dtype=np.float64).reshape(B, T, -1)  # (B, T, state_dim)
        elif self.state_of is None:
            state_from_proprio(self.env_name, self.env)  # raises the error that says why
        else:
            raw = proprio.double().numpy() * self.norm.proprio_std + self.norm.proprio_mean  # (B, T, P)
            states = np.apply_along_axis(self.state_of, -1, raw)  # (B, T, state_dim)
        if self.cost == "state":
            vis = self._pos_token(states)
        else:
            imgs = visual.permute(0, 1, 3, 4, 2).reshape(B * T, *visual.shape[3:], 3).numpy()  # (B*T, S, S, 3)
            vis = self._tokens(imgs).unflatten(0, (B, T))
        return {"visual": vis, "proprio": proprio.float(), "state": torch.as_tensor(states)}

    def rollout(self, z0: dict, actions: torch.Tensor, hist_actions: torch.Tensor | None = None) -> dict:
        t0 = time.perf_counter()
        M, H, _ = actions.shape
        env_actions = np.clip(self.norm.env_actions(actions, self.frameskip), self.env.action_space.low,
                              self.env.action_space.high)  # (M, H, frameskip, A)
        start = z0["state"][:, -1].numpy()  # (M, state_dim)
        states = np.empty((M, H, start.shape[1]), np.float64)
        pro = np.empty((M, H, self.proprio_dim), np.float32)
        imgs = None
        for m in range(M):
            self.env.set_state(start[m])
            for t in range(H):
                for a in env_actions[m, t]:
                    self.env.step(a)
                states[m, t] = self.env.get_state()
                pro[m, t] = self.norm.proprio(self.env.proprio())
                if self.cost == "encoder":
                    img = self.env.render()
                    if imgs is None:
                        imgs = np.empty((M, H, *img.shape), np.uint8)
                    imgs[m, t] = img
        self.sim_seconds += time.perf_counter() - t0
        if self.cost == "state":
            vis = self._pos_token(states)
        else:
            vis = self._tokens(imgs.reshape(M * H, *imgs.shape[2:])).unflatten(0, (M, H))
        return {"visual": vis, "proprio": torch.from_numpy(pro), "state": torch.from_numpy(states)}


def env_settings(env: str, env_kwargs_json: str = "{}") -> tuple[dict, int, float]:
    """A task's env config (``ddpwm/conf/env/<env>.yaml``) -> (its kwargs updated by the JSON ones, its frameskip,
    its planner's proprio weight alpha); an unknown task exits with the path it looked for."""
    from omegaconf import OmegaConf

    from ddpwm.conf import config_dir

    conf = config_dir() / "env" / f"{env}.yaml"
    if not conf.is_file():
        raise SystemExit(f"--env {env!r}: no config {conf}")
    env_cfg = OmegaConf.to_container(OmegaConf.load(conf), resolve=True)
    kwargs = {**env_cfg.get("kwargs", {}), **json.loads(env_kwargs_json)}
    return kwargs, int(env_cfg["frameskip"]), float(env_cfg["planner"]["alpha"])


def do_nothing(env_id: str, env_kwargs: dict, config: EvalConfig, dataset: Any = None,
               goal_steps: int | None = None) -> dict[str, Any]:
    """The floor of planning: each of ``config.episodes`` evaluation instances (``sample_instance``, the seeds of
    ``MPCEvaluator``) scored at its start state, no action taken. Returns ``MPCEvaluator.run``'s keys
    (``metrics``, ``episodes``, ``decision_times`` (none), ``settings``)."""
    env = make_env(env_id, env_kwargs)
    episodes = []
    for index in range(config.episodes):
        inst = sample_instance(env, index, config.seed, dataset, goal_steps, config.redraw_solved)
        env.reset(seed=inst.seed, options={"state": inst.start_state})
        ev = env.eval_state(inst.goal_state, env.get_state())
        episodes.append({"index": index, "seed": inst.seed, "success": bool(ev["success"]), "env_steps": 0,
                         "decisions": 0, "final": {k: float(v) for k, v in ev.items()
                                                   if k != "success" and np.isscalar(v)}, "actions": []})
    success = np.array([e["success"] for e in episodes], dtype=float)
    metrics = {"success_rate": float(success.mean()),
               "success_rate_stderr": float(success.std() / np.sqrt(len(success))), "episodes": float(len(success))}
    if env.primary_metric == "chamfer":
        ch = np.array([e["final"]["chamfer"] for e in episodes])
        metrics.update(chamfer_mean=float(ch.mean()), chamfer_std=float(ch.std()))
    settings = {"env_id": env_id, "env_kwargs": env_kwargs, "episodes": config.episodes, "seed": config.seed,
                "episode_seeds": "seed * n + 1", "step_budget_env_steps": 0, "policy": "nothing",
                "goal": "dataset segment replay" if dataset is not None and goal_steps else "env.sample_start_goal",
                "goal_steps": goal_steps if dataset is not None else None}
    return {"metrics": metrics, "episodes": episodes, "decision_times": [], "settings": settings}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(prog="python -m ddpwm.analysis.oracle_plan", description=__doc__.split("\n")[0])
    p.add_argument("--env", default="wall", help="wall, pointmaze, pusht (any task with set_state for --cost encoder)")
    p.add_argument("--env-kwargs", default="{}", help="JSON, e.g. '{\"image_size\": 64}'")
    p.add_argument("--encoder", default=None, help="JSON encoder config (ddpwm/conf/encoder/*), required for --cost encoder")
    p.add_argument("--cost", nargs="+", default=["encoder"], choices=["encoder", "state", "nothing"],
                   help="encoder: true dynamics, the encoder's cost; state: true dynamics, state MSE; nothing: no "
                        "action at all (the floor)")
    p.add_argument("--data", default=None, help="training dataset folder: the action/proprio scaling (dataset_stats);"
                                                " required unless --cost nothing alone")
    p.add_argument("--frameskip", type=int, default=None, help="default: the env config's")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--batch-episodes", type=int, default=None,
                   help="episodes planned side by side (default: all of them); part of a run's resume key, so a run "
                        "continued with more --episodes keeps the batch size it was started with")
    defaults = EvalConfig.default()
    p.add_argument("--seed", type=int, default=defaults.seed)
    p.add_argument("--samples", type=int, default=100)
    p.add_argument("--elites", type=int, default=10)
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--step-budget", type=int, nargs="+", default=[50])
    p.add_argument("--alpha", type=float, default=None, help="proprio weight (default: the env config's)")
    p.add_argument("--keep-elites", type=int, default=0,
                   help="CEM's elite carry-over between iterations (CEMPlanner.keep_elites; 0 = off)")
    p.add_argument("--proprio-dims", type=int, nargs="+", default=None,
                   help="the z-scored proprio components of the encoder cost's proprio term (eval.proprio_dims; "
                        "default all), e.g. 0 1 for Push-T's agent position")
    p.add_argument("--noise-beta", type=float, default=0.0,
                   help="CEM's colored noise over env steps (CEMPlanner.noise_beta; 0 = white)")
    p.add_argument("--return-best", action="store_true",
                   help="CEM returns the cheapest sequence scored, not the final mean (CEMPlanner.return_best)")
    p.add_argument("--action-prior", default=None,
                   help="training dataset folder whose action sequences CEM draws --prior-fraction of its samples "
                        "from (ddpwm.planning.prior; never the --goal-data)")
    p.add_argument("--prior-fraction", type=float, default=0.0,
                   help="share of each iteration's samples drawn from --action-prior (CEMPlanner.prior_fraction)")
    p.add_argument("--prior-neighbours", type=int, default=None,
                   help="draw from the sequences whose start frames are this many nearest the observed one "
                        "(plan.py action_prior_neighbours; default: from all)")
    p.add_argument("--no-mask", action="store_true", help="plan with the dense cost (no Eq. 4 mask)")
    p.add_argument("--n-exec", type=int, default=defaults.n_exec, help="model steps executed per decision")
    p.add_argument("--keep-solved", action="store_true",
                   help="keep instances whose start already meets the goal (DINO-WM); default: drawn again")
    p.add_argument("--goal-data", default=None,
                   help="held-out dataset: goals are the states reached by replaying --goal-horizon model steps of "
                        "its trajectories (DINO-WM's Push-T protocol) instead of env.sample_start_goal")
    p.add_argument("--goal-horizon", type=int, default=5, help="model steps of a goal segment (with --goal-data)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="outputs/oracle_plan")
    p.add_argument("--no-resume", action="store_true",
                   help="plan every episode again; by default a run into the same --out continues where an "
                        "interrupted one stopped (OUT/<cost>-budget<B>/progress.json)")
    p.add_argument("--record", default=None,
                   help="results file (docs/results/planning.json) to add the encoder-cost row (model oracle) and the "
                        "nothing row (model nothing) to; needs a single --step-budget")
    p.add_argument("--record-seed", type=int, default=None, help="the record's seed (null: no trained model)")
    p.add_argument("--record-setting", default=None,
                   help="the records' protocol name (required with --record; docs/reproduction.md defines them)")
    p.add_argument("--record-variant", default=None,
                   help="the oracle record's variant, e.g. the encoder whose cost it plans with when it is not the "
                        "setting's (doing nothing gets none)")
    args = p.parse_args(argv)
    defaults = defaults.replace(n_exec=args.n_exec, redraw_solved=not args.keep_solved)
    if args.record and not args.record_setting:
        p.error("--record needs --record-setting NAME: the evaluation protocol the rows belong to")
    if args.record and len(args.step_budget) > 1:
        p.error("--record takes one --step-budget (a record is one row per task, model and seed)")
    if args.data is None and set(args.cost) - {"nothing"}:
        p.error("--data is required for --cost encoder / state (the action and proprio scaling)")
    torch.set_num_threads(args.threads)

    env_kwargs, env_frameskip, env_alpha = env_settings(args.env, args.env_kwargs)
    frameskip = args.frameskip or env_frameskip
    alpha = env_alpha if args.alpha is None else args.alpha

    stats = dataset_stats(args.data) if args.data else None
    encoder = None
    if "encoder" in args.cost:
        if not args.encoder:
            raise SystemExit("--cost encoder needs --encoder JSON")
        encoder = build_encoder(json.loads(args.encoder)).eval()

    goal_ds = None
    if args.goal_data:
        from ddpwm.data import TrajectoryDataset

        goal_ds = TrajectoryDataset(args.goal_data)
    out = Path(args.out)
    rows = []
    records: list[tuple[str, dict]] = []  # (cost, the run's output) for --record
    defaults_nothing = defaults.replace(episodes=args.episodes, seed=args.seed, step_budget=1, alpha=0.0)
    for cost in args.cost:
        for budget in ([None] if cost == "nothing" else args.step_budget):
            name = "nothing" if cost == "nothing" else f"{cost}-budget{budget}"
            if cost == "nothing":
                t0 = time.perf_counter()
                res = do_nothing(args.env, env_kwargs, defaults_nothing, goal_ds,
                                 frameskip * args.goal_horizon if goal_ds else None)
                write_text_atomic(out / name / "results.json", json.dumps(res, indent=1, default=float))
                row = {"name": name, "cost": cost, "step_budget": 0, **res["metrics"],
                       "wall_s": round(time.perf_counter() - t0, 1), "encoder": None}
                rows.append(row)
                records.append((cost, res))
                print(json.dumps(row), flush=True)
                continue
            model = SimulatorWorldModel(args.env, env_kwargs, stats, frameskip, encoder, cost=cost)
            planner = CEMPlanner(horizon=5, num_samples=args.samples, num_elites=args.elites,
                                 iterations=args.iterations, seed=args.seed, keep_elites=args.keep_elites,
                                 return_best=args.return_best, noise_beta=args.noise_beta,
                                 noise_substeps=frameskip, prior_fraction=args.prior_fraction)
            prior = load_action_prior(planner, args.action_prior, stats, frameskip,
                                      {"id": resolve_env_id(args.env), "name": args.env}, goals=args.goal_data,
                                      neighbours=args.prior_neighbours)
            settings = defaults.replace(
                episodes=args.episodes, seed=args.seed, step_budget=budget, alpha=alpha if cost == "encoder" else 0.0,
                cost_mask=dataclasses.replace(defaults.cost_mask, enabled=cost == "encoder" and not args.no_mask),
                batch_episodes=args.batch_episodes or args.episodes, max_rollout_batch=None, record_videos=0,
                progress=False,
                **({} if args.proprio_dims is None else {"proprio_space": "zscore", "proprio_dims": args.proprio_dims}))
            ev = MPCEvaluator(args.env, planner, stats, frameskip, settings, env_kwargs=env_kwargs, dataset=goal_ds,
                              goal_steps=frameskip * args.goal_horizon if goal_ds else None, action_prior=prior)
            t0 = time.perf_counter()
            key = {"cost": cost, "encoder": json.loads(args.encoder) if encoder is not None else None,
                   "data": str(Path(args.data).resolve()) if args.data else None,
                   "goal_data": str(Path(args.goal_data).resolve()) if args.goal_data else None}
            res = ev.run(model, out_dir=out / name, resume=not args.no_resume, key=key)
            write_text_atomic(out / name / "results.json", json.dumps(
                {k: res[k] for k in ("metrics", "settings", "episodes", "decision_times")}, indent=1, default=float))
            row = {"name": name, "cost": cost, "step_budget": budget, **res["metrics"],
                   "wall_s": round(time.perf_counter() - t0, 1), "sim_s": round(model.sim_seconds, 1),
                   "encode_s": round(model.encode_seconds, 1),
                   "encoder": None if encoder is None else getattr(encoder, "name", type(encoder).__name__)}
            rows.append(row)
            records.append((cost, res))
            print(json.dumps(row), flush=True)
    if args.record:
        for cost, res in records:
            if cost in RECORDED:
                append_record(args.record, "planning", planning_record(
                    args.env, RECORDED[cost], res["episodes"], setting=args.record_setting,
                    chamfer="chamfer_mean" in res["metrics"],
                    seed=args.record_seed if cost == "encoder" else None,  # the encoder's; the others have none
                    variant={"encoder": args.record_variant, "state": STATE_COST_VARIANT}.get(cost)))
    summary = {"env": args.env, "env_kwargs": env_kwargs, "frameskip": frameskip, "alpha": alpha,
               "proprio_dims": args.proprio_dims,
               "cost_mask": not args.no_mask, "planner": {"samples": args.samples, "elites": args.elites,
                                                          "keep_elites": args.keep_elites,
                                                          "noise_beta": args.noise_beta,
                                                          "prior_fraction": args.prior_fraction,
                                                          "action_prior": args.action_prior,
                                                          "prior_neighbours": args.prior_neighbours,
                                                          "iterations": args.iterations, "horizon": 5},
               "episodes": args.episodes, "seed": args.seed, "n_exec": args.n_exec, "redraw_solved": not args.keep_solved,
               "rows": rows,
               "goals": (f"{args.goal_horizon} model steps along {args.goal_data}" if goal_ds else "env.sample_start_goal")}
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    main()

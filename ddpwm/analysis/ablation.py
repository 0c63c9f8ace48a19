"""Ablation of the LRM and the sparse MPC cost mask on planning success (paper Table 6).

    python -m ddpwm.analysis.ablation --ddpwm outputs/pusht/lrm/checkpoints/last.ckpt \
        --naive outputs/pusht/primary/checkpoints/last.ckpt --episodes 50 --out runs/ablation

Four closed-loop evaluations with the same seeded episodes, planner and step budget (``MPCEvaluator``): DDP-WM
(LRM, stage ``lrm``) and naive sparse (no LRM: the same localizer and primary predictor, background copied,
stage ``primary``), each with and without the cost mask of Eq. 4. Writes ``ablation.json`` (every evaluation's
metrics, settings and episodes) and ``ablation.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json

from ddpwm.analysis.common import markdown_table, run_dir, write_json
from ddpwm.checkpoints import load_world_model
from ddpwm.planning.cem import CEMPlanner
from ddpwm.planning.config import EvalConfig
from ddpwm.planning.evaluator import MPCEvaluator
from ddpwm.utils.io import write_text_atomic

VARIANTS = (("DDP-WM (Ours)", "ddpwm", True), ("", "ddpwm", False), ("", "naive", True), ("Naive Sparse", "naive", False))


def run(ddpwm: str, naive: str, episodes: int = 50, seed: int | None = None, step_budget: int = 50, horizon: int = 5,
        num_samples: int = 300, num_elites: int = 30, iterations: int = 30, init_std: float = 1.0,
        alpha: float = 1.0, batch_episodes: int = 10, env_kwargs: dict | None = None, goal_data: str | None = None,
        goal_steps: int | None = None, n_exec: int | None = None, progress: bool = False) -> dict:
    models = {"ddpwm": load_world_model(ddpwm), "naive": load_world_model(naive)}
    for key, want in (("ddpwm", "ddpwm"), ("naive", "naive_sparse")):
        if models[key][1]["kind"] != want:
            raise ValueError(f"--{key} must be a {want} checkpoint, {models[key][1]['path']} is {models[key][1]['kind']}")
    dataset = None
    if goal_data:
        from ddpwm.data import TrajectoryDataset

        dataset = TrajectoryDataset(goal_data)
    rows = []
    for label, key, mask in VARIANTS:
        wm, meta = models[key]
        settings = EvalConfig.default(episodes=episodes, step_budget=step_budget, n_exec=n_exec or horizon,
                                      alpha=alpha, cost_mask={"enabled": mask}, batch_episodes=batch_episodes,
                                      max_rollout_batch=None, record_videos=0, progress=progress,
                                      **({} if seed is None else {"seed": seed}))
        planner = CEMPlanner(horizon, num_samples, num_elites, iterations, init_std, seed=settings.seed)
        ev = MPCEvaluator(meta["data"]["env_id"], planner, meta["stats"], int(meta["data"]["frameskip"]), settings,
                          env_kwargs=env_kwargs, dataset=dataset, goal_steps=goal_steps)
        res = ev.run(wm)
        rows.append({"variant": label, "model": key, "lrm": key == "ddpwm", "cost_mask": mask,
                     "metrics": res["metrics"], "settings": res["settings"], "episodes": res["episodes"]})
    return {"rows": rows}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ddpwm", required=True, help="DDP-WM checkpoint (stage lrm)")
    ap.add_argument("--naive", required=True, help="naive sparse checkpoint (stage primary of the same chain)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=None, help="default: ddpwm/conf/eval/default.yaml's (99)")
    ap.add_argument("--step-budget", type=int, default=50, help="env steps per episode")
    ap.add_argument("--horizon", type=int, default=5)
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--elites", type=int, default=30)
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--init-std", type=float, default=1.0)
    ap.add_argument("--n-exec", type=int, default=None, help="model steps executed per decision (default: horizon)")
    ap.add_argument("--alpha", type=float, default=1.0)
    ap.add_argument("--batch-episodes", type=int, default=10)
    ap.add_argument("--env-kwargs", default="{}", help="JSON dict of env constructor kwargs")
    ap.add_argument("--goal-data", default=None, help="held-out dataset for Push-T goals (segment replay)")
    ap.add_argument("--goal-steps", type=int, default=None)
    args = ap.parse_args(argv)
    res = run(args.ddpwm, args.naive, args.episodes, args.seed, args.step_budget, args.horizon, args.samples,
              args.elites, args.iterations, args.init_std, args.alpha, args.batch_episodes, json.loads(args.env_kwargs),
              args.goal_data, args.goal_steps, args.n_exec, progress=True)
    out = run_dir(args.out)
    write_json(out / "ablation.json", res)
    tick = lambda b: "yes" if b else "no"
    rows = [[r["variant"], tick(r["lrm"]), tick(r["cost_mask"]), r["metrics"]["success_rate"],
             r["metrics"]["decision_time_s"]] for r in res["rows"]]
    table = markdown_table(["variant", "LRM", "cost mask", "success rate", "decision time (s)"], rows)
    write_text_atomic(out / "ablation.md", f"# LRM x cost-mask ablation (Table 6)\n\n{table}\n\n"
                      f"{args.episodes} episodes, seed {res['rows'][0]['settings']['seed']}, step budget {args.step_budget} env steps, CEM "
                      f"{args.samples}/{args.elites}/{args.iterations}\n")
    print(table)
    return res


if __name__ == "__main__":
    main()

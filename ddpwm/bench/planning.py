"""MPC decision time: one full CEM plan with DDP-WM and with the dense baseline, side by side in one run.

    python -m ddpwm.bench.planning --settings pusht --iterations 1 --reps 3 --threads 1 --json plan.json
    python -m ddpwm.bench.planning --settings pusht demo --samples 30 --iterations 2    # a shorter measurement
    python -m ddpwm.bench.planning --model ddpwm=E/lrm/checkpoints/BEST.ckpt --model dense=E/dense/checkpoints/BEST.ckpt \
        --changed 9.3 --samples 100 --iterations 1           # trained models of one experiment, at their k

A decision is what ``MPCEvaluator`` does per re-plan after encoding: ``CEMPlanner.plan`` over
``rollout_cost`` (all episodes x samples in one batched rollout, last-frame goal cost with the sparse cost
mask), through grouped rollouts (what the samples of a problem share is computed once, both models). Each model
runs in the planner's dtype (``--dtypes``: bf16 is the fast path, ``ddpwm.models.precision``); the models
alternate, each after an untimed warm-up plan of the timed size. Models are randomly initialised -- decision time does not depend on the weights, except through the
number of patches DDP-WM's localizer flags, which is pinned with ``--changed`` (``ddpwm.bench.common``).

Settings:
  pusht  paper-size models of Push-T (196 patches of 384 + 20, history 3; DINO-WM predictor vs DDP-WM parts),
         CEM 300 samples, horizon 5, 30 iterations, one episode (the paper's Table "MPC decision time").
  demo   the ``python -m ddpwm.demo`` models (16 patches of a 64-d random ViT, history 1) and its planner
         (100 samples, 5 iterations) with its 10 episodes planned at once, plus a dense model of the same width.

``--model ddpwm=CKPT --model dense=CKPT`` times the trained models of one experiment instead (setting
``<task>-trained``, or ``--name``: the Push-T setting's planner, 300 x 30, one episode): DDP-WM's localizer is pinned to
``--changed`` patches per sample, the mean it flagged while planning (the ``k`` of its planning record).
``--history N`` rebuilds both models at N frames of history, randomly initialised (rows untrained): the cost of the
checkpoints' scale at the paper's history where only shorter-history models were trained.
``dense=same-scale`` times a randomly initialised dense model of the DDP-WM checkpoint's token sizes with the
CPU scale's dense layers (``bench.common.same_scale_dense``) where no dense model was trained; its rows say so
(``trained`` false).

``--samples`` / ``--iterations`` shorten a setting (a full Push-T dense plan is about 1 PFLOP: hours on a CPU).
The printed decision time is always the one measured for the settings printed beside it; the "full plan"
column rescales it to the setting's own samples x iterations (time is linear in both: each iteration is the
same batched rollout) and says so.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import time
from dataclasses import dataclass

import torch

from ddpwm.bench.common import (HISTORY_NEEDS_MODEL, SAME_SCALE, at_history, changed_patches, checkpoint_models,
                                finish_record, paper_models, run_record)
from ddpwm.models import build_world_model
from ddpwm.models.ddpwm import DDPWMConfig
from ddpwm.models.dense import DenseConfig
from ddpwm.models.precision import inference_copy
from ddpwm.planning.cem import CEMPlanner
from ddpwm.planning.rollout import rollout_cost
from ddpwm.utils.io import write_text_atomic
from ddpwm.utils.results import append_record


@dataclass
class Setting:
    name: str
    samples: int
    elites: int
    horizon: int
    iterations: int
    episodes: int
    changed: int  # patches DDP-WM's localizer flags per sample


SETTINGS = {
    "pusht": Setting("pusht", samples=300, elites=30, horizon=5, iterations=30, episodes=1, changed=20),
    "demo": Setting("demo", samples=100, elites=10, horizon=5, iterations=5, episodes=10, changed=2),
}


def demo_models(seed: int = 0) -> dict[str, torch.nn.Module]:
    """Models of the first CPU demo's size (2 layers, 56 px -> 4 x 4 patches of 64), with which the "demo" figure
    of docs/benchmarks.md was measured; the demo now trains ddpwm/conf/experiment/cpu.yaml's models (docs/reproduction.md
    has their timings)."""
    torch.manual_seed(seed)
    sizes = dict(num_patches=16, visual_dim=64, proprio_dim=2, action_dim=10, num_hist=1)
    ddp = DDPWMConfig(
        **sizes,
        fusion={"heads": 2},
        localizer={"proj_dim": 32, "depth": 2, "heads": 2, "head_dim": 16},
        primary={"depth": 2, "heads": 4, "head_dim": 16, "mlp_dim": 256, "k_min": 4},
        lrm={"heads": 2},
    )
    dense = DenseConfig(**sizes, depth=2, heads=4, head_dim=16, mlp_dim=256)
    return {
        "ddpwm": build_world_model("ddpwm", ddp).eval().requires_grad_(False),
        "dense": build_world_model("dense", dense).eval().requires_grad_(False),
    }


def random_problem(wm, episodes: int, gen: torch.Generator):
    """Encoded history z0 (B, h, ...), goal (B, 1, ...) and a cost mask (B, N) of about a quarter of the patches."""
    cfg = wm.cfg
    B, h, N = episodes, cfg.num_hist, cfg.num_patches
    tok = lambda T: torch.randn(B, T, N, cfg.visual_dim, generator=gen)
    pro = lambda T: torch.randn(B, T, cfg.proprio_dim, generator=gen)
    z0, z_goal = wm.encode_tokens(tok(h), pro(h)), wm.encode_tokens(tok(1), pro(1))
    hist = torch.randn(B, h - 1, cfg.action_dim, generator=gen) if h > 1 else None
    mask = torch.rand(B, N, generator=gen) < 0.25
    return z0, hist, z_goal, mask


@torch.no_grad()
def decision_times(models: dict, s: Setting, samples: int, iterations: int, reps: int, seed: int = 0,
                   device: str = "cpu") -> dict:
    """Seconds of ``reps`` CEM plans of each model (``samples`` x ``iterations``), the models alternating (order
    flipped every repetition), each after one untimed warm-up plan at the same size (allocations, caches)."""
    plans = {}
    for kind, wm in models.items():
        gen = torch.Generator().manual_seed(seed)
        z0, hist, z_goal, mask = random_problem(wm, s.episodes, gen)
        to = lambda t: None if t is None else t.to(device)
        z0, z_goal = {k: to(v) for k, v in z0.items()}, {k: to(v) for k, v in z_goal.items()}
        cost = rollout_cost(wm.to(device), z0, z_goal, to(mask), alpha=1.0, hist=to(hist))

        def plan(wm=wm, cost=cost):
            with changed_patches(wm, s.changed, seed=seed):
                CEMPlanner(s.horizon, samples, min(s.elites, samples), iterations, seed=seed).plan(
                    cost, s.episodes, wm.action_dim, device=device)
            if str(device).startswith("cuda"):
                torch.cuda.synchronize()

        plans[kind] = plan
    for p in plans.values():
        p()
    times = {k: [] for k in plans}
    for r in range(reps):
        for kind in list(plans) if r % 2 == 0 else list(plans)[::-1]:
            t0 = time.perf_counter()
            plans[kind]()
            times[kind].append(time.perf_counter() - t0)
    return times


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m ddpwm.bench.planning", description=__doc__.split("\n")[0])
    parser.add_argument("--settings", nargs="+", default=["pusht"], choices=list(SETTINGS))
    parser.add_argument("--samples", type=int, default=None, help="override the setting's CEM samples")
    parser.add_argument("--iterations", type=int, default=None, help="override the setting's CEM iterations")
    parser.add_argument("--changed", type=float, default=None,
                        help="patches DDP-WM's localizer flags per sample (rounded; required with --model)")
    parser.add_argument("--model", action="append", default=[], metavar="KIND=CKPT",
                        help="trained checkpoints instead of the settings' random models: ddpwm=CKPT and dense=CKPT")
    parser.add_argument("--name", default=None,
                        help="the setting's name with --model (default <task>-trained), e.g. to keep the records of "
                             "two experiments of one task apart")
    parser.add_argument("--history", type=int, default=None,
                        help="with --model: time both models rebuilt at this history length, randomly initialised "
                             "(the checkpoints' sizes at another history; the rows say untrained)")
    parser.add_argument("--episodes", type=int, default=None, help="episodes planned at once (override)")
    parser.add_argument("--dtypes", nargs="+", default=["bf16", "fp32"], choices=["fp32", "bf16"],
                        help="bf16: the planner's fast path (ddpwm.models.precision.inference_copy)")
    parser.add_argument("--reps", type=int, default=3, help="timed plans per model (median reported)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", default=None, help="also write the record to this JSON file")
    parser.add_argument("--record", default=None,
                        help="a results file (e.g. docs/results/decision_time.json) to add one row per setting and "
                             "dtype to (ddpwm.utils.results, table decision_time)")
    args = parser.parse_args(argv)
    trained, untrained, settings = None, set(), dict(SETTINGS)
    if args.name is not None and not args.model:
        parser.error("--name names the setting of trained checkpoints: it needs --model")
    if args.history is not None and not args.model:
        parser.error(HISTORY_NEEDS_MODEL)
    if args.model:
        if args.changed is None:
            parser.error("--model needs --changed: the patches the trained localizer flagged per sample while "
                         "planning (the k of its planning record)")
        models_for, task = checkpoint_models(args.model, parser.error)
        trained = models_for(task)
        untrained = {kind for kind, _, path in (m.partition("=") for m in args.model) if path == SAME_SCALE}
        if args.history is not None:
            trained, untrained = at_history(trained, args.history), set(trained)
        name = args.name or f"{task}-trained"
        settings[name] = dataclasses.replace(SETTINGS["pusht"], name=name)
        args.settings = [name]
    if args.threads:
        torch.set_num_threads(args.threads)
    record = run_record("python -m ddpwm.bench.planning", argv)
    info = record["machine"]
    print(f"machine: {info['cpu']} ({info['cores']} cores, torch threads {info['torch_threads']}, "
          f"load average {record['load_average_start']:.1f}), gpu {info['gpu']}; "
          f"{'trained models: ' + ', '.join(args.model) if trained else 'randomly initialised models'}")
    rows = []
    for name in args.settings:
        s = settings[name]
        if args.changed is not None:
            s = Setting(**{**s.__dict__, "changed": max(1, round(args.changed))})
        if args.episodes is not None:
            s = Setting(**{**s.__dict__, "episodes": args.episodes})
        samples, iterations = args.samples or s.samples, args.iterations or s.iterations
        scale = (s.samples * s.iterations) / (samples * iterations)
        base = trained if trained is not None else paper_models("pusht") if name == "pusht" else demo_models()
        for dtype in args.dtypes:
            dt = torch.bfloat16 if dtype == "bf16" else torch.float32
            models = {k: inference_copy(m.to(args.device), dt) for k, m in base.items()}
            load0 = os.getloadavg()[0]
            times = decision_times(models, s, samples, iterations, args.reps, device=args.device)
            load = [load0, os.getloadavg()[0]]
            med = {k: statistics.median(v) for k, v in times.items()}
            for kind, secs in times.items():
                rows.append({
                    "setting": name, "dtype": dtype, "kind": kind, "episodes": s.episodes, "samples": samples,
                    "horizon": s.horizon, "iterations": iterations,
                    "changed_patches": s.changed if kind == "ddpwm" else None, "seconds": secs,
                    "measured_s": med[kind], "full_plan_s": med[kind] * scale, "full_plan_extrapolated": scale != 1.0,
                    "full_samples": s.samples, "full_iterations": s.iterations, "load_average": load,
                    "trained": trained is not None and kind not in untrained,
                    **({"checkpoint": dict(m.partition("=")[::2] for m in args.model)[kind]} if trained else {}),
                    **({"k": max(s.changed, base[kind].cfg.primary.k_min)} if kind == "ddpwm" else {}),
                })
            speedup = med["dense"] / med["ddpwm"]
            rows.append({"setting": name, "dtype": dtype, "speedup": speedup})
            if args.record:
                append_record(args.record, "decision_time", {
                    "task": task if trained is not None else "pusht" if name == "pusht" else "wall", "setting": name,
                    "dtype": dtype, "ddpwm_trained": trained is not None and "ddpwm" not in untrained,
                    "dense_trained": trained is not None and "dense" not in untrained,
                    "episodes": s.episodes, "samples": s.samples,
                    "iterations": s.iterations, "timed_samples": samples, "timed_iterations": iterations,
                    "k": max(s.changed, base["ddpwm"].cfg.primary.k_min), "ddpwm_s": med["ddpwm"] * scale,
                    "dense_s": med["dense"] * scale, "speedup": speedup})
            print(f"\n[{name}, {dtype}] {s.episodes} episode(s) x {samples} samples, horizon {s.horizon}, {iterations} "
                  f"iterations{'' if scale == 1 else f' (setting: {s.samples} x {s.iterations})'}, DDP-WM flags "
                  f"{s.changed} patches, median of {args.reps}, load average {load[0]:.1f} -> {load[1]:.1f}")
            print(f"  {'model':8s} {'measured s':>11s} {'full plan s':>12s}")
            for kind in ("dense", "ddpwm"):
                print(f"  {kind:8s} {med[kind]:11.2f} {med[kind] * scale:12.1f}"
                      f"{'  (rescaled, linear in samples x iterations)' if scale != 1 else ''}")
            print(f"  DDP-WM speed-up per decision: {speedup:.2f}x")
    record = {**finish_record(record), "reps": args.reps, "rows": rows}
    if args.json:
        write_text_atomic(args.json, json.dumps(record, indent=1) + "\n")
    return record


if __name__ == "__main__":
    main()

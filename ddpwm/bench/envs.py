"""Speed of the planar tasks: env steps per second with rendering, one process and vectorised.

``python -m ddpwm.bench.envs`` prints, for Push-T, PointMaze and Wall at ``--image-size`` (224):

* ``step/s``: ``env.step`` alone, in one process pinned to one core, replaying the actions of the task's data
  policy (recorded in an untimed first pass from the same seed, so the timed pass sees the data distribution);
* ``policy+step/s``: the same with the data policy computing each action (what collection costs);
* ``async/s``: env steps per second summed over a ``gymnasium.vector.AsyncVectorEnv`` of ``--num-envs``
  workers stepping uniform random actions (not pinned; it shares whatever cores the machine has).

Targets from the issue (one core): >= 1,000 step/s for Push-T and Wall, >= 2,000 for PointMaze. The figures
depend on the machine and its load; ``--json`` also writes them to a file.
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
import numpy as np

from ddpwm.envs import env_id
from ddpwm.utils.io import write_json_atomic

PLANAR = ("pusht", "pointmaze", "wall")
TARGETS = {"pusht": 1000.0, "pointmaze": 2000.0, "wall": 1000.0}


def _make(name: str, image_size: int):
    return gym.make(env_id(name), image_size=image_size).unwrapped


def single_process(name: str, steps: int, image_size: int, seed: int) -> dict[str, float]:
    """Steps per second of one env (rendering every step): replayed policy actions, and policy + step."""
    env = _make(name, image_size)
    obs, _ = env.reset(seed=seed)
    policy = env.data_policy(np.random.default_rng(seed))
    t0 = time.perf_counter()
    actions = []
    for _ in range(steps):
        a = policy(obs)
        actions.append(a)
        obs, *_ = env.step(a)
    with_policy = steps / (time.perf_counter() - t0)

    env.reset(seed=seed)
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    step_only = steps / (time.perf_counter() - t0)
    env.close()
    return {"step_per_s": step_only, "policy_step_per_s": with_policy}


def vectorised(name: str, steps: int, image_size: int, num_envs: int, seed: int) -> float:
    """Env steps per second summed over an AsyncVectorEnv stepping uniform random actions."""
    vec = gym.vector.AsyncVectorEnv([lambda: gym.make(env_id(name), image_size=image_size)] * num_envs)
    try:
        vec.reset(seed=seed)
        vec.action_space.seed(seed)
        actions = [vec.action_space.sample() for _ in range(steps)]
        vec.step(actions[0])  # workers warm
        t0 = time.perf_counter()
        for a in actions:
            vec.step(a)
        return steps * num_envs / (time.perf_counter() - t0)
    finally:
        vec.close()


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m ddpwm.bench.envs", description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="+", default=list(PLANAR), choices=PLANAR)
    parser.add_argument("--steps", type=int, default=3000, help="timed steps per env in one process")
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--num-envs", type=int, default=max(2, min(8, os.cpu_count() or 2)),
                        help="AsyncVectorEnv workers (0 skips the vectorised run)")
    parser.add_argument("--vector-steps", type=int, default=500, help="timed vector steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.vector_steps < 1:
        parser.error("--steps and --vector-steps must be >= 1")

    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"ddpwm.bench.envs: image_size {args.image_size}, {args.steps} steps per env, "
          f"{os.cpu_count()} CPUs, load average {load:.2f} (other processes slow these figures down)")
    results: dict = {"image_size": args.image_size, "steps": args.steps, "cpu_count": os.cpu_count(),
                     "load_average": load, "envs": {}}
    if cores:
        os.sched_setaffinity(0, {cores[0]})  # "one core": the single-process figures use one CPU
    try:
        for name in args.envs:
            results["envs"][name] = single_process(name, args.steps, args.image_size, args.seed)
    finally:
        if cores:
            os.sched_setaffinity(0, set(cores))
    if args.num_envs > 0:
        for name in args.envs:
            results["envs"][name]["async_per_s"] = vectorised(
                name, args.vector_steps, args.image_size, args.num_envs, args.seed
            )
        results["num_envs"] = args.num_envs

    print(f"{'env':<10} {'step/s':>9} {'policy+step/s':>14} {'async/s':>9} {'target':>7}")
    for name, r in results["envs"].items():
        async_s = f"{r['async_per_s']:9.0f}" if "async_per_s" in r else f"{'-':>9}"
        verdict = "ok" if r["step_per_s"] >= TARGETS[name] else "BELOW"
        print(f"{name:<10} {r['step_per_s']:9.0f} {r['policy_step_per_s']:14.0f} {async_s} "
              f"{TARGETS[name]:7.0f} {verdict}")
    if args.num_envs > 0:
        print(f"async/s: AsyncVectorEnv with {args.num_envs} workers, uniform random actions, all cores")
    if args.json:
        write_json_atomic(args.json, results, indent=2)
    return results


if __name__ == "__main__":
    main()

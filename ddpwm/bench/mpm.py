"""Benchmark of the MPM tasks: kernel compile time and env steps per second with rendering.

    python -m ddpwm.bench.mpm                      # rope and granular, 224 px, 2 CPU threads
    python -m ddpwm.bench.mpm --envs rope --steps 50 --arch cuda

Each env runs in a fresh ``spawn``-ed process (Taichi initialises once per process and a forked child of an
initialised process hangs), twice: first with an empty kernel cache (the first-ever compile), then with the
cache the first run wrote (what every later process pays). Timed steps are data-policy pushes from seeded
resets, observation (render) included. Prints one table row per env and run and a JSON line with all figures;
it also prints the load average, since a shared machine slows every figure.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor


def _measure(env_name: str, steps: int, image_size: int, arch: str, threads: int, cache_root: str) -> dict:
    """Run in a spawned process: build the env, compile, then time `steps` data-policy steps."""
    os.environ["DDPWM_CACHE_DIR"] = cache_root
    import gymnasium as gym
    import numpy as np

    import ddpwm.envs
    from ddpwm.envs.mpm import ti_init

    ti_init(arch, num_threads=threads)
    t1 = time.perf_counter()
    env = gym.make(ddpwm.envs.env_id(env_name), image_size=image_size, arch=arch).unwrapped
    obs, _ = env.reset(seed=0)
    policy = env.data_policy(np.random.default_rng(0))
    obs, *_ = env.step(policy(obs))  # compiles the push kernel
    compile_s = time.perf_counter() - t1
    sub0, render_s, sim_s, n = env.sim.substeps_run, 0.0, 0.0, 0
    t2, c2 = time.perf_counter(), time.process_time()
    for episode in range(10**9):
        obs, _ = env.reset(seed=episode + 1)
        policy = env.data_policy(np.random.default_rng(episode + 1))
        for _ in range(5):  # the paper's 5-step trajectories
            a = policy(obs)
            ts = time.perf_counter()
            env.sim.push(a[:2], a[2:])
            tr = time.perf_counter()
            obs = env.observation()
            render_s += time.perf_counter() - tr
            sim_s += tr - ts
            n += 1
            if n == steps:
                break
        if n == steps:
            break
    total_s, cpu_s = time.perf_counter() - t2, time.process_time() - c2
    substeps = env.sim.substeps_run - sub0
    return {
        "env": env_name,
        "arch": env.sim.ti_settings.arch,
        "threads": threads,
        "fused_substeps": env.sim.fused,
        "particles": env.n_particles,
        "n_grid": env.sim.n_grid,
        "dt": env.sim.dt,
        "compile_s": round(compile_s, 3),  # ti.init + fields + first reset + first step (compiles)
        "steps": n,
        "steps_per_s": round(n / total_s, 2),  # wall clock
        "steps_per_cpu_s": round(n / cpu_s, 2),  # per second of this process's CPU time (less load-dependent)
        "substeps_per_step": round(substeps / n, 1),
        "us_per_substep": round(sim_s / substeps * 1e6, 1),
        "render_ms": round(render_s / n * 1e3, 2),
    }


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(prog="python -m ddpwm.bench.mpm", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["rope", "granular"], choices=["rope", "granular"])
    parser.add_argument("--steps", type=int, default=30, help="timed env steps per env and run")
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--arch", default="cpu", choices=["cpu", "cuda", "vulkan", "auto"])
    parser.add_argument("--threads", type=int, default=2, help="CPU threads for taichi")
    args = parser.parse_args(argv)
    ctx = mp.get_context("spawn")
    results = []
    load = os.getloadavg()[0]
    print(f"load average at start: {load:.2f} on {os.cpu_count()} cores (a shared machine slows all figures)")
    header = (
        f"{'env':9s} {'cache':5s} {'compile_s':>9s} {'steps/s':>8s} {'steps/cpu_s':>11s} {'substeps':>8s} "
        f"{'us/sub':>7s} {'render_ms':>9s} {'arch':>6s}"
    )
    print(header)
    with tempfile.TemporaryDirectory(prefix="ddpwm_bench_") as cache_root:
        for name in args.envs:
            for cache in ("cold", "warm"):
                # a worker that exits normally (not a terminated Pool worker) writes taichi's kernel cache
                with ProcessPoolExecutor(1, mp_context=ctx) as pool:
                    job = pool.submit(_measure, name, args.steps, args.image_size, args.arch, args.threads, cache_root)
                    r = job.result()
                r["cache"] = cache
                r["load_avg_1min"] = round(os.getloadavg()[0], 2)
                results.append(r)
                print(
                    f"{name:9s} {cache:5s} {r['compile_s']:9.2f} {r['steps_per_s']:8.2f} {r['steps_per_cpu_s']:11.2f} "
                    f"{r['substeps_per_step']:8.0f} "
                    f"{r['us_per_substep']:7.1f} {r['render_ms']:9.2f} {r['arch']:>6s}"
                )
    print(f"load average at end: {os.getloadavg()[0]:.2f}")
    print(json.dumps(results))
    return results


if __name__ == "__main__":
    main()

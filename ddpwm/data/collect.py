"""Collect a task's offline dataset with its data policy: ``python -m ddpwm.data.collect env=wall episodes=N
output_dir=DIR`` (Hydra app, ``conf/collect.yaml``).

Episodes are grouped into shards of ``shard_size``; shard k holds episodes ``k*M ... k*M+M-1`` and is written
by one worker process (``spawn`` context: forked children of a process that initialised taichi hang) into a
temp file renamed into place when complete. A rerun skips the shards already present (after checking that they
were made with the same settings) and removes temp files of interrupted runs, so it resumes where it stopped.
Episode i uses env seed ``SeedSequence([seed, i])``, so a dataset does not depend on sharding or workers.
"""

from __future__ import annotations

import json
import logging
import math
import multiprocessing as mp
import os
import queue
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

import numpy as np

from ddpwm.data import format as fmt
from ddpwm.data.writer import ShardWriter, check_existing_shard, dataset_record

log = logging.getLogger(__name__)

_ENV = None  # (env id + kwargs, env): the worker's env, made once per process and task
_PROGRESS = None  # queue of finished-episode ticks to the parent's progress bar


def episode_seed(run_seed: int, index: int) -> int:
    """Env/policy seed of episode ``index`` of a run seeded ``run_seed`` (independent streams per episode)."""
    return int(np.random.SeedSequence([int(run_seed), int(index)]).generate_state(1, np.uint32)[0])


def make_env(env_id: str, env_kwargs: dict[str, Any]):
    import gymnasium

    import ddpwm.envs  # noqa: F401  (registers the ddpwm/* ids)

    return gymnasium.make(env_id, **env_kwargs)


def rollout(env, index: int, run_seed: int, episode_length: int) -> fmt.Episode:
    """One episode of ``episode_length`` env steps (fewer if the env terminates) with the task's data policy."""
    seed = episode_seed(run_seed, index)
    task = env.unwrapped
    obs, info = env.reset(seed=seed)
    policy = task.data_policy(np.random.default_rng(seed))
    images, proprio, states, actions = [obs["visual"]], [obs["proprio"]], [_state(task, info)], []
    for _ in range(episode_length):
        action = np.asarray(policy(obs), np.float32)
        obs, _, terminated, truncated, info = env.step(action)
        actions.append(action)
        images.append(obs["visual"])
        proprio.append(obs["proprio"])
        states.append(_state(task, info))
        if terminated or truncated:
            break
    return fmt.Episode(
        index=index,
        images=np.stack(images).astype(np.uint8),
        actions=np.stack(actions).astype(np.float32).reshape(len(actions), task.action_dim),
        proprio=np.stack(proprio).astype(np.float32),
        states=np.stack(states).astype(np.float32),
        seed=seed,
    )


def _state(task, info) -> np.ndarray:
    return np.asarray(info["state"] if "state" in info else task.get_state(), np.float32).reshape(-1)


def _init_worker(progress) -> None:
    global _PROGRESS
    _PROGRESS = progress


def write_collected_shard(path: str, meta: dict[str, Any], indices: list[int], episode_length: int) -> str:
    """Roll out episodes ``indices`` and write them to ``path`` (atomically); runs in a worker process."""
    global _ENV
    key = json.dumps([meta["env_id"], meta["env_kwargs"]], sort_keys=True)
    if _ENV is None or _ENV[0] != key:
        if _ENV is not None:
            _ENV[1].close()
        _ENV = (key, make_env(meta["env_id"], meta["env_kwargs"]))
    env = _ENV[1]
    with ShardWriter(path, meta) as w:
        for i in indices:
            w.add_episode(rollout(env, i, meta["seed"], episode_length))
            if _PROGRESS is not None:
                _PROGRESS.put(1)
    return path


def shard_plan(episodes: int, shard_size: int) -> list[list[int]]:
    """Episode indices of each shard."""
    if episodes < 1 or shard_size < 1:
        raise ValueError(f"episodes and shard_size must be >= 1, got {episodes}, {shard_size}")
    return [list(range(k * shard_size, min((k + 1) * shard_size, episodes)))
            for k in range(math.ceil(episodes / shard_size))]


def shard_path(out: Path, k: int) -> Path:
    return out / f"shard_{k:05d}.mcap"


def probe_record(env_name: str, env_kwargs: dict[str, Any], frameskip: int | None, seed: int) -> dict[str, Any]:
    """The dataset record of a collection run (makes one env to read its sizes and image size)."""
    from ddpwm.envs import env_id

    eid = env_id(env_name)
    env = make_env(eid, env_kwargs)
    try:
        task = env.unwrapped
        obs, info = env.reset(seed=seed)
        size = obs["visual"].shape[0]
        return dataset_record(
            env_id=eid, env_kwargs=env_kwargs, image_size=size,
            frameskip=task.default_frameskip if frameskip is None else frameskip,
            policy=f"{type(task).__name__}.data_policy", seed=seed, action_dim=task.action_dim,
            proprio_dim=int(np.asarray(obs["proprio"]).size), state_dim=int(_state(task, info).size),
            dt_ns=int(round(1e9 / task.metadata.get("render_fps", 10))),
        )
    finally:
        env.close()


def collect(
    env: str,
    episodes: int,
    output_dir: str | os.PathLike,
    episode_length: int,
    env_kwargs: dict[str, Any] | None = None,
    shard_size: int = 50,
    workers: int = 2,
    seed: int = 0,
    frameskip: int | None = None,
    progress: bool = True,
) -> list[Path]:
    """Collect ``episodes`` episodes of ``env`` into ``output_dir`` (resuming); returns the shard paths.
    ``workers=0`` collects in this process."""
    from tqdm.auto import tqdm

    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob(".shard_*.mcap.tmp-*"):  # left by a killed run; never a finished shard
        stale.unlink()
    meta = probe_record(env, dict(env_kwargs or {}), frameskip, seed)
    plan = shard_plan(episodes, shard_size)
    todo = []
    for k, indices in enumerate(plan):
        path = shard_path(out, k)
        if path.exists():
            check_existing_shard(path, meta, indices)
        else:
            todo.append((k, indices))
    done = sum(len(ix) for k, ix in enumerate(plan) if (k, ix) not in todo)
    extra = sorted(p.name for p in out.glob("shard_*.mcap") if p not in {shard_path(out, k) for k in range(len(plan))})
    if extra:
        raise ValueError(f"{out}: holds shards beyond the {len(plan)} planned for episodes={episodes}, "
                         f"shard_size={shard_size}: {extra}; use the same settings or another output_dir")
    bar = tqdm(total=episodes, initial=done, desc=f"collecting {meta['env_id']}", unit="ep", disable=not progress)
    try:
        if workers <= 0:
            for k, indices in todo:
                write_collected_shard(str(shard_path(out, k)), meta, indices, episode_length)
                bar.update(len(indices))
        else:
            ctx = mp.get_context("spawn")
            ticks = ctx.Queue()
            with ProcessPoolExecutor(max_workers=min(workers, max(len(todo), 1)), mp_context=ctx,
                                     initializer=_init_worker, initargs=(ticks,)) as pool:
                pending = {pool.submit(write_collected_shard, str(shard_path(out, k)), meta, ix, episode_length)
                           for k, ix in todo}
                while pending:
                    finished, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                    _drain(ticks, bar)
                    for f in finished:
                        f.result()  # re-raise a worker's error
                time.sleep(0.05)
                _drain(ticks, bar)
    finally:
        bar.close()
    return [shard_path(out, k) for k in range(len(plan))]


def _drain(ticks, bar) -> None:
    while True:
        try:
            bar.update(ticks.get_nowait())
        except queue.Empty:
            return


def main() -> None:
    import hydra
    from omegaconf import DictConfig, OmegaConf

    conf_dir = str(Path(__file__).resolve().parents[2] / "conf")

    @hydra.main(version_base="1.3", config_path=conf_dir, config_name="collect")
    def _run(cfg: DictConfig) -> None:
        if cfg.output_dir is None:
            raise ValueError("output_dir is required: python -m ddpwm.data.collect env=wall output_dir=DIR")
        kwargs = OmegaConf.to_container(cfg.env.kwargs, resolve=True)
        t0 = time.perf_counter()
        shards = collect(env=cfg.env.name, episodes=cfg.episodes, output_dir=cfg.output_dir,
                         episode_length=cfg.episode_length, env_kwargs=kwargs, shard_size=cfg.shard_size,
                         workers=cfg.workers, seed=cfg.seed, frameskip=cfg.env.frameskip, progress=cfg.progress)
        log.info("%d shards in %s (%.1f s)", len(shards), cfg.output_dir, time.perf_counter() - t0)

    _run()


if __name__ == "__main__":
    main()

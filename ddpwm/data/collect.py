"""Collect a task's offline dataset with its data policy: ``python -m ddpwm.data.collect env=wall episodes=N
output_dir=DIR`` (Hydra app, ``ddpwm/conf/collect.yaml``).

Episodes are grouped into shards of ``shard_size``; shard k holds episodes ``k*M ... k*M+M-1`` and is written
by one worker process (:mod:`ddpwm.data.workers`) into a temp file renamed into place when complete; the parent
then adds it to ``manifest.json`` (:mod:`ddpwm.data.manifest`). Episode i uses env seed
``SeedSequence([seed, i])``, so a dataset does not depend on sharding or workers.

Resuming: a rerun with the same settings removes temp files of interrupted runs, keeps every shard that checks
out in full (its manifest sha256, every message) and collects the rest; a damaged shard is moved aside to
``<name>.corrupt`` and collected again (:mod:`ddpwm.data.resume`). SIGINT or SIGTERM stops the workers within
seconds, keeps only whole shards and exits non-zero saying how to resume; workers whose parent is killed
(SIGKILL) notice and exit within seconds.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ddpwm.data import format as fmt
from ddpwm.data import manifest as mf
from ddpwm.data.resume import check_existing_shard, read_manifest_for_resume, remove_stale_temp_files
from ddpwm.data.workers import Interrupted, StopSignals, exit_code, hold_stop, run_tasks
from ddpwm.data.writer import ShardWriter, dataset_record

log = logging.getLogger(__name__)

_ENV = None  # (env id + kwargs, env): the worker's env, made once per process and task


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
    return record_episode(env, index, seed, episode_length,
                          lambda: env.unwrapped.data_policy(np.random.default_rng(seed)))


def record_episode(env, index: int, seed: int, steps: int, make_policy: Callable[[], Callable[[Any], Any]],
                   start_state: np.ndarray | None = None) -> fmt.Episode:
    """Reset ``env`` with ``seed`` (into ``start_state`` when given), then run ``make_policy()`` (built after the
    reset; ``policy(obs) -> action``) for ``steps`` env steps or until the env terminates, recording every frame:
    the one loop behind a collected episode (:func:`rollout`) and a replayed one (:mod:`ddpwm.planning.aggregate`)."""
    task = env.unwrapped
    obs, info = env.reset(seed=seed, options=None if start_state is None else {"state": start_state})
    policy = make_policy()
    images, proprio, states, actions = [obs["visual"]], [obs["proprio"]], [_state(task, info)], []
    for _ in range(steps):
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


def write_collected_shard(path: str, meta: dict[str, Any], indices: list[int], episode_length: int,
                          progress: Callable[[int], None] | None = None,
                          commit: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Roll out episodes ``indices``, write them to ``path`` (atomically) and return the shard's manifest entry;
    runs in a worker process (or in this one with ``workers=0``). ``progress(1)`` after each episode;
    ``commit(entry)`` once the shard is in place, before a stop signal can end the process."""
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
            if progress is not None:
                progress(1)
        with hold_stop():  # a finished shard is renamed into place and recorded, or neither
            w.close()
            entry = mf.shard_entry(path, indices, w.frames)
            if commit is not None:
                commit(entry)
    return entry


def check_settings(episodes: int, episode_length: int, shard_size: int, workers: int) -> None:
    """Refuse impossible settings before any env is made, naming the setting and its range."""
    for name, value, low, what in (
            ("episodes", episodes, 1, "episodes to collect"),
            ("episode_length", episode_length, 1, "env steps per episode; an episode holds episode_length + 1 "
                                                  "frames"),
            ("shard_size", shard_size, 1, "episodes per shard"),
            ("workers", workers, 0, "worker processes; 0 collects in this process")):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{name}={value!r}: must be an integer >= {low} ({what})")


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
    ``workers=0`` collects in this process. SIGINT/SIGTERM raise :class:`~ddpwm.data.workers.Interrupted`
    (a ``KeyboardInterrupt``) once the workers are stopped; the shards finished by then are kept and listed in
    the manifest."""
    from tqdm.auto import tqdm

    check_settings(episodes, episode_length, shard_size, workers)
    out = Path(output_dir)
    with StopSignals() as stop:
        out.mkdir(parents=True, exist_ok=True)
        remove_stale_temp_files(out)
        meta = probe_record(env, dict(env_kwargs or {}), frameskip, seed)
        plan = shard_plan(episodes, shard_size)
        old = read_manifest_for_resume(out)
        listed = {} if old is None else {s["name"]: s for s in old["shards"]}
        manifest = mf.new_manifest(meta, planned_episodes=episodes)
        todo = []
        for k, indices in enumerate(plan):
            path = shard_path(out, k)
            entry = check_existing_shard(path, meta, indices, listed.get(path.name)) if path.exists() else None
            if entry is None:
                todo.append((k, indices))
            else:
                mf.set_shard(manifest, entry)
        planned = {shard_path(out, k) for k in range(len(plan))}
        extra = sorted(p.name for p in out.glob("shard_*.mcap") if p not in planned)
        if extra:
            raise ValueError(f"{out}: holds shards beyond the {len(plan)} planned for episodes={episodes}, "
                             f"shard_size={shard_size}: {extra}; use the same settings or another output_dir")
        mf.write_manifest(out, manifest)  # the verified shards, also when none is left to collect

        def finished(k: int, entry: dict[str, Any]) -> None:
            mf.set_shard(manifest, entry)
            mf.write_manifest(out, manifest)

        bar = tqdm(total=episodes, initial=manifest["episodes"], desc=f"collecting {meta['env_id']}", unit="ep",
                   disable=not progress)
        try:
            if workers <= 0:
                for k, indices in todo:
                    write_collected_shard(str(shard_path(out, k)), meta, indices, episode_length,
                                          progress=bar.update, commit=lambda entry, k=k: finished(k, entry))
            elif todo:
                tasks = [(k, (str(shard_path(out, k)), meta, ix, episode_length)) for k, ix in todo]
                run_tasks(write_collected_shard, tasks, workers, stop, on_done=finished, on_tick=bar.update,
                          describe=lambda k: shard_path(out, k).name)
        except Interrupted as e:
            remove_stale_temp_files(out)  # left only by a worker that had to be killed
            raise Interrupted(e.signum, f"{e}; {len(manifest['shards'])} of {len(plan)} shards of {out} are "
                                        f"complete ({manifest['episodes']} of {episodes} episodes), each kept and "
                                        f"listed in {mf.MANIFEST_NAME}") from None
        finally:
            bar.close()
    return [shard_path(out, k) for k in range(len(plan))]


def main() -> None:
    import hydra
    from omegaconf import DictConfig, OmegaConf

    from ddpwm.conf import config_dir

    conf_dir = str(config_dir())

    @hydra.main(version_base="1.3", config_path=conf_dir, config_name="collect")
    def _run(cfg: DictConfig) -> None:
        if cfg.output_dir is None:
            raise ValueError("output_dir is required: python -m ddpwm.data.collect env=wall output_dir=DIR")
        kwargs = OmegaConf.to_container(cfg.env.kwargs, resolve=True)
        t0 = time.perf_counter()
        try:
            shards = collect(env=cfg.env.name, episodes=cfg.episodes, output_dir=cfg.output_dir,
                             episode_length=cfg.episode_length, env_kwargs=kwargs, shard_size=cfg.shard_size,
                             workers=cfg.workers, seed=cfg.seed, frameskip=cfg.env.frameskip, progress=cfg.progress)
        except KeyboardInterrupt as e:  # SIGINT/SIGTERM (Interrupted) or a Ctrl-C outside the handlers
            command = shlex.join(["python", "-m", "ddpwm.data.collect", *sys.argv[1:]])
            print(f"collection stopped: {e or 'interrupted'}. Only whole shards were kept; run the same command "
                  f"again to resume:\n  {command}", file=sys.stderr, flush=True)
            sys.exit(exit_code(e))
        log.info("%d shards in %s (%.1f s)", len(shards), cfg.output_dir, time.perf_counter() - t0)

    _run()


if __name__ == "__main__":
    main()

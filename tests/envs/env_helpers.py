"""Helpers shared by the env tests (imported as a plain module: pytest puts this folder on sys.path)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest


def policy_rollout(env, seed: int, policy_seed: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Reset ``env`` with ``seed`` and run its data policy (seeded ``policy_seed``) for ``steps`` steps:
    the visited states (steps + 1, S) and frames (steps + 1, H, W, 3)."""
    obs, info = env.reset(seed=seed)
    policy = env.data_policy(np.random.default_rng(policy_seed))
    states, frames = [info["state"]], [obs["visual"]]
    for _ in range(steps):
        obs, _, _, _, info = env.step(policy(obs))
        states.append(info["state"])
        frames.append(obs["visual"])
    return np.stack(states), np.stack(frames)


def deterministic_mpm_env(request, env_id: str, image_size: int):
    """A deterministic MPM env for a whole test module (its kernels compile once), with the taichi kernel cache in
    pytest's cache folder; use as the body of a module-scoped fixture (``yield from``)."""
    from ddpwm.envs.mpm import ti_init

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DDPWM_CACHE_DIR", str(request.config.cache.mkdir("ddpwm")))
        ti_init("cpu", deterministic=True)
        yield gym.make(env_id, image_size=image_size, deterministic=True).unwrapped

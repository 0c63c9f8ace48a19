"""The evaluation's tasks and episodes: the bare env the MPC loop acts in, and DINO-WM's seeded instances."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import gymnasium as gym
import numpy as np

from ddpwm.envs import env_id as resolve_env_id
from ddpwm.envs.base import TaskEnv


def make_env(env_id: str, env_kwargs: Mapping[str, Any] | None = None) -> TaskEnv:
    """The bare ddpwm task (no gymnasium wrappers: the planner needs ``get_state``/``set_state``)."""
    env = gym.make(resolve_env_id(env_id), disable_env_checker=True, **dict(env_kwargs or {})).unwrapped
    if not isinstance(env, TaskEnv):
        raise TypeError(f"{env_id} is not a ddpwm TaskEnv (got {type(env).__name__})")
    return env


@dataclass
class Instance:
    """One evaluation episode: where it starts, what it must reach, and the goal observation."""

    index: int
    seed: int
    start_state: np.ndarray
    goal_state: np.ndarray
    goal_visual: np.ndarray  # (S, S, 3) uint8
    goal_proprio: np.ndarray  # (P,)
    goal_info: dict[str, Any] = field(default_factory=dict)  # the env's info dict at the goal (its full state)
    # (goal_steps, A) env actions that reach the goal from the start (a replayed held-out segment), else None
    reference_actions: np.ndarray | None = None


def episode_seed(seed: int, n: int) -> int:
    """DINO-WM's per-episode seed: ``seed * n + 1`` for episode n.

    That rule gives every episode the same seed when ``seed`` is 0, so seed 0 is refused rather than silently
    evaluating one instance ``episodes`` times.
    """
    if seed == 0:
        raise ValueError("planning seed 0 makes every episode seed 1 (DINO-WM's seed * n + 1): use a seed >= 1")
    return seed * n + 1


#: draws of a start and goal before an evaluation gives up finding one whose goal the start does not already meet
MAX_DRAWS = 100


def sample_instance(
    env: TaskEnv, index: int, seed: int, dataset: Any | None = None, goal_steps: int | None = None,
    redraw_solved: bool = True,
) -> Instance:
    """Episode ``index`` of an evaluation seeded with ``seed``.

    With ``dataset`` (a ``ddpwm.data.TrajectoryDataset`` of held-out trajectories) and ``goal_steps``
    (= frameskip * goal_H, 25 for Push-T): a random segment of ``goal_steps + 1`` frames, its first state is the
    start and the state reached by replaying its actions in the env is the goal (DINO-WM's Push-T protocol).
    Otherwise ``env.sample_start_goal`` (PointMaze/Wall random states, Rope/Granular goal shapes).

    ``redraw_solved``: on a task scored by success, a start that already meets its goal (``env.eval_state``) is
    not a planning problem -- doing nothing would solve it -- and is drawn again from the same generator (DINO-WM
    keeps such instances: ``False``). Instances whose start does not meet the goal are the same either way.
    """
    ep_seed = episode_seed(seed, index)
    rng = np.random.default_rng(ep_seed)
    check = redraw_solved and env.primary_metric == "success_rate"
    for _ in range(MAX_DRAWS):
        start, goal, reference = _draw(env, rng, ep_seed, dataset, goal_steps)
        if not (check and env.eval_state(goal, start)["success"]):
            break
    else:
        raise ValueError(f"episode {index} (seed {ep_seed}): {MAX_DRAWS} draws of a start and goal all met the goal "
                         f"at the start; the goals are too close for this task's success test (a longer goal "
                         f"horizon, or redraw_solved=False to keep such instances)")
    obs, info = env.reset(seed=ep_seed, options={"state": goal})
    goal = env.get_state()
    return Instance(index, ep_seed, np.asarray(start), goal, obs["visual"].copy(), np.asarray(obs["proprio"]).copy(),
                    dict(info), reference)


def _draw(env: TaskEnv, rng: np.random.Generator, ep_seed: int, dataset: Any | None,
          goal_steps: int | None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """One (start, goal, reference actions) triple: a replayed held-out segment (``dataset`` and ``goal_steps``;
    the reference is its actions) or the env's own pair (no reference)."""
    if not (dataset is not None and goal_steps):
        return (*env.sample_start_goal(rng), None)
    lengths = np.asarray(dataset.episode_lengths)
    eligible = np.flatnonzero(lengths >= goal_steps + 1)
    if eligible.size == 0:
        raise ValueError(
            f"dataset has no episode with >= {goal_steps + 1} frames for goal_steps={goal_steps} "
            f"(longest: {int(lengths.max()) if lengths.size else 0})"
        )
    ep = dataset.episode(int(rng.choice(eligible)))
    t0 = int(rng.integers(0, len(ep.images) - goal_steps))
    start = np.asarray(ep.states[t0], dtype=np.float64)
    env.reset(seed=ep_seed, options={"state": start})
    reference = np.asarray(ep.actions[t0 : t0 + goal_steps], dtype=np.float64)  # (goal_steps, A)
    for a in reference:
        env.step(a)
    return start, env.get_state(), reference

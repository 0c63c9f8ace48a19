"""Closed-loop model-predictive control: plan with a world model, act in the real env, re-plan.

``MPCEvaluator`` is the rollout-evaluation object of plan.py and the training callback (in the manner of
diffusion_policy's env runners): fixed seeds, several episodes planned at once (episodes x samples in one
batched rollout), a fixed step budget per episode, a few recorded episodes as videos, and a logger-ready
metrics dict.

One decision for a batch of active episodes:
  1. encode the current observation and, once per episode, the goal. DINO-WM plans from the current frame
     alone (``history=1``); ``history=h`` feeds the last h observed frames (model-step spacing) and the
     actions executed between them;
  2. optionally build the sparse MPC cost mask from the current and goal images (Eq. 4);
  3. optimise the action sequence with the planner, every candidate scored by ``goal_cost`` on the last
     frame of ``WorldModel.rollout``;
  4. execute the first ``n_exec`` model steps (each ``frameskip`` env actions), de-normalised with the
     checkpoint's statistics and clipped to the env's bounds; stop an episode at success or when its step
     budget (env steps) is spent.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import gymnasium as gym
import numpy as np
import torch
from tqdm.auto import tqdm

from ddpwm.envs import env_id as resolve_env_id
from ddpwm.envs.base import TaskEnv
from ddpwm.planning.cost import cost_mask, goal_cost
from ddpwm.planning.video import side_by_side, write_video

log = logging.getLogger(__name__)

Decoder = Callable[[dict[str, torch.Tensor]], torch.Tensor]


def make_env(env_id: str, env_kwargs: Mapping[str, Any] | None = None) -> TaskEnv:
    """The bare ddpwm task (no gymnasium wrappers: the planner needs ``get_state``/``set_state``)."""
    env = gym.make(resolve_env_id(env_id), disable_env_checker=True, **dict(env_kwargs or {})).unwrapped
    if not isinstance(env, TaskEnv):
        raise TypeError(f"{env_id} is not a ddpwm TaskEnv (got {type(env).__name__})")
    return env


def check_count(name: str, value: Any, minimum: int = 1, null_means: str | None = None) -> int:
    """``value`` as an ``int >= minimum``, else a ``ValueError`` naming the setting, the value and the range.

    The one check of the evaluation's counts (episodes, step budget, history, ...). ``null_means`` (e.g.
    ``"the task's default (env.eval_episodes = 50)"``) adds to the message what ``null`` gives, for settings
    where ``null`` is allowed: 0 and negative values are refused, never read as "unset". Integral
    floats (``2.0``) are accepted; fractions, booleans and text are not.
    """
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if isinstance(value, (float, np.floating)) and math.isfinite(value) and float(value).is_integer():
        value, ok = int(value), True
    if not ok or value < minimum:
        alt = f", or null for {null_means}" if null_means else ""
        raise ValueError(f"{name}={value!r} is invalid: {name} must be an integer >= {minimum}{alt}")
    return int(value)


# --------------------------------------------------------------------------------------------- instances


@dataclass
class Instance:
    """One evaluation episode: where it starts, what it must reach, and the goal observation."""

    index: int
    seed: int
    start_state: np.ndarray
    goal_state: np.ndarray
    goal_visual: np.ndarray  # (S, S, 3) uint8
    goal_proprio: np.ndarray  # (P,)


def episode_seed(seed: int, n: int) -> int:
    """DINO-WM's per-episode seed: ``seed * n + 1`` for episode n.

    That rule gives every episode the same seed when ``seed`` is 0, so seed 0 is refused rather than silently
    evaluating one instance ``episodes`` times.
    """
    if seed == 0:
        raise ValueError("planning seed 0 makes every episode seed 1 (DINO-WM's seed * n + 1): use a seed >= 1")
    return seed * n + 1


def sample_instance(
    env: TaskEnv, index: int, seed: int, dataset: Any | None = None, goal_steps: int | None = None
) -> Instance:
    """Episode ``index`` of an evaluation seeded with ``seed``.

    With ``dataset`` (a ``ddpwm.data.TrajectoryDataset`` of held-out trajectories) and ``goal_steps``
    (= frameskip * goal_H, 25 for Push-T): a random segment of ``goal_steps + 1`` frames, its first state is the
    start and the state reached by replaying its actions in the env is the goal (DINO-WM's Push-T protocol).
    Otherwise ``env.sample_start_goal`` (PointMaze/Wall random states, Rope/Granular goal shapes).
    """
    ep_seed = episode_seed(seed, index)
    rng = np.random.default_rng(ep_seed)
    if dataset is not None and goal_steps:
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
        for a in ep.actions[t0 : t0 + goal_steps]:
            env.step(np.asarray(a, dtype=np.float64))
        goal = env.get_state()
    else:
        start, goal = env.sample_start_goal(rng)
    obs, _ = env.reset(seed=ep_seed, options={"state": goal})
    goal = env.get_state()
    return Instance(index, ep_seed, np.asarray(start), goal, obs["visual"].copy(), np.asarray(obs["proprio"]).copy())


# --------------------------------------------------------------------------------------------- normalisation


@dataclass
class Normalizer:
    """Z-scoring of actions and proprio with the training split's statistics (``dm.stats``)."""

    action_mean: np.ndarray  # (A,) per env-action dim
    action_std: np.ndarray
    proprio_mean: np.ndarray  # (P,)
    proprio_std: np.ndarray

    @classmethod
    def from_stats(cls, stats: Mapping[str, Sequence[float]]) -> "Normalizer":
        missing = [k for k in ("action_mean", "action_std", "proprio_mean", "proprio_std") if k not in stats]
        if missing:
            raise ValueError(f"normalisation stats lack {missing} (have {sorted(stats)})")
        return cls(*(np.asarray(stats[k], dtype=np.float64) for k in ("action_mean", "action_std", "proprio_mean", "proprio_std")))

    def proprio(self, p: np.ndarray) -> np.ndarray:
        return ((np.asarray(p, dtype=np.float64) - self.proprio_mean) / self.proprio_std).astype(np.float32)

    def model_action(self, env_actions: np.ndarray) -> np.ndarray:
        """Env actions (frameskip, A) -> one normalised model-step action (frameskip * A,)."""
        return ((np.asarray(env_actions, dtype=np.float64) - self.action_mean) / self.action_std).reshape(-1).astype(np.float32)

    def env_actions(self, a: torch.Tensor | np.ndarray, frameskip: int) -> np.ndarray:
        """Normalised model-step actions (..., frameskip * A) -> env actions (..., frameskip, A), de-normalised."""
        a = np.asarray(a.detach().cpu() if isinstance(a, torch.Tensor) else a, dtype=np.float64)
        A = self.action_mean.shape[0]
        a = a.reshape(*a.shape[:-1], frameskip, A)
        return a * self.action_std + self.action_mean


# --------------------------------------------------------------------------------------------- objective


def chunked_rollout(
    model: Any, z0: dict[str, torch.Tensor], actions: torch.Tensor, hist: torch.Tensor | None = None,
    max_batch: int | None = None,
) -> dict[str, torch.Tensor]:
    """``model.rollout`` over (M, ...) rows in chunks of ``max_batch`` rows (all at once by default)."""
    M = actions.shape[0]
    step = max_batch or M

    def one(i: int) -> dict[str, torch.Tensor]:
        z = {k: v[i : i + step] for k, v in z0.items()}
        if hist is None:
            return model.rollout(z, actions[i : i + step])
        return model.rollout(z, actions[i : i + step], hist_actions=hist[i : i + step])

    outs = [one(i) for i in range(0, M, step)]
    return outs[0] if len(outs) == 1 else {k: torch.cat([o[k] for o in outs]) for k in outs[0]}


def rollout_cost(
    model: Any,
    z0: dict[str, torch.Tensor],
    z_goal: dict[str, torch.Tensor],
    mask: torch.Tensor | None,
    alpha: float,
    hist: torch.Tensor | None = None,
    max_batch: int | None = None,
) -> Callable[[torch.Tensor], torch.Tensor]:
    """The planner's objective for B problems: actions (B, S, H, Da) -> cost (B, S).

    z0 (B, h, ...) the observed history, z_goal (B, 1, ...) the goal, mask (B, N) the cost mask or None,
    hist (B, h - 1, Da) the actions between the observed frames. All B x S candidates go through one rollout
    (or chunks of ``max_batch`` rows); the cost is ``goal_cost`` on the last predicted frame.
    """

    def cost(actions: torch.Tensor) -> torch.Tensor:
        B, S, H, Da = actions.shape
        rep = lambda t: t.repeat_interleave(S, dim=0)  # (B, ...) -> (B * S, ...), problem-major
        z = chunked_rollout(
            model, {k: rep(v) for k, v in z0.items()}, actions.reshape(B * S, H, Da),
            None if hist is None else rep(hist), max_batch,
        )
        last = {k: z[k][:, -1] for k in ("visual", "proprio")}  # (B * S, N, D), (B * S, Dp)
        goal = {k: rep(z_goal[k][:, -1]) for k in ("visual", "proprio")}
        return goal_cost(last, goal, None if mask is None else rep(mask), alpha).reshape(B, S)

    return cost


# --------------------------------------------------------------------------------------------- evaluator


@dataclass
class EpisodeRecord:
    """Outcome of one closed-loop episode."""

    index: int
    seed: int
    success: bool
    env_steps: int
    decisions: int
    final: dict[str, float]  # eval_state of the final state (distances, chamfer, ...)
    actions: list[list[float]] = field(default_factory=list)  # the env actions executed (clipped)
    video: str | None = None


@dataclass
class _Slot:
    inst: Instance
    env: TaskEnv
    obs: dict[str, np.ndarray]
    z_goal: dict[str, torch.Tensor]
    generator: torch.Generator
    history: list[dict[str, np.ndarray]] = field(default_factory=list)  # observations at model-step boundaries
    history_states: list[np.ndarray] = field(default_factory=list)  # their simulator states (uses_true_state models)
    hist_actions: list[np.ndarray] = field(default_factory=list)  # executed normalised model-step actions
    actions: list[list[float]] = field(default_factory=list)
    warm_start: torch.Tensor | None = None  # the planned actions not executed (n_exec < horizon), shifted
    steps: int = 0
    decisions: int = 0
    success: bool = False
    done: bool = False
    record: bool = False
    frames: list[np.ndarray] = field(default_factory=list)


class MPCEvaluator:
    """Seeded closed-loop evaluation of a world model on one task (see the module docstring).

    Args:
        env_id: task name or gymnasium id; ``env_kwargs`` are passed to it (e.g. ``image_size``).
        planner: a ``CEMPlanner`` or ``GradientPlanner``; its ``horizon`` is the planning horizon.
        stats: action/proprio normalisation of the checkpoint (``meta["stats"]``).
        frameskip: env steps per model step (the checkpoint's).
        episodes, seed: ``episodes`` instances with DINO-WM's seeds (``seed * n + 1``).
        step_budget: env steps per episode (DINO-WM replans without a limit; every number here has one).
        n_exec: model steps executed per decision (DINO-WM: all 5 planned).
        history: observed frames given to the model at each decision (DINO-WM: 1, the current frame).
        alpha: proprio weight of the cost; ``use_cost_mask``/``mask_threshold``/``mask_dilation``: Eq. 4.
        batch_episodes: episodes planned at once; ``max_rollout_batch`` splits a rollout into chunks.
        record_videos: the first this many episodes are recorded; ``decoder`` adds the imagined frames.
        dataset, goal_steps: Push-T goals from held-out trajectories (see ``sample_instance``).
    """

    def __init__(
        self,
        env_id: str,
        planner: Any,
        stats: Mapping[str, Sequence[float]],
        frameskip: int,
        episodes: int = 50,
        seed: int = 99,
        step_budget: int = 50,
        n_exec: int = 5,
        history: int = 1,
        alpha: float = 1.0,
        use_cost_mask: bool = True,
        mask_threshold: float = 0.1,
        mask_dilation: int = 1,
        batch_episodes: int = 10,
        max_rollout_batch: int | None = None,
        record_videos: int = 3,
        env_kwargs: Mapping[str, Any] | None = None,
        dataset: Any | None = None,
        goal_steps: int | None = None,
        decoder: Decoder | None = None,
        device: str | torch.device = "cpu",
        progress: bool = True,
        video_fps: int = 10,
    ) -> None:
        if not 1 <= n_exec <= planner.horizon:
            raise ValueError(f"n_exec must be in [1, horizon={planner.horizon}], got {n_exec}")
        episodes, history, step_budget, batch_episodes, frameskip = (
            check_count(name, v) for name, v in (("episodes", episodes), ("history", history),
                                                 ("step_budget", step_budget), ("batch_episodes", batch_episodes),
                                                 ("frameskip", frameskip)))
        record_videos = check_count("record_videos", record_videos, minimum=0)
        if max_rollout_batch is not None:
            max_rollout_batch = check_count("max_rollout_batch", max_rollout_batch, null_means="one rollout call")
        self.env_id = resolve_env_id(env_id)
        self.env_kwargs = dict(env_kwargs or {})
        self.planner = planner
        self.norm = Normalizer.from_stats(stats)
        self.frameskip = frameskip
        self.episodes = episodes
        self.seed = seed
        self.step_budget = step_budget
        self.n_exec = n_exec
        self.history = history
        self.alpha = alpha
        self.use_cost_mask = use_cost_mask
        self.mask_threshold = mask_threshold
        self.mask_dilation = mask_dilation
        self.batch_episodes = batch_episodes
        self.max_rollout_batch = max_rollout_batch
        self.record_videos = record_videos
        self.dataset = dataset
        self.goal_steps = goal_steps
        self.decoder = decoder
        self.device = torch.device(device)
        self.progress = progress
        self.video_fps = video_fps
        self._envs: list[TaskEnv] = []
        self._track_states = False  # set per run: keep the history frames' states for uses_true_state models

    # ---------------------------------------------------------------- settings
    def settings(self) -> dict[str, Any]:
        """Every setting of this evaluation, for results.json and logs."""
        p = self.planner
        planner = {"type": type(p).__name__, **{k: getattr(p, k) for k in ("horizon", "num_samples", "num_elites", "iterations", "init_std", "lr") if hasattr(p, k)}}
        return {
            "env_id": self.env_id,
            "env_kwargs": self.env_kwargs,
            "episodes": self.episodes,
            "seed": self.seed,
            "episode_seeds": "seed * n + 1",
            "step_budget_env_steps": self.step_budget,
            "frameskip": self.frameskip,
            "n_exec": self.n_exec,
            "history": self.history,
            "alpha": self.alpha,
            "cost_mask": {"enabled": self.use_cost_mask, "threshold": self.mask_threshold, "dilation": self.mask_dilation},
            "batch_episodes": self.batch_episodes,
            "goal": "dataset segment replay" if self.dataset is not None and self.goal_steps else "env.sample_start_goal",
            "goal_steps": self.goal_steps if self.dataset is not None else None,
            "planner": planner,
        }

    # ---------------------------------------------------------------- model glue
    def _check_model(self, model: Any, env: TaskEnv) -> None:
        expected = self.frameskip * env.action_dim
        if getattr(model, "action_dim", expected) != expected:
            raise ValueError(
                f"world model action_dim {model.action_dim} != frameskip {self.frameskip} x {env.name} action_dim "
                f"{env.action_dim} = {expected}"
            )
        if self.history > getattr(model, "num_hist", self.history):
            raise ValueError(f"history {self.history} exceeds the world model's num_hist {model.num_hist}")
        if getattr(model, "proprio_dim", env.proprio_dim) != env.proprio_dim:
            raise ValueError(f"world model proprio_dim {model.proprio_dim} != {env.name} proprio_dim {env.proprio_dim}")
        if self.norm.action_mean.shape != (env.action_dim,) or self.norm.proprio_mean.shape != (env.proprio_dim,):
            raise ValueError(
                f"normalisation stats have {self.norm.action_mean.shape[0]} action / {self.norm.proprio_mean.shape[0]}"
                f" proprio dims; {env.name} has {env.action_dim} / {env.proprio_dim}"
            )

    def _encode(self, model: Any, visual: np.ndarray, proprio: np.ndarray,
                states: np.ndarray | None = None) -> dict[str, torch.Tensor]:
        """(B, h, S, S, 3) uint8 images + raw (B, h, P) proprio -> z (B, h, ...).

        A model with ``uses_true_state = True`` (a privileged one: the simulator as a model in
        ``ddpwm.analysis.oracle_plan``) also gets the frames' simulator states, (B, h, state_dim), as ``state=``.
        """
        v = torch.as_tensor(np.ascontiguousarray(visual)).permute(0, 1, 4, 2, 3).to(self.device)  # (B, h, 3, S, S)
        p = torch.as_tensor(self.norm.proprio(proprio)).to(self.device)  # (B, h, P)
        if getattr(model, "uses_true_state", False):
            if states is None:
                raise ValueError("a uses_true_state model needs the frames' simulator states")
            return model.encode(v, p, state=torch.as_tensor(np.asarray(states, dtype=np.float64)))
        return model.encode(v, p)

    # ---------------------------------------------------------------- loop
    def _decide(self, model: Any, slots: list[_Slot]) -> tuple[torch.Tensor, dict[str, torch.Tensor] | None]:
        """Plan for the active episodes; returns normalised actions (B, H, Da) and the imagined rollout."""
        h = min(self.history, *(len(s.history) for s in slots))
        frames = [s.history[-h:] for s in slots]
        states = None
        if self._track_states:
            states = np.stack([np.stack(s.history_states[-h:]) for s in slots])  # (B, h, state_dim)
        z0 = self._encode(
            model,
            np.stack([[f["visual"] for f in fr] for fr in frames]),  # (B, h, S, S, 3)
            np.stack([[f["proprio"] for f in fr] for fr in frames]),  # (B, h, P)
            states,
        )
        hist = None
        if h > 1:
            hist = torch.as_tensor(np.stack([np.stack(s.hist_actions[-(h - 1):]) for s in slots])).to(self.device)
        visual = np.stack([s.obs["visual"] for s in slots])
        z_goal = {k: torch.cat([s.z_goal[k] for s in slots]) for k in ("visual", "proprio")}
        mask = None
        if self.use_cost_mask:
            grid = math.isqrt(z0["visual"].shape[-2])
            if grid * grid != z0["visual"].shape[-2]:
                raise ValueError(f"cost mask needs a square patch grid, got {z0['visual'].shape[-2]} tokens")
            goal_img = np.stack([s.inst.goal_visual for s in slots])
            mask = cost_mask(visual, goal_img, grid, self.mask_threshold, self.mask_dilation).to(self.device)
        init_mean = None
        if any(s.warm_start is not None for s in slots):
            zeros = torch.zeros(self.planner.horizon, model.action_dim)
            init_mean = torch.stack([zeros if s.warm_start is None else s.warm_start for s in slots])
        result = self.planner.plan(
            rollout_cost(model, z0, z_goal, mask, self.alpha, hist, self.max_rollout_batch),
            batch=len(slots),
            action_dim=model.action_dim,
            init_mean=init_mean,
            generator=[s.generator for s in slots],
            device=self.device,
        )
        if self.n_exec < self.planner.horizon:  # DINO-WM warm-starts the next plan with the unexecuted actions
            for s, a in zip(slots, result.actions.detach().cpu()):
                s.warm_start = torch.cat([a[self.n_exec :], torch.zeros(self.n_exec, a.shape[-1])])
        imagined = None
        if self.decoder is not None and any(s.record for s in slots):
            with torch.no_grad():
                imagined = chunked_rollout(model, z0, result.actions, hist, self.max_rollout_batch)
        return result.actions, imagined

    def _frame(self, slot: _Slot, imagined: np.ndarray | None) -> np.ndarray:
        panels = [slot.obs["visual"], slot.inst.goal_visual]
        if imagined is not None:
            panels.append(imagined)
        return side_by_side(panels, height=slot.obs["visual"].shape[0])

    def _decode(self, z: dict[str, torch.Tensor], row: int) -> np.ndarray:
        """Decoded imagined frames of one episode: (H, S, S, 3) uint8."""
        with torch.no_grad():
            img = self.decoder({k: v[row : row + 1] for k, v in z.items()})[0]  # (H, 3, h, w)
        if img.dtype != torch.uint8:
            img = (img.float().clamp(0, 1) * 255).round().to(torch.uint8)
        return img.permute(0, 2, 3, 1).cpu().numpy()

    def _execute(self, slot: _Slot, actions: torch.Tensor, imagined: np.ndarray | None) -> None:
        """Run the first n_exec planned model steps of one episode in its env (within its budget)."""
        env = slot.env
        low, high = env.action_space.low, env.action_space.high
        env_actions = self.norm.env_actions(actions[: self.n_exec], self.frameskip)  # (n_exec, frameskip, A)
        for t in range(self.n_exec):
            clipped = np.clip(env_actions[t], low, high)  # (frameskip, A)
            for a in clipped:
                if slot.steps >= self.step_budget:
                    return
                slot.obs, _, terminated, _, _ = env.step(a)
                slot.actions.append(a.tolist())
                slot.steps += 1
                if slot.record:
                    slot.frames.append(self._frame(slot, None if imagined is None else imagined[t]))
                if terminated:
                    slot.done = True
                    return
            # a completed model step: its end frame and the action actually executed join the history
            slot.history = (slot.history + [slot.obs])[-self.history :]
            if self._track_states:
                slot.history_states = (slot.history_states + [env.get_state()])[-self.history :]
            slot.hist_actions = (slot.hist_actions + [self.norm.model_action(clipped)])[-self.history :]

    def _envs_for(self, n: int) -> list[TaskEnv]:
        while len(self._envs) < n:
            self._envs.append(make_env(self.env_id, self.env_kwargs))
        return self._envs[:n]

    @torch.no_grad()
    def run(self, model: Any, out_dir: str | Path | None = None, episodes: int | None = None) -> dict[str, Any]:
        """Evaluate ``model`` (a ``WorldModel``: ``encode``, ``rollout``, ``action_dim``) closed-loop.

        Returns ``{"metrics": logger-ready dict, "episodes": [EpisodeRecord as dict], "decision_times": [...],
        "settings": ..., "videos": [paths]}``. Videos go to ``out_dir/videos`` (not written without ``out_dir``;
        the frames are then returned under ``"video_frames"``).
        """
        n_episodes = self.episodes if episodes is None else check_count("episodes", episodes)
        was_training = getattr(model, "training", False)
        if hasattr(model, "eval"):
            model.eval()
        self._track_states = bool(getattr(model, "uses_true_state", False))
        records: list[EpisodeRecord] = []
        decision_times: list[dict[str, float]] = []
        video_frames: dict[int, list[np.ndarray]] = {}
        videos: list[str] = []
        bar_ep = tqdm(total=n_episodes, desc="episodes", disable=not self.progress, position=0)
        bar_dec = tqdm(desc="decisions", unit="dec", disable=not self.progress, position=1, leave=False)
        try:
            for start in range(0, n_episodes, self.batch_episodes):
                idx = list(range(start, min(start + self.batch_episodes, n_episodes)))
                envs = self._envs_for(len(idx))
                self._check_model(model, envs[0])
                slots = []
                for i, env in zip(idx, envs):
                    inst = sample_instance(env, i, self.seed, self.dataset, self.goal_steps)
                    obs, _ = env.reset(seed=inst.seed, options={"state": inst.start_state})
                    z_goal = self._encode(model, inst.goal_visual[None, None], inst.goal_proprio[None, None],
                                          np.asarray(inst.goal_state)[None, None])
                    slot = _Slot(inst, env, obs, z_goal, torch.Generator().manual_seed(inst.seed), history=[obs],
                                 record=i < self.record_videos,
                                 history_states=[env.get_state()] if self._track_states else [])
                    if slot.record:
                        slot.frames.append(self._frame(slot, None if self.decoder is None else np.zeros_like(obs["visual"])))
                    slots.append(slot)
                while active := [s for s in slots if not s.done]:
                    t0 = time.perf_counter()
                    actions, imagined = self._decide(model, active)
                    dt = time.perf_counter() - t0
                    decision_times.append({"seconds": dt, "episodes": len(active)})
                    bar_dec.update(1)
                    bar_dec.set_postfix(active=len(active), sec=f"{dt:.2f}")
                    for row, s in enumerate(active):
                        frames = None
                        if imagined is not None and s.record:
                            frames = self._decode(imagined, row)
                        self._execute(s, actions[row], frames)
                        s.decisions += 1
                        ev = s.env.eval_state(s.inst.goal_state, s.env.get_state())
                        s.success = s.success or bool(ev["success"])
                        stop_at_success = s.env.primary_metric == "success_rate" and s.success
                        if stop_at_success or s.steps >= self.step_budget:
                            s.done = True
                        if s.done:
                            records.append(self._record(s, ev, out_dir, videos, video_frames))
                            bar_ep.update(1)
        finally:
            bar_dec.close()
            bar_ep.close()
            if was_training and hasattr(model, "train"):
                model.train()
        records.sort(key=lambda r: r.index)
        env_metric = self._envs[0].primary_metric if self._envs else "success_rate"
        out = {
            "metrics": self._metrics(records, decision_times, env_metric),
            "episodes": [r.__dict__ for r in records],
            "decision_times": decision_times,
            "settings": self.settings(),
            "videos": videos,
        }
        if out_dir is None:
            out["video_frames"] = video_frames
        return out

    def _record(self, s: _Slot, ev: Mapping[str, Any], out_dir, videos: list[str], video_frames: dict) -> EpisodeRecord:
        final = {k: float(v) for k, v in ev.items() if k != "success" and np.isscalar(v)}
        rec = EpisodeRecord(s.inst.index, s.inst.seed, s.success, s.steps, s.decisions, final, s.actions)
        if s.record and s.frames:
            if out_dir is not None:
                tag = "success" if s.success else "failure"
                path = write_video(Path(out_dir) / "videos" / f"episode_{s.inst.index:03d}_{tag}.mp4", s.frames, self.video_fps)
                rec.video = str(path)
                videos.append(str(path))
            else:
                video_frames[s.inst.index] = s.frames
        s.frames = []
        return rec

    def _metrics(self, records: list[EpisodeRecord], times: list[dict[str, float]], primary: str) -> dict[str, float]:
        secs = np.array([t["seconds"] for t in times]) if times else np.zeros(1)
        per_ep = np.array([t["seconds"] / t["episodes"] for t in times]) if times else np.zeros(1)
        m = {
            "success_rate": float(np.mean([r.success for r in records])),
            "success_rate_stderr": float(np.std([r.success for r in records]) / math.sqrt(max(len(records), 1))),
            "episodes": float(len(records)),
            "mean_env_steps": float(np.mean([r.env_steps for r in records])),
            "decision_time_s": float(secs.mean()),
            "decision_time_per_episode_s": float(per_ep.mean()),
            "step_budget": float(self.step_budget),
        }
        if primary == "chamfer":
            ch = np.array([r.final["chamfer"] for r in records])
            m["chamfer_mean"] = float(ch.mean())
            m["chamfer_std"] = float(ch.std())
        return m


class EncodedModel:
    """A ``WorldModel`` planned with an observation encoder kept outside it (the training modules hold the
    frozen encoder beside the model): ``encode`` runs ``encoder`` then ``model.encode_tokens``."""

    def __init__(self, model: Any, encoder: torch.nn.Module):
        self.model, self.encoder = model, encoder
        self.action_dim, self.proprio_dim, self.num_hist = model.action_dim, model.proprio_dim, model.num_hist
        self.kind = getattr(model, "kind", None)

    @property
    def training(self) -> bool:
        return self.model.training

    def eval(self) -> "EncodedModel":
        self.model.eval()
        return self

    def train(self, mode: bool = True) -> "EncodedModel":
        self.model.train(mode)
        return self

    @torch.no_grad()
    def encode(self, visual: torch.Tensor, proprio: torch.Tensor) -> dict[str, torch.Tensor]:
        B, T = visual.shape[:2]
        tokens = self.encoder(visual.flatten(0, 1))  # (B * T, N, Dv)
        return self.model.encode_tokens(tokens.unflatten(0, (B, T)), proprio)

    def rollout(self, z0: dict, actions: torch.Tensor, hist_actions: torch.Tensor | None = None) -> dict:
        return self.model.rollout(z0, actions, hist_actions=hist_actions)

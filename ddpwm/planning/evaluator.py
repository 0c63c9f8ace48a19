"""Closed-loop model-predictive control: plan with a world model, act in the real env, re-plan.

``MPCEvaluator`` is the rollout-evaluation object of plan.py and the training callback (in the manner of
diffusion_policy's env runners): fixed seeds, several episodes planned at once (episodes x samples in one
batched rollout), a fixed step budget per episode, a few recorded episodes as videos, and a logger-ready
metrics dict. Its settings are one ``EvalConfig`` (``ddpwm/conf/eval/default.yaml``).

One decision for a batch of active episodes:
  1. encode the current observation and, once per episode, the goal. DINO-WM plans from the current frame
     alone (``context_frames=1``); ``context_frames=h`` feeds the last h observed frames (model-step spacing)
     and the actions executed between them;
  2. optionally build the sparse MPC cost mask from the current and goal images (Eq. 4);
  3. optimise the action sequence with the planner, every candidate scored by ``goal_cost`` on the last
     frame of ``WorldModel.rollout``;
  4. execute the first ``n_exec`` model steps (each ``frameskip`` env actions), de-normalised with the
     checkpoint's statistics and clipped to the env's bounds; stop an episode at success or when its step
     budget (env steps) is spent.

The model is anything with the ``WorldModel`` planning interface: ``encode(visual, proprio)``,
``rollout(z0, actions, hist_actions=None)``, ``action_dim`` (optionally ``num_hist``, ``proprio_dim``,
``eval``/``train``). A model may also define ``observe(infos)``: it is then called with the env's info dicts
(B lists of h dicts, each holding at least the full simulator ``state``) of the frames passed to the
``encode`` call that follows. Learned models ignore the simulator; a privileged model (the simulator itself,
``ddpwm.analysis.oracle_plan``) uses it.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from ddpwm.envs import env_id as resolve_env_id
from ddpwm.envs.base import TaskEnv
from ddpwm.models.precision import dtype_name, inference_copy, resolve_dtype
from ddpwm.planning.config import EvalConfig, check_count
from ddpwm.planning.cost import cost_mask
from ddpwm.planning.instances import Instance, make_env, sample_instance
from ddpwm.planning.normalize import Normalizer
from ddpwm.planning.prior import ActionPrior
from ddpwm.planning.progress import Progress, run_key
from ddpwm.planning.rollout import chunked_rollout, rollout_cost
from ddpwm.planning.video import episode_frame, write_video
from ddpwm.utils.memory import keep_host_memory

log = logging.getLogger(__name__)

Decoder = Callable[[dict[str, torch.Tensor]], torch.Tensor]
Frame = tuple[dict[str, np.ndarray], dict[str, Any]]  # an observation and the env's info dict with it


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
    context: list[Frame] = field(default_factory=list)  # observed frames at model-step boundaries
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
        config: the evaluation's settings (``EvalConfig``), all set (``episodes``, ``step_budget``, ``alpha``
            not null): episodes, seeds, step budget, n_exec, context frames, cost, batching, videos.
        dataset, goal_steps: Push-T goals from held-out trajectories (see ``sample_instance``).
        decoder: adds the decoded imagined frames to the videos.
    """

    def __init__(
        self,
        env_id: str,
        planner: Any,
        stats: Mapping[str, Sequence[float]],
        frameskip: int,
        config: EvalConfig,
        *,
        env_kwargs: Mapping[str, Any] | None = None,
        dataset: Any | None = None,
        goal_steps: int | None = None,
        decoder: Decoder | None = None,
        device: str | torch.device = "cpu",
        action_prior: ActionPrior | None = None,
    ) -> None:
        self.cfg = config.checked()
        if not 1 <= self.cfg.n_exec <= planner.horizon:
            raise ValueError(f"n_exec must be in [1, horizon={planner.horizon}], got {self.cfg.n_exec}")
        self.frameskip = check_count("frameskip", frameskip)
        self.env_id = resolve_env_id(env_id)
        self.env_kwargs = dict(env_kwargs or {})
        self.planner = planner
        self.norm = Normalizer.from_stats(stats)
        self.dataset = dataset
        self.goal_steps = goal_steps
        self.decoder = decoder
        self.device = torch.device(device)
        if action_prior is not None and not getattr(planner, "prior_fraction", 0):
            raise ValueError(f"an action prior was given, but the planner {type(planner).__name__} draws no samples "
                             f"from it (planner.prior_fraction is 0)")
        self.action_prior = action_prior
        self._envs: list[TaskEnv] = []

    # ---------------------------------------------------------------- settings
    def settings(self) -> dict[str, Any]:
        """Every setting of this evaluation, for results.json and logs."""
        p, c = self.planner, self.cfg
        names = ("horizon", "num_samples", "num_elites", "iterations", "init_std", "keep_elites", "return_best",
                 "noise_beta", "noise_substeps", "lr")
        planner = {"type": type(p).__name__, **{k: getattr(p, k) for k in names if hasattr(p, k)}}
        if getattr(p, "prior_fraction", 0):  # only where used: the settings of runs without it stay as they were
            planner.update(prior_fraction=p.prior_fraction, prior_iterations=p.prior_iterations)
        return {
            "env_id": self.env_id,
            "env_kwargs": self.env_kwargs,
            "episodes": c.episodes,
            "seed": c.seed,
            "episode_seeds": "seed * n + 1",
            "step_budget_env_steps": c.step_budget,
            "frameskip": self.frameskip,
            "n_exec": c.n_exec,
            "context_frames": c.context_frames,
            "dtype": dtype_name(resolve_dtype(c.dtype, self.device)),
            "alpha": c.alpha,
            "proprio_space": c.proprio_space,
            "proprio_dims": None if c.proprio_dims is None else list(c.proprio_dims),
            "cost_mask": {"enabled": c.cost_mask.enabled, "threshold": c.cost_mask.threshold,
                          "dilation": c.cost_mask.dilation, "norm": c.cost_mask.norm},
            "batch_episodes": c.batch_episodes,
            "goal": "dataset segment replay" if self.dataset is not None and self.goal_steps else "env.sample_start_goal",
            "goal_steps": self.goal_steps if self.dataset is not None else None,
            "redraw_solved": c.redraw_solved,
            "planner": planner,
            **({} if self.action_prior is None else {"action_prior": self.action_prior.describe()}),
        }

    # ---------------------------------------------------------------- model glue
    def _check_model(self, model: Any, env: TaskEnv) -> None:
        expected = self.frameskip * env.action_dim
        if getattr(model, "action_dim", expected) != expected:
            raise ValueError(
                f"world model action_dim {model.action_dim} != frameskip {self.frameskip} x {env.name} action_dim "
                f"{env.action_dim} = {expected}"
            )
        h = self.cfg.context_frames
        if h > getattr(model, "num_hist", h):
            raise ValueError(f"context_frames {h} exceeds the world model's num_hist {model.num_hist}")
        if getattr(model, "proprio_dim", env.proprio_dim) != env.proprio_dim:
            raise ValueError(f"world model proprio_dim {model.proprio_dim} != {env.name} proprio_dim {env.proprio_dim}")
        if self.norm.action_mean.shape != (env.action_dim,) or self.norm.proprio_mean.shape != (env.proprio_dim,):
            raise ValueError(
                f"normalisation stats have {self.norm.action_mean.shape[0]} action / {self.norm.proprio_mean.shape[0]}"
                f" proprio dims; {env.name} has {env.action_dim} / {env.proprio_dim}"
            )

    def _encode(self, model: Any, frames: list[list[Frame]]) -> dict[str, torch.Tensor]:
        """B episodes' h frames (observation, info) -> z (B, h, ...); ``model.observe`` first gets the infos."""
        if hasattr(model, "observe"):
            model.observe([[info for _, info in fr] for fr in frames])
        visual = np.stack([[obs["visual"] for obs, _ in fr] for fr in frames])  # (B, h, S, S, 3) uint8
        proprio = np.stack([[obs["proprio"] for obs, _ in fr] for fr in frames])  # (B, h, P) raw
        v = torch.as_tensor(np.ascontiguousarray(visual)).permute(0, 1, 4, 2, 3).to(self.device)  # (B, h, 3, S, S)
        p = torch.as_tensor(self.norm.proprio(proprio)).to(self.device)  # (B, h, P)
        return model.encode(v, p)

    # ---------------------------------------------------------------- loop
    def _decide(self, model: Any, slots: list[_Slot]) -> tuple[torch.Tensor, dict[str, torch.Tensor] | None]:
        """Plan for the active episodes; returns normalised actions (B, H, Da) and the imagined rollout."""
        c = self.cfg
        h = min(c.context_frames, *(len(s.context) for s in slots))
        z0 = self._encode(model, [s.context[-h:] for s in slots])
        hist = None
        if h > 1:
            hist = torch.as_tensor(np.stack([np.stack(s.hist_actions[-(h - 1):]) for s in slots])).to(self.device)
        z_goal = {k: torch.cat([s.z_goal[k] for s in slots]) for k in ("visual", "proprio")}
        mask = None
        if c.cost_mask.enabled:
            grid = math.isqrt(z0["visual"].shape[-2])
            if grid * grid != z0["visual"].shape[-2]:
                raise ValueError(f"cost mask needs a square patch grid, got {z0['visual'].shape[-2]} tokens")
            visual = np.stack([s.obs["visual"] for s in slots])
            goal_img = np.stack([s.inst.goal_visual for s in slots])
            mask = cost_mask(visual, goal_img, grid, c.cost_mask.threshold, c.cost_mask.dilation).to(self.device)
        init_mean = None
        if any(s.warm_start is not None for s in slots):
            zeros = torch.zeros(self.planner.horizon, model.action_dim)
            init_mean = torch.stack([zeros if s.warm_start is None else s.warm_start for s in slots])
        result = self.planner.plan(
            rollout_cost(model, z0, z_goal, mask, c.alpha, hist, c.max_rollout_batch, c.cost_mask.norm,
                         c.proprio_space, c.proprio_dims),
            batch=len(slots),
            action_dim=model.action_dim,
            init_mean=init_mean,
            generator=[s.generator for s in slots],
            device=self.device,
            **({} if self.action_prior is None else
               {"prior": self.action_prior.candidates(np.stack([s.obs["visual"] for s in slots]))}),
        )
        if c.n_exec < self.planner.horizon:  # DINO-WM warm-starts the next plan with the unexecuted actions
            for s, a in zip(slots, result.actions.detach().cpu()):
                s.warm_start = torch.cat([a[c.n_exec :], torch.zeros(c.n_exec, a.shape[-1])])
        imagined = None
        if self.decoder is not None and any(s.record for s in slots):
            with torch.no_grad():
                imagined = chunked_rollout(model, z0, result.actions, hist, c.max_rollout_batch)
        return result.actions, imagined

    def _frame(self, slot: _Slot, imagined: np.ndarray | None) -> np.ndarray:
        panels = [slot.obs["visual"], slot.inst.goal_visual]
        if imagined is not None:
            panels.append(imagined)
        return episode_frame(panels)

    def _decode(self, z: dict[str, torch.Tensor], row: int) -> np.ndarray:
        """Decoded imagined frames of one episode: (H, S, S, 3) uint8."""
        with torch.no_grad():
            img = self.decoder({k: v[row : row + 1].float() for k, v in z.items()})[0]  # (H, 3, h, w)
        if img.dtype != torch.uint8:
            img = (img.float().clamp(0, 1) * 255).round().to(torch.uint8)
        return img.permute(0, 2, 3, 1).cpu().numpy()

    def _execute(self, slot: _Slot, actions: torch.Tensor, imagined: np.ndarray | None) -> None:
        """Run the first n_exec planned model steps of one episode in its env (within its budget)."""
        env, c = slot.env, self.cfg
        low, high = env.action_space.low, env.action_space.high
        env_actions = self.norm.env_actions(actions[: c.n_exec], self.frameskip)  # (n_exec, frameskip, A)
        for t in range(c.n_exec):
            clipped = np.clip(env_actions[t], low, high)  # (frameskip, A)
            for a in clipped:
                if slot.steps >= c.step_budget:
                    return
                slot.obs, _, terminated, _, info = env.step(a)
                slot.actions.append(a.tolist())
                slot.steps += 1
                if slot.record:
                    slot.frames.append(self._frame(slot, None if imagined is None else imagined[t]))
                if terminated:
                    slot.done = True
                    return
            # a completed model step: its end frame and the action actually executed join the context
            slot.context = (slot.context + [(slot.obs, info)])[-c.context_frames :]
            slot.hist_actions = (slot.hist_actions + [self.norm.model_action(clipped)])[-c.context_frames :]

    def _envs_for(self, n: int) -> list[TaskEnv]:
        while len(self._envs) < n:
            self._envs.append(make_env(self.env_id, self.env_kwargs))
        return self._envs[:n]

    def _start(self, model: Any, index: int, env: TaskEnv) -> _Slot:
        """Episode ``index``: its instance, the env reset to the start, the goal encoded."""
        c = self.cfg
        inst = sample_instance(env, index, c.seed, self.dataset, self.goal_steps, c.redraw_solved)
        obs, info = env.reset(seed=inst.seed, options={"state": inst.start_state})
        goal = ({"visual": inst.goal_visual, "proprio": inst.goal_proprio}, inst.goal_info)
        z_goal = self._encode(model, [[goal]])
        slot = _Slot(inst, env, obs, z_goal, torch.Generator().manual_seed(inst.seed), context=[(obs, info)],
                     record=index < c.record_videos)
        if slot.record:
            slot.frames.append(self._frame(slot, None if self.decoder is None else np.zeros_like(obs["visual"])))
        return slot

    def planning_model(self, model: Any) -> Any:
        """The model this evaluation plans with: ``model`` itself in fp32 (or when it already runs in ``eval.dtype``),
        else its cast copy (``ddpwm.models.precision.inference_copy``). ``run`` calls it; a caller that hooks the
        model (``ddpwm.planning.sparsity.SparsityMeter``) calls it first and hooks what it returns."""
        return inference_copy(model, resolve_dtype(self.cfg.dtype, self.device))

    @torch.no_grad()
    def run(self, model: Any, out_dir: str | Path | None = None, episodes: int | None = None, *,
            resume: bool = True, key: Mapping[str, Any] | None = None,
            meters: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Evaluate ``model`` (see the module docstring for the interface) closed-loop.

        Returns ``{"metrics": logger-ready dict, "episodes": [EpisodeRecord as dict], "decision_times": [...],
        "settings": ..., "videos": [paths]}``. Videos go to ``out_dir/videos`` (not written without ``out_dir``;
        the frames are then returned under ``"video_frames"``).

        With ``out_dir`` the run is resumable (``ddpwm.planning.progress``): each finished episode is written to
        ``out_dir/progress.json``, and a run into a folder that has one plans only the episodes it lacks
        (``resume=False``: all of them, replacing the file). ``key`` (JSON-able) identifies the evaluation
        beside its settings, e.g. the checkpoint; ``meters`` (name -> an object with ``state_dict()`` and
        ``load_state_dict(state)``, like ``SparsityMeter``) are saved with each episode and restored on resume.
        """
        c = self.cfg
        n_episodes = c.episodes if episodes is None else check_count("episodes", episodes)
        meters = dict(meters or {})
        progress = None
        if out_dir is not None:
            progress = Progress.open(out_dir, run_key(self.settings(), key), resume)
            for name, state in progress.meters.items():
                if name in meters:
                    meters[name].load_state_dict(state)
            if progress.episodes:
                log.info("resuming %s: %d of its episodes already planned", progress.path, len(progress.episodes))
        was_training = getattr(model, "training", False)
        if hasattr(model, "eval"):
            model.eval()
        trained = model
        model = self.planning_model(model)
        if self.device.type == "cpu":
            keep_host_memory()  # the fixed-size rollouts reuse their freed activations (ddpwm.utils.memory)
        stored = progress.episodes if progress is not None else []
        records = [EpisodeRecord(**e) for e in stored if e["index"] < n_episodes]
        kept = [EpisodeRecord(**e) for e in stored if e["index"] >= n_episodes]  # of a longer run: left in the file
        decision_times: list[dict[str, float]] = list(progress.decision_times) if progress is not None else []
        video_frames: dict[int, list[np.ndarray]] = {}
        videos: list[str] = [r.video for r in records if r.video]
        planned = {r.index for r in records}
        todo = [i for i in range(n_episodes) if i not in planned]
        bar_ep = tqdm(total=n_episodes, initial=len(records), desc="episodes", disable=not c.progress, position=0)
        bar_dec = tqdm(desc="decisions", unit="dec", disable=not c.progress, position=1, leave=False)
        try:
            for start in range(0, len(todo), c.batch_episodes):
                idx = todo[start : start + c.batch_episodes]
                envs = self._envs_for(len(idx))
                self._check_model(model, envs[0])
                slots = [self._start(model, i, env) for i, env in zip(idx, envs)]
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
                        if stop_at_success or s.steps >= c.step_budget:
                            s.done = True
                        if s.done:
                            records.append(self._record(s, ev, out_dir, videos, video_frames))
                            if progress is not None:
                                progress.save([r.__dict__ for r in records + kept], decision_times,
                                              {name: m.state_dict() for name, m in meters.items()})
                            bar_ep.update(1)
                            if not c.progress:  # without the bars, a line per episode shows a long run's progress
                                log.info("episode %d done (%d/%d): %s after %d env steps, %d decisions; %d successes"
                                         " so far, %.0f s of decisions", s.inst.index, len(records), n_episodes,
                                         "success" if s.success else "failure", s.steps, s.decisions,
                                         sum(r.success for r in records), sum(t["seconds"] for t in decision_times))
        finally:
            bar_dec.close()
            bar_ep.close()
            if was_training and hasattr(trained, "train"):
                trained.train()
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
                path = write_video(Path(out_dir) / "videos" / f"episode_{s.inst.index:03d}_{tag}.mp4", s.frames,
                                   self.cfg.video_fps)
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
            "step_budget": float(self.cfg.step_budget),
        }
        if primary == "chamfer":
            ch = np.array([r.final["chamfer"] for r in records])
            m["chamfer_mean"] = float(ch.mean())
            m["chamfer_std"] = float(ch.std())
        return m

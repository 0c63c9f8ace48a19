"""The interface every ddpwm task implements, on top of ``gymnasium.Env``.

Observation: ``{"visual": (S, S, 3) uint8 RGB, "proprio": (P,) float32}``; ``render()`` returns the same
image. Beyond gymnasium, a planner and the data tools need to place the world in a given state, score a state
against a goal, sample evaluation instances and run the data-collection policy; those are the methods below.
"""

from __future__ import annotations

import warnings

from abc import abstractmethod
from typing import Any, Callable

import gymnasium as gym
import numpy as np


class TaskEnv(gym.Env):
    """Base class of the five tasks. Subclasses set the class attributes and implement the abstract methods."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    #: short name used in configs and dataset metadata ("pusht", "wall", ...)
    name: str = ""
    #: dimension of one env action, of the proprioceptive vector and of the full simulator state
    action_dim: int = 0
    proprio_dim: int = 0
    state_dim: int = 0
    #: env steps per world-model step used by DINO-WM for this task (5 for the planar tasks, 1 for MPM ones)
    default_frameskip: int = 1
    #: metric that plan.py reports: "success_rate" or "chamfer"
    primary_metric: str = "success_rate"

    @abstractmethod
    def get_state(self) -> np.ndarray:
        """Full simulator state as a flat float array (a copy)."""

    @abstractmethod
    def set_state(self, state: np.ndarray) -> None:
        """Place the world in ``state`` (as returned by ``get_state``); raises ``ValueError`` on a wrong shape."""

    @abstractmethod
    def eval_state(self, goal_state: np.ndarray, state: np.ndarray) -> dict[str, Any]:
        """Score ``state`` against ``goal_state``: a dict with ``success`` (bool) and the task's distances."""

    @abstractmethod
    def sample_start_goal(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """An evaluation instance (start state, goal state) drawn with ``rng``, as DINO-WM samples them."""

    @abstractmethod
    def data_policy(self, rng: np.random.Generator) -> Callable[[dict[str, np.ndarray]], np.ndarray]:
        """The policy that collects this task's offline dataset: ``obs -> action`` (may keep its own state)."""

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Seeded reset into ``options["state"]`` or, without it, a state drawn by ``initial_state``."""
        super().reset(seed=seed)
        options = dict(options or {})
        state = options.pop("state", None)
        if options:
            raise ValueError(f"{self.name}: unknown reset options {sorted(options)}; expected only 'state'")
        self.set_state(self.initial_state(self.np_random) if state is None else state)
        return self.observation(), self.info()

    @abstractmethod
    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """The state a reset without ``options["state"]`` starts from, drawn with ``rng``."""

    def info(self) -> dict[str, Any]:
        """The ``info`` dict of reset and step: at least the full state."""
        return {"state": self.get_state()}

    def observation(self) -> dict[str, np.ndarray]:
        """The observation of the current state (what ``reset``/``step`` return)."""
        return {"visual": self.render(), "proprio": self.proprio()}

    @abstractmethod
    def proprio(self) -> np.ndarray:
        """Proprioceptive vector of the current state, float32 of shape (proprio_dim,)."""

    def check_action(self, action: Any) -> np.ndarray:
        """Validate an action: wrong shape or NaN/inf raise ``ValueError`` naming the env; returns float64."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.action_dim,):
            raise ValueError(f"{self.name}: action must have shape ({self.action_dim},), got {a.shape}: {action!r}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{self.name}: action must be finite, got {a.tolist()}")
        return a

    def init_render(self, render_mode: str | None, image_size: int, min_size: int = 8,
                    img_size: int | None = None) -> None:
        """Validate and store the render settings shared by every task (``rgb_array`` at a square size).

        ``img_size`` is the former name of ``image_size`` (datasets recorded before the rename name it so in
        their ``env_kwargs``); it is accepted with a warning.
        """
        if img_size is not None:
            warnings.warn(f"{self.name}: img_size is now called image_size", DeprecationWarning, stacklevel=3)
            image_size = img_size
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"{self.name}: render_mode must be 'rgb_array' (or None), got {render_mode!r}")
        if int(image_size) != image_size or image_size < min_size:
            raise ValueError(f"{self.name}: image_size must be an integer >= {min_size}, got {image_size!r}")
        self.render_mode = render_mode
        self.image_size = int(image_size)

    def check_state_pair(self, goal_state: Any, state: Any) -> tuple[np.ndarray, np.ndarray]:
        """Validate the two states of ``eval_state``; returns them flat, float64."""
        goal = np.asarray(goal_state, dtype=np.float64).reshape(-1)
        cur = np.asarray(state, dtype=np.float64).reshape(-1)
        if goal.shape != (self.state_dim,) or cur.shape != (self.state_dim,):
            raise ValueError(f"{self.name}: eval_state needs two states of {self.state_dim} values, "
                             f"got {goal.size} and {cur.size}")
        return goal, cur

    def check_state(self, state: Any) -> np.ndarray:
        """Validate a state for ``set_state``: length and finiteness; returns float64."""
        s = np.asarray(state, dtype=np.float64).reshape(-1)
        if s.shape != (self.state_dim,):
            raise ValueError(f"{self.name}: state must have {self.state_dim} values, got {s.size}")
        if not np.all(np.isfinite(s)):
            raise ValueError(f"{self.name}: state must be finite, got {s.tolist()}")
        return s

    def check_position(self, field: str, xy: Any, lo: float, hi: float, where: str) -> None:
        """Refuse a state's position ``xy`` (x, y) outside the square ``[lo, hi]^2`` of the scene (``where``).

        The one range check of the planar tasks' ``set_state``: the message names the env, the state field,
        its value and the valid range, e.g. ``pusht: agent position (1e9, 5.0) is outside the arena [0, 512]^2``.
        """
        x, y = float(xy[0]), float(xy[1])
        if not (lo <= x <= hi and lo <= y <= hi):
            raise ValueError(f"{self.name}: {field} ({x:g}, {y:g}) is outside the {where} [{lo:g}, {hi:g}]^2")

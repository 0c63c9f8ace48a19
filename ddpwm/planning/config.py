"""The settings of one closed-loop evaluation, shared by plan.py and the training callback.

Their values live in one place, the Hydra node ``ddpwm/conf/eval/default.yaml`` (``_target_: EvalConfig``):
plan.py composes it as ``eval`` (``python plan.py ckpt=PATH eval.episodes=10``) and
``ddpwm/conf/callbacks/mpc_eval.yaml`` as ``callbacks.mpc_eval.eval``, overriding the few values a training-time
signal needs. Python callers start from the same file with ``EvalConfig.default(**overrides)``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import InitVar, dataclass
from typing import Any, Mapping

import numpy as np

from ddpwm.conf import config_dir
from ddpwm.models.precision import DTYPES
from ddpwm.planning.rollout import PROPRIO_SPACES

#: the node holding every default (read by ``EvalConfig.default``)
DEFAULT_NODE = config_dir() / "eval" / "default.yaml"


def check_count(name: str, value: Any, minimum: int = 1, null_means: str | None = None) -> int:
    """``value`` as an ``int >= minimum``, else a ``ValueError`` naming the setting, the value and the range.

    The one check of the evaluation's counts (episodes, step budget, context frames, ...). ``null_means`` (e.g.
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


@dataclass(frozen=True)
class CostMask:
    """The sparse MPC cost mask of Eq. 4 (``ddpwm.planning.cost.cost_mask``)."""

    enabled: bool
    threshold: float  # sqrt(mean ||delta rgb||^2) per patch, RGB in [0, 1]
    dilation: int  # patches
    norm: str = "masked"  # the masked error over "masked" (|M|) or "all" (N, Eq. 4 as written) patches

    def __post_init__(self) -> None:
        if self.norm not in ("all", "masked"):
            raise ValueError(f"eval.cost_mask.norm must be 'all' (Eq. 4) or 'masked', got {self.norm!r}")


@dataclass(frozen=True)
class EvalConfig:
    """Seeds, budgets and cost of a closed-loop evaluation (the values: ``ddpwm/conf/eval/default.yaml``).

    ``episodes``, ``step_budget`` and ``alpha`` may be None (null) in the config: plan.py fills them with the
    task's defaults (``ddpwm.planning.evaluate.resolve_run_settings``); ``MPCEvaluator`` needs them set.
    ``history`` is the old name of ``context_frames`` and is refused with a message saying so.
    """

    episodes: int | None  # episode n is seeded seed * n + 1 (DINO-WM)
    seed: int
    step_budget: int | None  # env steps per episode
    n_exec: int  # model steps executed per decision
    redraw_solved: bool  # instances whose start meets the goal are drawn again (``sample_instance``)
    context_frames: int  # observed frames given to the model at each decision (DINO-WM: 1, the current frame)
    alpha: float | None  # proprio weight of the goal cost
    proprio_space: str  # where that term is measured: embedding (DINO-WM) | zscore (``rollout_cost``)
    cost_mask: CostMask
    batch_episodes: int  # episodes planned at once (episodes x samples in one rollout)
    max_rollout_batch: int | None  # rows per rollout call; None: one call
    dtype: str  # the model's inference precision: auto | fp32 | bf16 (ddpwm.models.precision.resolve_dtype)
    record_videos: int  # the first this many episodes are recorded
    video_fps: int
    progress: bool
    proprio_dims: tuple[int, ...] | None = None  # the z-scored proprio components the term compares; None: all
    history: InitVar[Any] = None

    def __post_init__(self, history: Any) -> None:
        if history is not None:
            raise ValueError(
                f"history={history!r}: the plan-time frame count is now called context_frames (eval.context_frames="
                f"{history!r}); 'history' names the training option (history: all | last of the DDP-WM stages)"
            )
        if not isinstance(self.cost_mask, CostMask):
            object.__setattr__(self, "cost_mask", CostMask(**dict(self.cost_mask)))
        if self.proprio_space not in PROPRIO_SPACES:
            raise ValueError(f"eval.proprio_space={self.proprio_space!r} is invalid: it must be one of "
                             f"{', '.join(PROPRIO_SPACES)}")
        if self.proprio_dims is not None:
            dims = self.proprio_dims
            if isinstance(dims, (str, bytes)) or not all(isinstance(d, int) and not isinstance(d, bool) for d in dims):
                raise ValueError(f"eval.proprio_dims={dims!r} is invalid: it must be a list of proprio indices, "
                                 f"e.g. [0, 1], or null for all")
            if self.proprio_space != "zscore":
                raise ValueError(f"eval.proprio_dims={list(dims)} picks z-scored proprio components: it needs "
                                 f"eval.proprio_space=zscore, got {self.proprio_space!r}")
            object.__setattr__(self, "proprio_dims", tuple(dims))
        if self.dtype not in DTYPES:
            raise ValueError(f"eval.dtype={self.dtype!r} is invalid: it must be one of {', '.join(DTYPES)}")

    @classmethod
    def default(cls, **overrides: Any) -> "EvalConfig":
        """The settings of ``ddpwm/conf/eval/default.yaml`` with ``overrides`` (``cost_mask`` may be a partial dict)."""
        from omegaconf import OmegaConf

        if not DEFAULT_NODE.is_file():
            raise FileNotFoundError(f"the evaluation defaults {DEFAULT_NODE} are missing (conf/ of the repository)")
        values = OmegaConf.to_container(OmegaConf.load(DEFAULT_NODE), resolve=True)
        values.pop("_target_", None)
        mask = overrides.pop("cost_mask", None)
        if isinstance(mask, Mapping):
            values["cost_mask"] = {**values["cost_mask"], **mask}
        elif mask is not None:
            values["cost_mask"] = mask
        return cls(**{**values, **overrides})

    def replace(self, **changes: Any) -> "EvalConfig":
        return dataclasses.replace(self, **changes)

    def checked(self, prefix: str = "") -> "EvalConfig":
        """This config with every count checked for a run (none may be null but ``max_rollout_batch``); errors
        name the setting as ``prefix + field`` (e.g. ``callbacks.mpc_eval.eval.step_budget``)."""
        counts = {name: check_count(prefix + name, getattr(self, name), minimum)
                  for name, minimum in (("episodes", 1), ("step_budget", 1), ("n_exec", 1), ("context_frames", 1),
                                        ("batch_episodes", 1), ("record_videos", 0), ("video_fps", 1))}
        if self.max_rollout_batch is not None:
            counts["max_rollout_batch"] = check_count(prefix + "max_rollout_batch", self.max_rollout_batch,
                                                      null_means="one rollout call")
        if self.alpha is None:
            raise ValueError(f"{prefix}alpha is null: give the proprio weight of the cost (the task's is "
                             f"env.planner.alpha)")
        if self.cost_mask.dilation < 0:
            raise ValueError(f"{prefix}cost_mask.dilation={self.cost_mask.dilation} is invalid: it must be >= 0")
        return self.replace(alpha=float(self.alpha), **counts)

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

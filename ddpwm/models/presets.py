"""Model factory and the paper-scale configs (Appendix D; DINO-WM for the dense baseline).

    wm = build_world_model("ddpwm", paper_config("ddpwm", "pusht"))     # 3 x 196 tokens of 404
    wm = build_world_model("dense", paper_config("dense", "wall"))       # 1 x 196 tokens
"""

from __future__ import annotations

from ddpwm.models.ddpwm import DDPWM, DDPWMConfig
from ddpwm.models.dense import DenseConfig, DenseWM
from ddpwm.models.world_model import WorldModel

# Per task: history (DINO-WM paper), raw proprio dims and model-step action dims (frameskip x env action).
PAPER_TASKS = {
    "pusht": dict(num_hist=3, proprio_dim=4, action_dim=5 * 2),
    "pointmaze": dict(num_hist=3, proprio_dim=4, action_dim=5 * 2),
    "wall": dict(num_hist=1, proprio_dim=2, action_dim=5 * 2),
    "rope": dict(num_hist=1, proprio_dim=2, action_dim=1 * 4),
    "granular": dict(num_hist=1, proprio_dim=2, action_dim=1 * 4),
}
KINDS = ("ddpwm", "naive_sparse", "dense")


def paper_config(kind: str, task: str, **overrides) -> DDPWMConfig | DenseConfig:
    """The paper-scale config of ``kind`` for ``task`` (196 patches of DINOv2 ViT-S/14, 404-d tokens)."""
    if task not in PAPER_TASKS:
        raise ValueError(f"task {task!r} unknown; expected one of {sorted(PAPER_TASKS)}")
    fields = {**PAPER_TASKS[task], **overrides}
    if kind == "dense":
        return DenseConfig(**fields)
    if kind in ("ddpwm", "naive_sparse"):
        return DDPWMConfig(**{"use_lrm": kind == "ddpwm", **fields})
    raise ValueError(f"model kind {kind!r} unknown; expected one of {KINDS}")


def build_world_model(kind: str, cfg) -> WorldModel:
    """A world model from its kind and config (dataclass or the plain dict stored in a checkpoint)."""
    if kind == "dense":
        return DenseWM(cfg if isinstance(cfg, DenseConfig) else DenseConfig(**cfg))
    if kind in ("ddpwm", "naive_sparse"):
        c = cfg if isinstance(cfg, DDPWMConfig) else DDPWMConfig(**cfg)
        if c.use_lrm != (kind == "ddpwm"):
            raise ValueError(f"model kind {kind!r} but config use_lrm={c.use_lrm}")
        return DDPWM(c)
    raise ValueError(f"model kind {kind!r} unknown; expected one of {KINDS}")

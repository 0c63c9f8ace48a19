"""The five simulated tasks, registered as gymnasium environments on import.

Ids: ``ddpwm/PushT-v0``, ``ddpwm/PointMaze-v0``, ``ddpwm/Wall-v0`` (planar) and ``ddpwm/Rope-v0``,
``ddpwm/Granular-v0`` (Taichi MLS-MPM). Entry points are strings, so importing this package does not import
pymunk or taichi until an env is made.
"""

from gymnasium.envs.registration import register, registry

from ddpwm.envs.base import TaskEnv

#: short task name -> gymnasium id (used by configs: ``env=pusht``)
ENV_IDS = {
    "pusht": "ddpwm/PushT-v0",
    "pointmaze": "ddpwm/PointMaze-v0",
    "wall": "ddpwm/Wall-v0",
    "rope": "ddpwm/Rope-v0",
    "granular": "ddpwm/Granular-v0",
}

_ENTRY_POINTS = {
    "ddpwm/PushT-v0": "ddpwm.envs.pusht:PushTEnv",
    "ddpwm/PointMaze-v0": "ddpwm.envs.pointmaze:PointMazeEnv",
    "ddpwm/Wall-v0": "ddpwm.envs.wall:WallEnv",
    "ddpwm/Rope-v0": "ddpwm.envs.rope:RopeEnv",
    "ddpwm/Granular-v0": "ddpwm.envs.granular:GranularEnv",
}

for _id, _ep in _ENTRY_POINTS.items():
    if _id not in registry:
        register(id=_id, entry_point=_ep)


def env_id(name: str) -> str:
    """Map a short task name (``pusht``) or a full id (``ddpwm/PushT-v0``) to the gymnasium id."""
    if name in ENV_IDS:
        return ENV_IDS[name]
    if name in _ENTRY_POINTS:
        return name
    raise ValueError(f"unknown env {name!r}: expected one of {sorted(ENV_IDS)} or {sorted(_ENTRY_POINTS)}")


__all__ = ["ENV_IDS", "TaskEnv", "env_id"]

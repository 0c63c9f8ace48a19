"""Taichi MLS-MPM core of the Rope and Granular tasks: runtime setup, simulator, shared env base."""

from ddpwm.envs.mpm.runtime import cache_dir, check_process, ti_init
from ddpwm.envs.mpm.simulator import MaterialConfig, MPMConfig, MPMSimulator, PusherConfig, SimulationError

__all__ = [
    "MPMConfig",
    "MPMSimulator",
    "MaterialConfig",
    "PusherConfig",
    "SimulationError",
    "cache_dir",
    "check_process",
    "ti_init",
]

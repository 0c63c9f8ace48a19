"""Shared gymnasium env for the MPM tasks: one push per step, particle-position state, top-down rendering.

Subclasses (:class:`ddpwm.envs.rope.RopeEnv`, :class:`ddpwm.envs.granular.GranularEnv`) give the material's
layout, the simulator settings, the evaluation goals and the data policy's pushes; this class does the rest.
"""

from __future__ import annotations

from abc import abstractmethod
from typing import Any, Callable

import cv2
import numpy as np
from gymnasium import spaces

from ddpwm.envs.base import TaskEnv
from ddpwm.envs.chamfer import chamfer_distance
from ddpwm.envs.mpm.simulator import MPMConfig, MPMSimulator, SimulationError

#: half extent of the square table (and MPM domain), table units; the table is [-3.5, 3.5]^2
TABLE_HALF = 3.5
#: pusher start/end points are clipped to [-WORKSPACE_HALF, WORKSPACE_HALF]^2 (the action space)
WORKSPACE_HALF = 3.0
#: material of sampled starts and goals stays inside [-MATERIAL_HALF, MATERIAL_HALF]^2
MATERIAL_HALF = 3.0
#: the pusher's xy (the proprio) before the first push of an episode
PUSHER_HOME = (0.0, 0.0)
BACKGROUND_RGB = (235, 235, 230)


class MPMTaskEnv(TaskEnv):
    """A pusher on a table with deformable material (rope) or sand (granular), simulated by MLS-MPM."""

    action_dim = 4
    proprio_dim = 2
    default_frameskip = 1
    primary_metric = "chamfer"
    #: RGB colour the particles are drawn in, and their radius in table units
    material_rgb: tuple[int, int, int] = (200, 70, 50)
    particle_radius: float = 0.075

    def __init__(
        self,
        mpm: MPMConfig,
        render_mode: str | None = "rgb_array",
        image_size: int = 224,
        img_size: int | None = None,
        success_threshold: float = 0.2,
    ):
        self.init_render(render_mode, image_size, min_size=16, img_size=img_size)
        if mpm.half_extent != TABLE_HALF:
            raise ValueError(
                f"{self.name}: the MPM domain must be the table, half extent {TABLE_HALF}, got {mpm.half_extent}"
            )
        self.success_threshold = float(success_threshold)
        self.sim = MPMSimulator(mpm)
        self.n_particles = mpm.n_particles
        self.state_dim = 2 * mpm.n_particles
        self.observation_space = spaces.Dict(
            {
                "visual": spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8),
                "proprio": spaces.Box(-TABLE_HALF, TABLE_HALF, (2,), np.float32),
            }
        )
        self.action_space = spaces.Box(-WORKSPACE_HALF, WORKSPACE_HALF, (4,), np.float32)
        self._proprio = np.array(PUSHER_HOME, np.float32)
        self._steps = 0
        self.sim.set_positions(self._initial_positions(np.random.default_rng(0)))

    # ------------------------------------------------------------------------------------- task-specific parts
    @abstractmethod
    def _initial_positions(self, rng: np.random.Generator) -> np.ndarray:
        """Particle positions (n, 2) of a fresh episode's material, drawn with rng."""

    @abstractmethod
    def _goal_positions(self, start: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """An evaluation goal (n, 2) made from the start positions, drawn with rng (may leave the table)."""

    @abstractmethod
    def _data_push(self, positions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One push [x_s, y_s, x_e, y_e] of the data policy for the material at positions (n, 2)."""

    # ------------------------------------------------------------------------------------- gymnasium
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._proprio = np.array(PUSHER_HOME, np.float32)
        self._steps = 0
        return super().reset(seed=seed, options=options)

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return self._initial_positions(rng).reshape(-1)

    def step(self, action):
        """One push: lower the pusher at (x_s, y_s), push straight to (x_e, y_e), lift, let the material settle."""
        a = np.clip(self.check_action(action), -WORKSPACE_HALF, WORKSPACE_HALF)
        try:
            self.sim.push(a[:2], a[2:])
        except SimulationError as err:
            raise SimulationError(
                f"{self.name}: MPM simulation blew up in env step {self._steps} (action {a.tolist()}): {err}; "
                "the env must be reset"
            ) from err
        self._steps += 1
        self._proprio = a[2:].astype(np.float32)
        return self.observation(), 0.0, False, False, {"state": self.get_state()}

    def render(self) -> np.ndarray:
        """Top-down RGB image (S, S, 3) uint8 of the table: the particles as discs of ``particle_radius``."""
        s = self.image_size
        img = np.empty((s, s, 3), np.uint8)
        img[:] = BACKGROUND_RGB
        px = world_to_pixel(self.sim.positions(), s)  # (n, 2) continuous pixel coordinates (col, row)
        sub = 16  # cv2 sub-pixel precision: coordinates in 1/16 px (shift=4)
        centres = np.round((px - 0.5) * sub).astype(np.int64)  # cv2 puts pixel k's centre at integer k
        radius = max(int(round(self.particle_radius / (2 * TABLE_HALF) * s * sub)), sub // 2)
        for cx, cy in centres.tolist():
            cv2.circle(img, (cx, cy), radius, self.material_rgb, -1, cv2.LINE_AA, 4)
        return img

    def close(self) -> None:
        """Free the simulator's Taichi fields (the env cannot be stepped afterwards)."""
        self.sim.close()
        super().close()

    # ------------------------------------------------------------------------------------- TaskEnv
    def proprio(self) -> np.ndarray:
        """The pusher's xy at the end of the last push ((0, 0) before the first), (2,) float32."""
        return self._proprio.copy()

    def get_state(self) -> np.ndarray:
        """Particle positions, flattened (2 n,) float32: x0, y0, x1, y1, ..."""
        return self.sim.positions().reshape(-1)

    def set_state(self, state: np.ndarray) -> None:
        """Place the material at rest at the given particle positions (the proprio is left as it is)."""
        pos = self.check_state(state).reshape(-1, 2)
        try:
            self.sim.set_positions(pos)
        except ValueError as err:
            raise ValueError(f"{self.name}: invalid state: {err}") from err

    def eval_state(self, goal_state: np.ndarray, state: np.ndarray) -> dict[str, Any]:
        """Chamfer distance (table units) between the particle sets; success when it is below the threshold."""
        goal = self.check_state(goal_state).reshape(-1, 2)
        cur = self.check_state(state).reshape(-1, 2)
        cd = float(chamfer_distance(goal, cur))
        return {"success": cd < self.success_threshold, "chamfer": cd}

    def sample_start_goal(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """A fresh start (as ``reset`` draws it) and a DINO-WM goal made from it; both stay on the table."""
        start = self._initial_positions(rng)
        for _ in range(1000):
            goal = self._goal_positions(start, rng)
            if np.abs(goal).max() <= MATERIAL_HALF:
                return start.reshape(-1).astype(np.float32), goal.reshape(-1).astype(np.float32)
        raise RuntimeError(f"{self.name}: could not place a goal on the table in 1000 draws")

    def data_policy(self, rng: np.random.Generator) -> Callable[[dict[str, np.ndarray]], np.ndarray]:
        """Random pushes that start near the material and pass through it (they read the env's particles)."""

        def policy(obs: dict[str, np.ndarray]) -> np.ndarray:
            push = self._data_push(self.sim.positions(), rng)
            return np.clip(push, -WORKSPACE_HALF, WORKSPACE_HALF).astype(np.float32)

        return policy


def world_to_pixel(xy: np.ndarray, size: int) -> np.ndarray:
    """Table xy (n, 2) -> continuous image coordinates (col, row) in [0, size]; +y points up in the image."""
    col = (xy[:, 0] + TABLE_HALF) / (2 * TABLE_HALF) * size
    row = (TABLE_HALF - xy[:, 1]) / (2 * TABLE_HALF) * size
    return np.stack([col, row], axis=1)


def rotation(theta: float) -> np.ndarray:
    """2-D rotation matrix (2, 2) by theta radians (counter-clockwise)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])

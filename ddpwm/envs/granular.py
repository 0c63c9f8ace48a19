"""Granular: gather a pile of sand on a table into a goal shape with a board pusher (Taichi MLS-MPM).

Env card
--------
**Task.** A layer of granular material covering a 2.2 x 2.2 patch lies on a 7 x 7 table (x, y in [-3.5, 3.5],
table units; DINO-WM's FleX table was 7 x 9, 1 unit ~ 100 mm). A board pusher (1.3 long, 0.2 thick, held
across the push direction) pushes it; the goal is a target arrangement of the material, scored by Chamfer
distance. The DINO-WM/DDP-WM Granular task, re-made on our MPM core because the original ran in NVIDIA FleX
(there: 81 rigid granules; here: Drucker-Prager sand sampled by ``particles_per_side``^2 particles).

**Action** ``Box(-3, 3, (4,), float32)``: ``[x_s, y_s, x_e, y_e]``, the board centre's start and end points
(table units; values beyond +-3 are clipped). One env step = lower the board at the start, push in a straight
line at 2 units/s, lift, let the sand settle for 0.25 s.

**Observation** ``{"visual": (S, S, 3) uint8, "proprio": (2,) float32}``: a top-down image of the table
(``image_size`` S, default 224; each particle a blue disc of radius 0.04 on light grey, +y up) and the board's
xy at the end of the last push ((0, 0) before the first push; the board is lifted, so it is not drawn).

**State** (``get_state``/``set_state``, ``info["state"]``): the particle positions flattened,
``(2 n,) float32`` with n = ``particles_per_side``^2 (1024 by default; ``state_dim`` = 2048). Between steps the
sand is at rest and stress-free (see Physics), so the positions are the whole state and ``set_state`` is exact.

**Reward** 0 (the task is scored by ``eval_state``). **Termination** never; episodes are cut by the caller.

**Start** (``reset``): the patch, centre uniform in [-0.5, 0.5]^2, turned by U(0, 90 deg), particles on a
jittered lattice (each moved by up to 0.3 spacing). **Goals** (``sample_start_goal``, as DINO-WM): the start
pile shrunk about its centroid by U(0.6, 0.9) (gather) and shifted by U(-1, 1) per axis (redrawn until it lies
inside +-3). A shrunk goal is denser than sand can pack in 2-D, so no push sequence reaches chamfer 0; the
goal asks to gather the material onto a smaller area at another place.
**Success** (``eval_state``): ``chamfer`` = mean nearest-neighbour distance goal -> current + current -> goal
(table units, :mod:`ddpwm.envs.chamfer`); ``success`` when it is below ``success_threshold`` (0.15 by default,
our choice; the paper reports raw Chamfer distance only). Over 200 sampled instances the start already scores
below 0.15 in under 5 % (start-goal Chamfer: 5th percentile 0.17, median 0.43); moving the unshrunk pile onto
the goal's centre scores 0.12 (median), so success means "moved there and roughly gathered".

**Data policy** (``data_policy``): pick a random particle and a uniform direction; push through it, starting
U(0.4, 1.0) before it and ending U(0.2, 0.8) past it.

**Physics.** 2-D MLS-MPM (:mod:`ddpwm.envs.mpm.simulator`), grid ``n_grid``^2 over the table (64^2: dx =
0.109), Drucker-Prager sand (E = 400, nu = 0.3, friction angle 35 deg, no cohesion, no hardening), table
Coulomb friction 10 units/s^2, walls at the table border. The table plane cannot show height, so heaping up
is modelled as packing: where the sand is looser than ``max_packing`` (3) times its starting density,
compression packs it instead of loading it, so the footprint of pushed-together sand shrinks to as little as
a third (every DINO-WM goal, down to 0.6^2 = 0.36 of the area, is reachable); denser sand resists
compression and is pushed along. A board push clears its path, heaps the sand it meets in front of it and
leaves the rest of the pile untouched; sand flows plastically and stays where it is put (it does not spring
back like jelly). At the end of each step the sand's elastic strain is reset to zero (it is at rest), and the
packing follows from the particle positions, so the positions are the whole state.

**Taichi.** ``arch`` cpu | cuda | vulkan | auto, ``deterministic`` (one CPU thread, bit-identical runs),
see :mod:`ddpwm.envs.mpm.runtime`. Taichi initialises once per process; collection workers must be started
with the ``spawn`` start method (a forked child of a process that ran ``ti.init`` hangs).

**Version history.** v0: first release.
"""

from __future__ import annotations

import numpy as np

from ddpwm.envs.mpm.env import MPMTaskEnv, rotation
from ddpwm.envs.mpm.simulator import MaterialConfig, MPMConfig, PusherConfig


class GranularEnv(MPMTaskEnv):
    """The Granular task (``ddpwm/Granular-v0``); see the module docstring (env card)."""

    name = "granular"
    state_dim = 2048  # 2 x 1024 particles with the default particles_per_side = 32 (set per instance)
    patch = 2.2
    material_rgb = (50, 95, 190)
    particle_radius = 0.04

    def __init__(
        self,
        render_mode: str | None = "rgb_array",
        image_size: int = 224,
        img_size: int | None = None,
        n_grid: int = 64,
        particles_per_side: int = 32,
        youngs: float = 400.0,
        friction_angle_deg: float = 35.0,
        max_packing: float = 3.0,
        board_width: float = 1.3,
        board_thickness: float = 0.2,
        success_threshold: float = 0.15,
        arch: str = "cpu",
        deterministic: bool = False,
        fuse_substeps: bool | None = None,
    ):
        if particles_per_side < 2:
            raise ValueError(f"granular: particles_per_side must be >= 2, got {particles_per_side}")
        self.particles_per_side = int(particles_per_side)
        n = self.particles_per_side**2
        mpm = MPMConfig(
            n_particles=n,
            particle_volume=self.patch**2 / n,
            material=MaterialConfig(
                kind="sand", youngs=youngs, poisson=0.3, friction_angle_deg=friction_angle_deg, max_packing=max_packing
            ),
            pusher=PusherConfig(shape="board", width=board_width, thickness=board_thickness),
            n_grid=n_grid,
            arch=arch,
            deterministic=deterministic,
            fuse_substeps=fuse_substeps,
        )
        self.spacing = self.patch / self.particles_per_side
        cells = (np.arange(self.particles_per_side) + 0.5) * self.spacing - self.patch / 2
        self._lattice = np.stack(np.meshgrid(cells, cells, indexing="ij"), axis=-1).reshape(-1, 2)  # (n, 2)
        super().__init__(mpm, render_mode=render_mode, image_size=image_size, img_size=img_size,
                         success_threshold=success_threshold)

    def _initial_positions(self, rng: np.random.Generator) -> np.ndarray:
        jitter = rng.uniform(-0.3, 0.3, size=self._lattice.shape) * self.spacing
        centre = rng.uniform(-0.5, 0.5, size=2)
        turn = rng.uniform(0.0, np.pi / 2)
        return (self._lattice + jitter) @ rotation(turn).T + centre

    def _goal_positions(self, start: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        centroid = start.mean(axis=0)
        shrunk = (start - centroid) * rng.uniform(0.6, 0.9) + centroid
        return shrunk + rng.uniform(-1.0, 1.0, size=2)

    def _data_push(self, positions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        target = positions[int(rng.integers(len(positions)))]
        theta = rng.uniform(0.0, 2 * np.pi)
        direction = np.array([np.cos(theta), np.sin(theta)])
        start = target - rng.uniform(0.4, 1.0) * direction
        end = target + rng.uniform(0.2, 0.8) * direction
        return np.concatenate([start, end])

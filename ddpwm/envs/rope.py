"""Rope: push an elastic rope lying on a table into a goal shape (Taichi MLS-MPM).

Env card
--------
**Task.** A rope 3.75 long and 0.15 thick lies on a 7 x 7 table (x, y in [-3.5, 3.5], table units; DINO-WM's
FleX table was 7 x 9, 1 unit ~ 100 mm). A disc pusher (radius 0.1) pushes it; the goal is a target shape of
the rope, scored by Chamfer distance. The DINO-WM/DDP-WM Rope task, re-made on our MPM core because the
original ran in NVIDIA FleX.

**Action** ``Box(-3, 3, (4,), float32)``: ``[x_s, y_s, x_e, y_e]``, the pusher's start and end points (table
units; values beyond +-3 are clipped). One env step = lower the pusher at the start, push in a straight line at
2 units/s, lift, let the rope settle for 0.25 s.

**Observation** ``{"visual": (S, S, 3) uint8, "proprio": (2,) float32}``: a top-down image of the table
(``image_size`` S, default 224; the rope drawn as discs of radius 0.075 in rust red on light grey, +y up) and
the pusher's xy at the end of the last push ((0, 0) before the first push; the pusher is lifted, so it is not
drawn).

**State** (``get_state``/``set_state``, ``info["state"]``): the particle positions flattened,
``(2 n,) float32`` with n = 100 x ``particles_across`` (400 by default; ``state_dim`` = 800). Particles are
ordered along the rope (index = i_along * particles_across + i_across). Between steps the rope is at rest and
stress-free in its current shape (see Physics), so the positions are the whole state and ``set_state`` is exact.

**Reward** 0 (the task is scored by ``eval_state``). **Termination** never; episodes are cut by the caller
(5 steps in the paper's datasets and MPC budget).

**Start** (``reset``): a straight rope, centre uniform in [-0.5, 0.5]^2, heading uniform in [0, pi).
**Goals** (``sample_start_goal``, as DINO-WM): the start shape rotated about its centroid by U(0, 90 deg) and
shifted by U(-1, 1) per axis (redrawn until it lies inside +-3).
**Success** (``eval_state``): ``chamfer`` = mean nearest-neighbour distance goal -> current + current -> goal
over the particles (table units, :mod:`ddpwm.envs.chamfer`); ``success`` when it is below
``success_threshold`` (0.2 by default, our choice: about a rope's thickness of mean misplacement; the paper
reports raw Chamfer distance only).

**Data policy** (``data_policy``): pick a random rope particle; push across the rope there (the local normal
turned by U(-45, 45) deg, either side), starting U(0.2, 0.6) before it and ending U(0.3, 1.0) past it.

**Physics.** 2-D MLS-MPM (:mod:`ddpwm.envs.mpm.simulator`), grid ``n_grid``^2 over the table (64^2: dx =
0.109), fixed-corotated elasticity (E = 1000, nu = 0.3, density 1), table Coulomb friction 10 units/s^2,
walls at the table border. The rope bends freely and does not stretch visibly (< 2 % over a 20-push
sequence in our runs). At the end of each step the rope comes to rest and its current shape becomes its rest
shape: like a real rope it keeps the bends it was pushed into rather than springing back straight. Known
limits: where the rope is pushed onto itself the touching parts merge (MPM has one velocity per grid node).

**Taichi.** ``arch`` cpu | cuda | vulkan | auto, ``deterministic`` (one CPU thread, bit-identical runs),
see :mod:`ddpwm.envs.mpm.runtime`. Taichi initialises once per process; collection workers must be started
with the ``spawn`` start method (a forked child of a process that ran ``ti.init`` hangs).

**Version history.** v0: first release.
"""

from __future__ import annotations

import numpy as np

from ddpwm.envs.mpm.env import MPMTaskEnv, rotation
from ddpwm.envs.mpm.simulator import MaterialConfig, MPMConfig, PusherConfig


class RopeEnv(MPMTaskEnv):
    """The Rope task (``ddpwm/Rope-v0``); see the module docstring (env card)."""

    name = "rope"
    state_dim = 800  # 2 x 400 particles with the default particles_across = 4 (set per instance)
    length = 3.75
    thickness = 0.15
    material_rgb = (190, 70, 40)
    particle_radius = 0.075  # half the thickness: neighbouring discs merge into a continuous strip

    def __init__(
        self,
        render_mode: str | None = "rgb_array",
        image_size: int = 224,
        img_size: int | None = None,
        n_grid: int = 64,
        particles_across: int = 4,
        youngs: float = 1000.0,
        pusher_radius: float = 0.1,
        success_threshold: float = 0.2,
        arch: str = "cpu",
        deterministic: bool = False,
        fuse_substeps: bool | None = None,
    ):
        if particles_across < 2:
            raise ValueError(f"rope: particles_across must be >= 2, got {particles_across}")
        self.particles_across = int(particles_across)
        self.particles_along = int(round(self.length / self.thickness * self.particles_across))
        n = self.particles_along * self.particles_across
        mpm = MPMConfig(
            n_particles=n,
            particle_volume=self.length * self.thickness / n,
            material=MaterialConfig(kind="elastic", youngs=youngs, poisson=0.3),
            pusher=PusherConfig(shape="disc", radius=pusher_radius),
            n_grid=n_grid,
            arch=arch,
            deterministic=deterministic,
            fuse_substeps=fuse_substeps,
        )
        # the straight rope centred at the origin along +x, (n, 2)
        along = (np.arange(self.particles_along) + 0.5) / self.particles_along * self.length - self.length / 2
        across = (np.arange(self.particles_across) + 0.5) / self.particles_across * self.thickness - self.thickness / 2
        self._straight = np.stack(np.meshgrid(along, across, indexing="ij"), axis=-1).reshape(-1, 2)
        super().__init__(mpm, render_mode=render_mode, image_size=image_size, img_size=img_size,
                         success_threshold=success_threshold)

    def _initial_positions(self, rng: np.random.Generator) -> np.ndarray:
        centre = rng.uniform(-0.5, 0.5, size=2)
        heading = rng.uniform(0.0, np.pi)
        return self._straight @ rotation(heading).T + centre

    def _goal_positions(self, start: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        centroid = start.mean(axis=0)
        turned = (start - centroid) @ rotation(np.deg2rad(rng.uniform(0.0, 90.0))).T + centroid
        return turned + rng.uniform(-1.0, 1.0, size=2)

    def centreline(self, positions: np.ndarray) -> np.ndarray:
        """The rope's centreline (particles_along, 2): the mean across the rope of each cross-section."""
        return positions.reshape(self.particles_along, self.particles_across, 2).mean(axis=1)

    def _data_push(self, positions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        line = self.centreline(positions)  # (L, 2)
        k = int(rng.integers(len(line)))
        tangent = line[min(k + 1, len(line) - 1)] - line[max(k - 1, 0)]
        tangent /= max(float(np.linalg.norm(tangent)), 1e-9)
        normal = np.array([-tangent[1], tangent[0]]) * rng.choice([-1.0, 1.0])
        direction = rotation(np.deg2rad(rng.uniform(-45.0, 45.0))) @ normal
        target = line[k]
        start = target - rng.uniform(0.2, 0.6) * direction
        end = target + rng.uniform(0.3, 1.0) * direction
        return np.concatenate([start, end])

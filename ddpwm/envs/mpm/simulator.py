"""2-D MLS-MPM in the table plane (top-down), shared by the Rope and Granular tasks.

The method is moving-least-squares MPM (Hu et al. 2018) with quadratic B-spline weights and explicit time
integration, as in Taichi's public ``mpm88``/``mpm99`` examples (read for the formulas; this is our code):

- particles carry position ``x``, velocity ``v``, affine velocity ``C`` and deformation gradient ``F``;
- P2G scatters momentum ``m v + (m C - dt V 4/dx^2 tau) (x_i - x_p)`` and mass to the 3x3 stencil, where
  ``tau`` is the Kirchhoff stress of the material;
- the grid update turns momentum into velocity and applies, in order, the table's Coulomb friction (the speed
  drops by ``mu g dt`` per substep, never below zero, so material at rest stays at rest), the pusher (a
  kinematic shape: at nodes inside it the velocity relative to the pusher loses its component into the
  pusher, i.e. the pusher imposes its normal velocity and lets material slide along it) and the walls of the
  domain border (no velocity into a 3-cell band);
- G2P gathers ``v`` and ``C`` back and advects the particles.

Materials: ``elastic`` is fixed-corotated elasticity (the rope); ``sand`` is Drucker-Prager elastoplasticity
with the Hencky-strain return mapping of Klar et al. 2016, no cohesion and no hardening (the granular pile),
plus packing: while the grid density at a particle is below ``max_packing`` times the starting density, the
volumetric part of a compression is dropped (the loose sand packs together; in our top-down plane this stands
for granules heaping up), so the material only resists compression once it is densely packed.

Speed: on the CPU all substeps of one pusher phase run inside ONE kernel launch (``fuse_substeps``): the
substep loop is serialised and the particle/grid loops inside it run on one thread. For a few hundred to a
few thousand particles on a 64^2 grid this beats launching ~3 parallel loops per substep from Python, and it
is deterministic whatever the thread count. On a GPU each substep is one launch of parallel loops.
"""


# no `from __future__ import annotations`: taichi reads kernel annotations as objects
import math
from dataclasses import dataclass, field

import numpy as np

from ddpwm.envs.mpm.runtime import check_process, ti, ti_init

#: wall band: grid nodes closer than this many cells to the border get no velocity into the border
BOUND = 3
#: a particle faster than this many times the pusher speed means the explicit integration blew up
MAX_SPEED_FACTOR = 50.0


class SimulationError(RuntimeError):
    """The simulation produced non-finite or runaway particle states (the explicit integration blew up)."""


@dataclass
class MaterialConfig:
    """Constitutive model and its parameters (table units, density 1 per unit area)."""

    kind: str = "elastic"  # "elastic" (fixed-corotated) | "sand" (Drucker-Prager)
    youngs: float = 2000.0
    poisson: float = 0.3
    density: float = 1.0
    friction_angle_deg: float = 30.0  # sand only: internal friction angle
    #: sand only: the density (in units of the starting density) up to which compression packs the sand
    #: instead of loading it; 1 = classic Drucker-Prager (the footprint cannot shrink)
    max_packing: float = 1.0

    @property
    def lame(self) -> tuple[float, float]:
        """(mu, lambda) from Young's modulus and Poisson's ratio."""
        mu = self.youngs / (2 * (1 + self.poisson))
        la = self.youngs * self.poisson / ((1 + self.poisson) * (1 - 2 * self.poisson))
        return mu, la

    @property
    def wave_speed(self) -> float:
        """Speed of the fastest (pressure) wave, sqrt((lambda + 2 mu) / rho): what bounds the explicit dt."""
        mu, la = self.lame
        return math.sqrt((la + 2 * mu) / self.density)


@dataclass
class PusherConfig:
    """The kinematic pusher: a disc (rope) or a board held across the push direction (granular)."""

    shape: str = "disc"  # "disc" | "board"
    radius: float = 0.1  # disc radius
    width: float = 1.3  # board length across the push direction
    thickness: float = 0.2  # board thickness along the push direction
    speed: float = 2.0  # table units per second while pushing


@dataclass
class MPMConfig:
    """One MPM scene: the square domain [-half_extent, half_extent]^2, its grid, material, pusher, table."""

    n_particles: int
    particle_volume: float  # area per particle (the material's area / n_particles)
    material: MaterialConfig = field(default_factory=MaterialConfig)
    pusher: PusherConfig = field(default_factory=PusherConfig)
    n_grid: int = 64
    half_extent: float = 3.5
    table_friction: float = 10.0  # Coulomb deceleration mu*g of the table (units / s^2)
    settle_time: float = 0.25  # seconds simulated after the pusher lifts
    cfl: float = 0.45  # dt = cfl * dx / max(wave speed, pusher speed); 0.5 ran stable in our push tests
    contact_pad: float = 0.5  # grid nodes within this many cells outside the pusher also touch it
    arch: str = "cpu"  # cpu | cuda | vulkan | auto
    deterministic: bool = False  # bit-identical runs: CPU only; one thread when it is the first ti_init
    fuse_substeps: bool | None = None  # None: fuse on the CPU, one launch per substep on a GPU

    def __post_init__(self) -> None:
        if self.material.kind not in ("elastic", "sand"):
            raise ValueError(f"material.kind must be 'elastic' or 'sand', got {self.material.kind!r}")
        if self.material.max_packing < 1.0:
            raise ValueError(f"material.max_packing must be >= 1, got {self.material.max_packing}")
        if self.pusher.shape not in ("disc", "board"):
            raise ValueError(f"pusher.shape must be 'disc' or 'board', got {self.pusher.shape!r}")
        if self.n_grid < 16:
            raise ValueError(f"n_grid must be >= 16, got {self.n_grid}")
        if self.n_particles < 1 or self.particle_volume <= 0:
            raise ValueError(
                f"need n_particles >= 1 and particle_volume > 0, got {self.n_particles}, {self.particle_volume}"
            )

    @property
    def dx(self) -> float:
        return 2 * self.half_extent / self.n_grid

    @property
    def dt(self) -> float:
        """The explicit time step (s), stable for the material's wave speed and the pusher's speed."""
        return self.cfl * self.dx / max(self.material.wave_speed, self.pusher.speed)


@ti.data_oriented
class MPMSimulator:
    """The particles, the grid and the kernels of one :class:`MPMConfig`. Fields are created after ``ti_init``."""

    def __init__(self, cfg: MPMConfig):
        self.cfg = cfg
        self.ti_settings = ti_init(cfg.arch, deterministic=cfg.deterministic)
        self.fused = self.ti_settings.is_cpu if cfg.fuse_substeps is None else bool(cfg.fuse_substeps)
        if cfg.deterministic and not self.fused and self.ti_settings.num_threads != 1:
            raise ValueError(
                "deterministic=True with fuse_substeps=False needs a one-thread taichi runtime, but this process "
                f"runs {self.ti_settings.num_threads or 'all'} threads (keep fuse_substeps=None/True instead)"
            )
        self.n = cfg.n_particles
        self.n_grid = cfg.n_grid
        self.h = cfg.half_extent
        self.dx = cfg.dx
        self.inv_dx = 1.0 / cfg.dx
        self.dt = cfg.dt
        self.p_vol = cfg.particle_volume
        self.p_mass = cfg.particle_volume * cfg.material.density
        self.mu, self.la = cfg.material.lame
        phi = math.radians(cfg.material.friction_angle_deg)
        # Drucker-Prager cone slope in Hencky-strain space (Klar et al. 2016, eq. 27)
        self.dp_alpha = math.sqrt(2.0 / 3.0) * 2 * math.sin(phi) / (3 - math.sin(phi))
        self.rho_max = cfg.material.max_packing * cfg.material.density
        self.is_sand = cfg.material.kind == "sand"
        self.is_disc = cfg.pusher.shape == "disc"
        self.radius = cfg.pusher.radius
        self.board_half = (cfg.pusher.thickness / 2, cfg.pusher.width / 2)
        self.pad = cfg.contact_pad * cfg.dx
        self.friction = cfg.table_friction
        self.x_min = -self.h + 2 * self.dx  # particles stay where their 3x3 stencil is on the grid
        self.x_max = self.h - 2 * self.dx

        # the fields live in their own SNode tree, freed by close(): a process may build many simulators
        # (evaluation rounds, tests) and taichi allows only a few hundred live trees
        fb = ti.FieldsBuilder()
        self.x = ti.Vector.field(2, dtype=ti.f32)
        self.v = ti.Vector.field(2, dtype=ti.f32)
        self.C = ti.Matrix.field(2, 2, dtype=ti.f32)
        self.F = ti.Matrix.field(2, 2, dtype=ti.f32)
        self.rho = ti.field(dtype=ti.f32)  # grid density at the particle after the last G2P
        fb.dense(ti.i, self.n).place(self.x, self.v, self.C, self.F, self.rho)
        self.grid_v = ti.Vector.field(2, dtype=ti.f32)
        self.grid_m = ti.field(dtype=ti.f32)
        fb.dense(ti.ij, (self.n_grid, self.n_grid)).place(self.grid_v, self.grid_m)
        self._tree = fb.finalize()
        self.substeps_run = 0

    def close(self) -> None:
        """Free the fields; the simulator cannot be used afterwards. Calling it again does nothing."""
        if self._tree is not None:
            check_process()
            self._tree.destroy()
            self._tree = None

    # ----------------------------------------------------------------------------------------------- kernels
    @ti.func
    def _stress(self, p):
        """Update F[p] by C[p] (and the plastic return for sand); return the Kirchhoff stress tau (2, 2)."""
        I = ti.Matrix.identity(ti.f32, 2)
        F = (I + self.dt * self.C[p]) @ self.F[p]
        tau = ti.Matrix.zero(ti.f32, 2, 2)
        if ti.static(self.is_sand):
            U, sig, V = ti.svd(F)
            e = ti.Vector([ti.log(ti.max(sig[0, 0], 1e-4)), ti.log(ti.max(sig[1, 1], 1e-4))])
            tr = e[0] + e[1]
            if tr < 0 and self.rho[p] < self.rho_max:  # loosely packed: compression packs it (the pile heaps up)
                e -= tr / 2
                tr = 0.0
            e_hat = e - tr / 2
            e_hat_norm = e_hat.norm()
            if tr >= 0:  # expansion: cohesionless sand carries no stress (project to the cone's tip)
                e = ti.Vector([0.0, 0.0])
            else:
                dgamma = e_hat_norm + (self.la + self.mu) / self.mu * tr * self.dp_alpha
                if dgamma > 0:  # outside the yield cone: plastic flow back onto it
                    e = e - dgamma / e_hat_norm * e_hat
            F = U @ ti.Matrix([[ti.exp(e[0]), 0.0], [0.0, ti.exp(e[1])]]) @ V.transpose()
            tr_e = e[0] + e[1]
            t0 = 2 * self.mu * e[0] + self.la * tr_e
            t1 = 2 * self.mu * e[1] + self.la * tr_e
            tau = U @ ti.Matrix([[t0, 0.0], [0.0, t1]]) @ U.transpose()
        else:
            J = F.determinant()
            R, _ = ti.polar_decompose(F)
            tau = 2 * self.mu * (F - R) @ F.transpose() + I * self.la * J * (J - 1)
        self.F[p] = F
        return tau

    @ti.func
    def _pusher_sdf(self, q, c, u):
        """Signed distance of point q to the pusher at c with push direction u, and the outward normal."""
        d = q - c
        sdf = 0.0
        n = ti.Vector([1.0, 0.0])
        if ti.static(self.is_disc):
            r = d.norm()
            if r > 1e-8:
                n = d / r
            sdf = r - self.radius
        else:
            w = ti.Vector([-u[1], u[0]])
            loc = ti.Vector([d.dot(u), d.dot(w)])
            sgn = ti.Vector([1.0 if loc[0] >= 0 else -1.0, 1.0 if loc[1] >= 0 else -1.0])
            qq = ti.abs(loc) - ti.Vector(self.board_half)
            out = ti.max(qq, 0.0)
            out_norm = out.norm()
            nl = ti.Vector([0.0, 0.0])
            if out_norm > 1e-8:
                nl = out / out_norm * sgn
                sdf = out_norm
            else:
                sdf = ti.max(qq[0], qq[1])
                if qq[0] > qq[1]:
                    nl = ti.Vector([sgn[0], 0.0])
                else:
                    nl = ti.Vector([0.0, sgn[1]])
            n = nl[0] * u + nl[1] * w
        return sdf, n

    @ti.func
    def _substep(self, c, vel, u, active):
        """One MLS-MPM substep with the pusher at c moving with velocity vel (direction u), if active."""
        ng = ti.static(self.n_grid)
        dx, inv_dx, dt, h = ti.static(self.dx, self.inv_dx, self.dt, self.h)
        for i, j in ti.ndrange(ng, ng):
            self.grid_v[i, j] = ti.Vector([0.0, 0.0])
            self.grid_m[i, j] = 0.0
        for p in range(self.n):  # P2G
            Xp = (self.x[p] + h) * inv_dx
            base = ti.cast(Xp - 0.5, ti.i32)
            fx = Xp - ti.cast(base, ti.f32)
            w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
            tau = self._stress(p)
            affine = (-dt * self.p_vol * 4 * inv_dx * inv_dx) * tau + self.p_mass * self.C[p]
            for a, b in ti.static(ti.ndrange(3, 3)):
                offset = ti.Vector([a, b])
                dpos = (ti.cast(offset, ti.f32) - fx) * dx
                weight = w[a][0] * w[b][1]
                self.grid_v[base + offset] += weight * (self.p_mass * self.v[p] + affine @ dpos)
                self.grid_m[base + offset] += weight * self.p_mass
        for i, j in ti.ndrange(ng, ng):  # grid update
            m = self.grid_m[i, j]
            if m > 0:
                gv = self.grid_v[i, j] / m
                speed = gv.norm()
                if speed > 0:  # table friction (Coulomb): slows every node by mu*g*dt, never reverses it
                    gv *= ti.max(0.0, 1.0 - self.friction * dt / speed)
                if active:
                    node = ti.Vector([ti.cast(i, ti.f32), ti.cast(j, ti.f32)]) * dx - h
                    sdf, nrm = self._pusher_sdf(node, c, u)
                    if sdf < self.pad:
                        rel = gv - vel
                        vn = rel.dot(nrm)
                        if vn < 0:  # moving into the pusher: take the pusher's normal velocity
                            gv = vel + rel - vn * nrm
                if i < BOUND and gv[0] < 0:
                    gv[0] = 0.0
                if i >= ng - BOUND and gv[0] > 0:
                    gv[0] = 0.0
                if j < BOUND and gv[1] < 0:
                    gv[1] = 0.0
                if j >= ng - BOUND and gv[1] > 0:
                    gv[1] = 0.0
                self.grid_v[i, j] = gv
        for p in range(self.n):  # G2P
            Xp = (self.x[p] + h) * inv_dx
            base = ti.cast(Xp - 0.5, ti.i32)
            fx = Xp - ti.cast(base, ti.f32)
            w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
            new_v = ti.Vector([0.0, 0.0])
            new_C = ti.Matrix.zero(ti.f32, 2, 2)
            rho = 0.0
            for a, b in ti.static(ti.ndrange(3, 3)):
                offset = ti.Vector([a, b])
                dpos = ti.cast(offset, ti.f32) - fx
                g_v = self.grid_v[base + offset]
                weight = w[a][0] * w[b][1]
                new_v += weight * g_v
                new_C += 4 * inv_dx * weight * g_v.outer_product(dpos)
                rho += weight * self.grid_m[base + offset]
            self.rho[p] = rho * inv_dx * inv_dx
            self.v[p] = new_v
            self.C[p] = new_C
            self.x[p] = ti.min(ti.max(self.x[p] + dt * new_v, self.x_min), self.x_max)

    @ti.kernel
    def _advance_fused(self, n_sub: ti.i32, c0: ti.types.vector(2, ti.f32), vel: ti.types.vector(2, ti.f32),
                       u: ti.types.vector(2, ti.f32), active: ti.i32):
        ti.loop_config(serialize=True)
        for s in range(n_sub):
            self._substep(c0 + vel * (ti.cast(s, ti.f32) * self.dt), vel, u, active)

    @ti.kernel
    def _advance_one(self, c: ti.types.vector(2, ti.f32), vel: ti.types.vector(2, ti.f32),
                     u: ti.types.vector(2, ti.f32), active: ti.i32):
        self._substep(c, vel, u, active)

    @ti.kernel
    def _relax(self):
        """Come to rest: zero velocity, zero affine velocity, and the current shape becomes the rest shape."""
        for p in range(self.n):
            self.v[p] = ti.Vector([0.0, 0.0])
            self.C[p] = ti.Matrix.zero(ti.f32, 2, 2)
            self.F[p] = ti.Matrix.identity(ti.f32, 2)
            self.rho[p] = 0.0  # unknown until the next G2P: the first substep treats the material as loose

    # ----------------------------------------------------------------------------------------------- python API
    def _ready(self) -> None:
        check_process()
        if self._tree is None:
            raise RuntimeError("this MPMSimulator was closed")

    def _advance(self, n_sub: int, c0: np.ndarray, vel: np.ndarray, u: np.ndarray, active: bool) -> None:
        self._ready()
        if n_sub <= 0:
            return
        if self.fused:
            self._advance_fused(n_sub, c0.tolist(), vel.tolist(), u.tolist(), int(active))
        else:
            for s in range(n_sub):
                self._advance_one((c0 + vel * (s * self.dt)).tolist(), vel.tolist(), u.tolist(), int(active))
        self.substeps_run += n_sub

    def set_positions(self, positions: np.ndarray) -> None:
        """Place the particles at rest at ``positions`` (n, 2) in table units."""
        pos = np.asarray(positions, dtype=np.float32)
        if pos.shape != (self.n, 2):
            raise ValueError(f"positions must have shape ({self.n}, 2), got {pos.shape}")
        lo, hi = float(pos.min()), float(pos.max())
        if not np.all(np.isfinite(pos)) or lo < self.x_min or hi > self.x_max:
            raise ValueError(
                f"positions must be finite and inside [{self.x_min:.3f}, {self.x_max:.3f}] (the domain less "
                f"2 grid cells), got range [{lo:.3f}, {hi:.3f}]"
            )
        self._ready()
        self.x.from_numpy(pos)
        self._relax()

    def positions(self) -> np.ndarray:
        """Particle positions (n, 2) float32, a copy."""
        self._ready()
        return self.x.to_numpy()

    def velocities(self) -> np.ndarray:
        """Particle velocities (n, 2) float32, a copy."""
        self._ready()
        return self.v.to_numpy()

    def grid_mass(self) -> float:
        """Total mass on the grid after the last substep's P2G (equals the particle mass when nothing is lost)."""
        self._ready()
        return float(self.grid_m.to_numpy().astype(np.float64).sum())

    @property
    def total_mass(self) -> float:
        return self.n * self.p_mass

    def push_substeps(self, start: np.ndarray, end: np.ndarray) -> tuple[int, int]:
        """Substeps of the push phase and of the settle phase for a push from start to end."""
        length = float(np.linalg.norm(np.asarray(end, np.float64) - np.asarray(start, np.float64)))
        n_push = int(math.ceil(length / self.cfg.pusher.speed / self.dt)) if length > 1e-9 else 0
        n_settle = int(math.ceil(self.cfg.settle_time / self.dt))
        return n_push, n_settle

    def push(self, start: np.ndarray, end: np.ndarray) -> None:
        """One push: the pusher comes down at ``start``, moves in a straight line to ``end`` at its speed,
        lifts, and the material settles for ``settle_time``; then the material is at rest in its new shape."""
        start = np.asarray(start, np.float32)
        end = np.asarray(end, np.float32)
        n_push, n_settle = self.push_substeps(start, end)
        delta = end - start
        length = float(np.linalg.norm(delta))
        u = delta / length if length > 1e-9 else np.array([1.0, 0.0], np.float32)
        if n_push:
            vel = (delta / (n_push * self.dt)).astype(np.float32)  # reaches `end` exactly after n_push substeps
            self._advance(n_push, start, vel, u, True)
            self.check("push")
        self._advance(n_settle, end, np.zeros(2, np.float32), u, False)
        self.check("settle")
        self._relax()

    def check(self, phase: str) -> None:
        """Raise :class:`SimulationError` when positions are non-finite or a particle runs away."""
        x, v = self.positions(), self.velocities()
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(v))):
            raise SimulationError(f"non-finite particle positions/velocities after the {phase} phase")
        vmax = float(np.abs(v).max())
        limit = MAX_SPEED_FACTOR * self.cfg.pusher.speed
        if vmax > limit:
            raise SimulationError(f"a particle moves at {vmax:.3g} units/s after the {phase} phase (limit {limit:.3g})")

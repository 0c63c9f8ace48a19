"""PointMaze: a force-actuated ball in D4RL's U-maze, simulated with pymunk (DINO-WM's ``maze2d-umaze``)."""

from __future__ import annotations

import functools
import math
from typing import Any, Callable

import numpy as np
import pymunk
from gymnasium import spaces

from ddpwm.envs import render as draw
from ddpwm.envs.base import TaskEnv

#: D4RL ``U_MAZE`` (rows top to bottom; ``#`` wall, ``G`` goal cell, ``O`` free), one unit per cell
U_MAZE = ("#####", "#GOO#", "###O#", "#OOO#", "#####")
#: D4RL places wall cell (row r, col c) at world (r + 1, c + 1) and the ball's slide joints at world (1.2, 1.2),
#: so in state (joint) coordinates cell (r, c) is centred at (r - 0.2, c - 0.2): x runs along rows, y along columns
CELL_OFFSET = -0.2
BALL_RADIUS = 0.1
BALL_MASS = 1000.0 * 4.0 / 3.0 * math.pi * BALL_RADIUS**3  # density 1000 -> 4.19
GEAR = 100.0  # actuator gear: force = 100 * a per axis
JOINT_DAMPING = 1.0
DT = 0.01
FRAME_SKIP = 5
#: pymunk finds a contact only once shapes overlap, so each 0.01 s step is split in 4 collision sub-steps: at
#: the top speed the ball then overlaps a wall by at most ~0.0125 before it is pushed out (one 0.01 s step
#: would allow 0.05)
COLLISION_SUBSTEPS = 4
#: fraction of an overlap left after 1 s (pymunk's default 0.0018). With 1e-12 a full-force push rests 0.002
#: inside a wall and random walks span x, y in [0.390, 3.213]; MuJoCo 4.0 on D4RL's point model (checked by
#: hand) rests 0.003 outside (contact margin 0.002) and spans [0.389, 3.210]; its free motion matches ours
#: to the last bit
COLLISION_BIAS = 1e-12
MAX_SPEED = 5.0  # qvel is clipped to +-5 per axis before each step (D4RL's clip_velocity)
DRAW_RADIUS = 0.2  # the ball is drawn as its 0.2-radius site
SAMPLE_MARGIN = 0.2  # random states keep this L-inf distance from walls (DINO-WM's sampler)
SAMPLE_SPEED = 5.2262554  # random states draw velocities in +-this (DINO-WM's STATE_RANGES)
SUCCESS_RADIUS = 0.5

FLOOR_RGB = ((51, 77, 102), (26, 51, 77))  # the two checker colours of D4RL's ground plane
WALL_RGB = (179, 128, 77)  # wall material rgba .7 .5 .3
BALL_RGB = (77, 153, 77)  # particle site rgba .3 .6 .3


def wall_boxes(layout: tuple[str, ...] = U_MAZE) -> np.ndarray:
    """(K, 4) wall cells as boxes ``(x_lo, x_hi, y_lo, y_hi)`` in state coordinates."""
    boxes = [
        (r + CELL_OFFSET - 0.5, r + CELL_OFFSET + 0.5, c + CELL_OFFSET - 0.5, c + CELL_OFFSET + 0.5)
        for r, row in enumerate(layout)
        for c, tile in enumerate(row)
        if tile == "#"
    ]
    return np.array(boxes, dtype=np.float64)


def wall_edges(layout: tuple[str, ...] = U_MAZE) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """The boundary between free and wall cells as maximal straight segments (state coordinates).

    Colliding the ball against these edges instead of one box per wall cell avoids the internal edges
    between neighbouring boxes, on which a sliding ball can catch.
    """
    rows, cols = len(layout), len(layout[0])

    def wall(r: int, c: int) -> bool:
        return not (0 <= r < rows and 0 <= c < cols) or layout[r][c] == "#"

    # unit edges of free cells facing a wall, grouped by line: (axis, line coordinate, facing) -> positions
    lines: dict[tuple[str, float, int], list[int]] = {}
    for r in range(rows):
        for c in range(cols):
            if wall(r, c):
                continue
            for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                if wall(r + dr, c + dc):
                    key = ("x", r + dr / 2, dr) if dr else ("y", c + dc / 2, dc)
                    lines.setdefault(key, []).append(c if dr else r)
    edges = []
    for (axis, at, _), positions in sorted(lines.items()):
        positions.sort()
        run_start = positions[0]
        for i, p in enumerate(positions):
            if i + 1 == len(positions) or positions[i + 1] != p + 1:  # end of a run of adjacent unit edges
                a, b = run_start - 0.5 + CELL_OFFSET, p + 0.5 + CELL_OFFSET
                line = at + CELL_OFFSET
                edges.append(((line, a), (line, b)) if axis == "x" else ((a, line), (b, line)))
                if i + 1 < len(positions):
                    run_start = positions[i + 1]
    return edges


@functools.lru_cache(maxsize=8)
def maze_background(layout: tuple[str, ...], image_size: int) -> np.ndarray:
    """(S, S, 3) uint8 picture of the floor checker and the walls, each pixel the exact area average of what it
    covers (cells and checker squares are boxes, so the areas are products of 1-D overlaps). Read-only."""
    lo = CELL_OFFSET - 0.5
    hi = lo + max(len(layout), len(layout[0]))
    edges = lo + np.arange(image_size + 1) * (hi - lo) / image_size  # pixel borders, both axes
    width = edges[1] - edges[0]

    def overlap(a: float, b: float) -> np.ndarray:  # (S,) fraction of each pixel inside [a, b]
        return np.clip((np.minimum(edges[1:], b) - np.maximum(edges[:-1], a)) / width, 0.0, 1.0)

    wall = np.zeros((image_size, image_size))
    for x_lo, x_hi, y_lo, y_hi in wall_boxes(layout):
        wall += np.outer(overlap(x_lo, x_hi), overlap(y_lo, y_hi))
    # D4RL's ground checker: squares of 2 units with edges on even world coordinates (world = state + 1.2)
    odd = sum(overlap(2 * k - 1.2, 2 * k + 0.8) for k in range(math.floor((lo + 1.2) / 2) - 1, math.ceil(hi / 2) + 2)
              if k % 2)
    second = np.outer(odd, 1 - odd) + np.outer(1 - odd, odd)  # share of the second checker colour
    floor = (1 - second)[..., None] * FLOOR_RGB[0] + second[..., None] * FLOOR_RGB[1]
    img = wall[..., None] * WALL_RGB + (1 - wall)[..., None] * floor
    img = np.rint(img).astype(np.uint8)
    img.flags.writeable = False
    return img


class PointMazeEnv(TaskEnv):
    """PointMaze: drive a ball through D4RL's U-maze to a goal position.

    ## Description
    DINO-WM's PointMaze task (D4RL ``maze2d-umaze``, MuJoCo ``point.xml``) re-simulated with pymunk. The maze
    ``#####/#GOO#/###O#/#OOO#/#####`` has 1 x 1 cells; the ball (radius 0.1, mass 4.19 = density 1000) is
    driven by a force ``100 * a`` per axis with joint damping 1 (integrated implicitly, as MuJoCo's Euler
    integrator does), time step 0.01 and 5 sub-steps per env step; before each step its velocity is clipped
    to +-5 per axis. Walls are frictionless and inelastic, no gravity; contacts are resolved 4 times per time
    step, so the ball overlaps a wall by at most ~0.013 (MuJoCo's soft contacts: ~0.011). State coordinates
    are D4RL's joint coordinates: x runs along the maze rows (top to bottom), y along the columns; the free
    region is x, y in [0.3, 3.3].

    ## Action space
    ``Box(-1, 1, (2,), float32)``, the actuator controls; values outside are clipped (MuJoCo ``ctrlrange``).

    ## Observation space
    ``Dict(visual=Box(0, 255, (S, S, 3), uint8), proprio=(x, y, vx, vy) float32)``. The picture is a top-down
    view of the whole maze (image rows = x, image columns = y, so it reads like the layout string): brown
    walls, the checkered floor, the ball as a green disc of radius 0.2.

    ## State
    ``(x, y, vx, vy)``, the same as proprio.

    ## Rewards and termination
    Reward 0 (goal-conditioned: success comes from ``eval_state``); never terminates or truncates.

    ## Success
    ``eval_state``: ``||xy - goal_xy|| < 0.5``.

    ## Starting state
    ``reset``: xy uniform over the free region at L-inf distance >= 0.2 from the walls, velocity N(0, 0.1)
    (D4RL's reset noise). ``sample_start_goal``: DINO-WM's sampler, xy as above and velocities uniform in
    +-5.23.

    ## Arguments
    ``render_mode="rgb_array"``, ``image_size=224``.

    ## Data policy
    Uniform random actions in [-1, 1]^2 (DINO-WM's PointMaze data: 2,000 random episodes of 100 steps).
    """

    name = "pointmaze"
    action_dim = 2
    proprio_dim = 4
    state_dim = 4
    default_frameskip = 5
    primary_metric = "success_rate"

    def __init__(self, render_mode: str | None = "rgb_array", image_size: int = 224, img_size: int | None = None):
        self.init_render(render_mode, image_size, img_size=img_size)
        self.layout = U_MAZE
        self._boxes = wall_boxes(self.layout)
        rows, cols = len(self.layout), len(self.layout[0])
        self._extent = (CELL_OFFSET - 0.5, CELL_OFFSET - 0.5 + max(rows, cols))  # square view of the maze
        free = [(r, c) for r, row in enumerate(self.layout) for c, t in enumerate(row) if t != "#"]
        self._sample_lo = min(min(r, c) for r, c in free) + CELL_OFFSET - 0.5 + SAMPLE_MARGIN
        self._sample_hi = max(max(r, c) for r, c in free) + CELL_OFFSET + 0.5 - SAMPLE_MARGIN

        lo, hi = self._extent
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.observation_space = spaces.Dict(
            {
                "visual": spaces.Box(0, 255, shape=(self.image_size, self.image_size, 3), dtype=np.uint8),
                "proprio": spaces.Box(
                    np.array([lo, lo, -np.inf, -np.inf], dtype=np.float32),
                    np.array([hi, hi, np.inf, np.inf], dtype=np.float32),
                    dtype=np.float32,
                ),
            }
        )

        self._build_space()
        self._px_per_unit = self.image_size / (hi - lo)
        self._background = maze_background(self.layout, self.image_size)

    def _build_space(self) -> None:
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.collision_slop = 1e-4  # world units are maze cells: the default 0.1 would be the ball's radius
        space.collision_bias = COLLISION_BIAS
        for a, b in wall_edges(self.layout):
            seg = pymunk.Segment(space.static_body, a, b, 0.0)
            seg.friction, seg.elasticity = 0.0, 0.0
            space.add(seg)
        ball = pymunk.Body(BALL_MASS, float("inf"))  # slide joints: the ball never rotates
        shape = pymunk.Circle(ball, BALL_RADIUS)
        shape.friction, shape.elasticity = 0.0, 0.0
        ball.position = (1.0, 1.0)
        space.add(ball, shape)
        self._space, self._ball = space, ball

    # ---------------------------------------------------------------- rendering
    def to_pixels(self, x: float, y: float) -> tuple[float, float]:
        """State (x, y) -> OpenCV pixel coordinates (column, row), pixel centres at integers."""
        lo = self._extent[0]
        return (y - lo) * self._px_per_unit - 0.5, (x - lo) * self._px_per_unit - 0.5

    def render(self) -> np.ndarray:
        """(S, S, 3) uint8 RGB top-down view."""
        img = self._background.copy()
        x, y = self._ball.position
        draw.fill_circle(img, self.to_pixels(x, y), DRAW_RADIUS * self._px_per_unit, BALL_RGB)
        return img

    # ---------------------------------------------------------------- gymnasium API
    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return np.concatenate([self._sample_xy(rng), rng.normal(0.0, 0.1, size=2)])

    def step(self, action):
        a = np.clip(self.check_action(action), -1.0, 1.0)
        fx, fy = GEAR * float(a[0]), GEAR * float(a[1])
        body, space = self._ball, self._space
        vx, vy = body.velocity
        vx = min(max(vx, -MAX_SPEED), MAX_SPEED)
        vy = min(max(vy, -MAX_SPEED), MAX_SPEED)
        # implicit joint damping, as MuJoCo's Euler integrator: (m + dt*b) v' = m v + dt f
        denom = BALL_MASS + DT * JOINT_DAMPING
        for _ in range(FRAME_SKIP):
            body.velocity = ((BALL_MASS * vx + DT * fx) / denom, (BALL_MASS * vy + DT * fy) / denom)
            for _ in range(COLLISION_SUBSTEPS):  # contacts, then x += v dt / 4; no force acts inside
                space.step(DT / COLLISION_SUBSTEPS)
            vx, vy = body.velocity
        return self.observation(), 0.0, False, False, {"state": self.get_state()}

    # ---------------------------------------------------------------- TaskEnv API
    def proprio(self) -> np.ndarray:
        return self.get_state().astype(np.float32)

    def get_state(self) -> np.ndarray:
        (x, y), (vx, vy) = self._ball.position, self._ball.velocity
        return np.array([x, y, vx, vy], dtype=np.float64)

    def set_state(self, state) -> None:
        s = self.check_state(state)
        lo, hi = self._extent
        self.check_position("ball position", s[:2], lo, hi, "maze")
        # a fresh pymunk space, so cached contacts of the old one cannot carry over: the state alone fixes
        # what follows
        self._build_space()
        self._ball.position = (float(s[0]), float(s[1]))
        self._ball.velocity = (float(s[2]), float(s[3]))
        self._space.reindex_shapes_for_body(self._ball)

    def eval_state(self, goal_state, state) -> dict[str, Any]:
        goal, cur = self.check_state_pair(goal_state, state)
        pos_dist = float(np.linalg.norm(goal[:2] - cur[:2]))
        return {
            "success": bool(pos_dist < SUCCESS_RADIUS),
            "pos_dist": pos_dist,
            "state_dist": float(np.linalg.norm(goal - cur)),
        }

    def is_free(self, x: float, y: float, margin: float = SAMPLE_MARGIN) -> bool:
        """Whether (x, y) is at L-inf distance >= ``margin`` from every wall cell."""
        b = self._boxes
        dx = np.maximum(np.maximum(b[:, 0] - x, x - b[:, 1]), 0.0)
        dy = np.maximum(np.maximum(b[:, 2] - y, y - b[:, 3]), 0.0)
        return bool(np.all(np.maximum(dx, dy) >= margin))

    def _sample_xy(self, rng: np.random.Generator) -> np.ndarray:
        while True:  # rejection sampling over the free cells' bounding box (accepts ~60% in the U-maze)
            xy = rng.uniform(self._sample_lo, self._sample_hi, size=2)
            if self.is_free(xy[0], xy[1]):
                return xy

    def sample_start_goal(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        def state() -> np.ndarray:
            return np.concatenate([self._sample_xy(rng), rng.uniform(-SAMPLE_SPEED, SAMPLE_SPEED, size=2)])

        start = state()
        return start, state()

    def data_policy(self, rng: np.random.Generator) -> Callable[..., np.ndarray]:
        """Uniform random actions in [-1, 1]^2, drawn from ``rng``."""

        def policy(obs: dict[str, np.ndarray] | None = None) -> np.ndarray:
            return rng.uniform(-1.0, 1.0, size=2).astype(np.float32)

        return policy

"""Wall: a dot crossing a wall through a door, on a 65 x 65 NumPy grid (DINO-WM's ``DotWall`` task)."""

from __future__ import annotations

import math
from typing import Any, Callable

import cv2
import numpy as np
from gymnasium import spaces

from ddpwm.envs.base import TaskEnv

GRID = 65  # the grid is GRID x GRID pixels; positions are continuous (x = column, y = row)
BORDER = 4  # border walls on rows/columns 4 and GRID - 1 - BORDER = 60 (DINO-WM's border_wall_loc 5, minus 1)
WALL_HALF = 3  # the wall covers columns wall_x - 3 ... wall_x + 3 (7 px)
DOOR_HALF = 4  # the door opens rows door_y - 4 ... door_y + 4
DOT_STD = 1.7  # Gaussian dot sigma (px)
STEP_SCALE = 2.0  # pos += 2 * a
PUSH_BACK = 0.5  # after a collision the dot is put 0.5 px back from the crossing point
MARGIN = 2 * DOT_STD  # start/goal keep this distance from walls (DINO-WM's "padding")
FIXED_LAYOUT = (32, 30)  # (wall_x, door_y) of the fixed-wall task
WALL_X_RANGE = (20, 45)  # random variant: wall_x integer in [20, 45)
DOOR_Y_RANGE = (10, 55)  # random variant: door_y integer in [10, 55)
SUCCESS_RADIUS = 4.5


def _crosses(a: float, b: float, line: float) -> bool:
    """True if the move from coordinate ``a`` to ``b`` crosses or touches ``line`` (the reference's sign test)."""
    return (a - line) * (b - line) <= 0.0


class WallEnv(TaskEnv):
    """Wall: move a dot from one room to the other through the door in the wall.

    ## Description
    DINO-WM's Wall task (the ``DotWall`` env of its release). A 65 x 65 grid has 1-px border walls on rows
    and columns 4 and 60 and a black vertical wall 7 px wide centred on column ``wall_x`` (32), with a door
    9 px tall centred on row ``door_y`` (30). The agent is a Gaussian dot (sigma 1.7 px) drawn red on the
    white floor. It moves without inertia: ``pos += 2 * a``. A move that crosses a wall, the door's edges or
    the border stops at the crossing point, pushed back 0.5 px (the reference also adds 0.5 px along the
    other axis, kept here so the dynamics match its data). With ``random_wall=True`` each reset draws
    ``wall_x`` from [20, 45) and ``door_y`` from [10, 55), DINO-WM's layout ranges.

    ## Action space
    ``Box(-1, 1, (2,), float32)``: displacement (dx, dy) / 2 in grid pixels; values outside [-1, 1] are
    clipped. NaN/inf or a wrong shape raise ``ValueError``.

    ## Observation space
    ``Dict(visual=Box(0, 255, (S, S, 3), uint8), proprio=Box(0, 64, (2,), float32))``: the grid
    upscaled bilinearly to ``image_size`` S, and the dot position (x = column, y = row, grid pixels).

    ## State
    ``(x, y, wall_x, door_y)`` float, so one state fixes the whole scene, random layouts included.

    ## Rewards and termination
    Reward 0 (goal-conditioned task: success comes from ``eval_state``); never terminates or truncates.

    ## Success
    ``eval_state``: Euclidean distance of the dot positions < 4.5 px.

    ## Starting state
    DINO-WM's sampler: one position with x in [7.4, wall_x - 6.4], the other with x in
    [wall_x + 6.4, 56.6], y of both in [7.4, 56.6]; the sides are swapped half of the time. ``reset`` starts
    at the first, ``sample_start_goal`` returns both.

    ## Arguments
    ``render_mode="rgb_array"``, ``image_size=224``, ``random_wall=False``.

    ## Data policy
    Uniform random actions in [-1, 1]^2 (DINO-WM's Wall data: 1,920 random episodes of 50 steps).
    """

    name = "wall"
    action_dim = 2
    proprio_dim = 2
    state_dim = 4
    default_frameskip = 5
    primary_metric = "success_rate"

    def __init__(self, render_mode: str | None = "rgb_array", image_size: int = 224, random_wall: bool = False,
                 img_size: int | None = None):
        self.init_render(render_mode, image_size, img_size=img_size)
        self.random_wall = bool(random_wall)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.observation_space = spaces.Dict(
            {
                "visual": spaces.Box(0, 255, shape=(self.image_size, self.image_size, 3), dtype=np.uint8),
                "proprio": spaces.Box(0.0, GRID - 1.0, shape=(2,), dtype=np.float32),
            }
        )
        cols = np.arange(GRID, dtype=np.float64)
        self._coords = cols  # pixel centres along either axis
        self._inv_2var = 1.0 / (2.0 * DOT_STD * DOT_STD)
        self._layout: tuple[int, int] = FIXED_LAYOUT
        self._floor = np.empty((GRID, GRID), dtype=bool)  # True where the dot is drawn (not a wall)
        self._canvas = np.empty((GRID, GRID, 3), dtype=np.uint8)  # the 65 x 65 frame, reused every render
        self._set_layout(FIXED_LAYOUT)
        self._pos = np.array([16.0, 32.0])

    # ---------------------------------------------------------------- layout
    def wall_mask(self, layout: tuple[int, int] | None = None) -> np.ndarray:
        """(65, 65) bool mask of the walls (middle wall without its door, and the borders)."""
        wall_x, door_y = self._layout if layout is None else layout
        mask = np.zeros((GRID, GRID), dtype=bool)
        rows = np.arange(GRID)
        door = np.abs(rows - door_y) <= DOOR_HALF
        mask[~door, wall_x - WALL_HALF : wall_x + WALL_HALF + 1] = True
        mask[:, BORDER] = mask[:, GRID - 1 - BORDER] = True
        mask[BORDER, :] = mask[GRID - 1 - BORDER, :] = True
        return mask

    def _set_layout(self, layout: tuple[int, int]) -> None:
        self._layout = (int(layout[0]), int(layout[1]))
        mask = self.wall_mask(self._layout)
        np.logical_not(mask, out=self._floor)
        self._canvas[:] = 0
        self._canvas[self._floor, 0] = 255  # red channel: 255 on the floor, 0 on walls

    def _sample_layout(self, rng: np.random.Generator) -> tuple[int, int]:
        if not self.random_wall:
            return FIXED_LAYOUT
        return int(rng.integers(*WALL_X_RANGE)), int(rng.integers(*DOOR_Y_RANGE))

    @property
    def layout(self) -> tuple[int, int]:
        """Current (wall_x, door_y)."""
        return self._layout

    # ---------------------------------------------------------------- gymnasium API
    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return self.sample_start_goal(rng)[0]

    def step(self, action):
        a = np.clip(self.check_action(action), -1.0, 1.0)
        x1, y1 = float(self._pos[0]), float(self._pos[1])
        x2, y2 = x1 + STEP_SCALE * float(a[0]), y1 + STEP_SCALE * float(a[1])
        self._pos[0], self._pos[1] = self._resolve_move(x1, y1, x2, y2)
        return self.observation(), 0.0, False, False, {"state": self.get_state()}

    def render(self) -> np.ndarray:
        """(S, S, 3) uint8 RGB: white floor, black walls, the dot in red, upscaled bilinearly from 65 x 65."""
        x, y = self._pos
        gx = np.exp(-np.square(self._coords - x) * self._inv_2var)  # (65,) along columns
        gy = np.exp(-np.square(self._coords - y) * self._inv_2var)  # (65,) along rows
        dot = np.outer(gy, gx)  # (65, 65), normalised so its brightest pixel is 1 (as the reference)
        dot *= 255.0 / (gx.max() * gy.max())
        gb = 255 - dot.astype(np.uint8)  # truncation as the reference's .to(uint8)
        gb[~self._floor] = 0
        self._canvas[:, :, 1] = gb
        self._canvas[:, :, 2] = gb
        return cv2.resize(self._canvas, (self.image_size, self.image_size), interpolation=cv2.INTER_LINEAR)

    # ---------------------------------------------------------------- dynamics
    def _resolve_move(self, x1: float, y1: float, x2: float, y2: float) -> tuple[float, float]:
        """Where a move from (x1, y1) towards (x2, y2) ends, with DINO-WM's wall-crossing rule."""
        wall_x, door_y = self._layout
        wall_lo, wall_hi = wall_x - WALL_HALF, wall_x + WALL_HALF
        door_lo, door_hi = door_y - DOOR_HALF, door_y + DOOR_HALF
        dx, dy = x2 - x1, y2 - y1

        # leaving the door passage through its lower or upper edge, inside the wall's columns
        for edge, leaving, back in ((door_hi, dy > 0 and y1 < door_hi < y2, -1.0),
                                    (door_lo, dy < 0 and y2 < door_lo < y1, 1.0)):
            if leaving:
                xi = x1 + (edge - y1) * dx / dy
                if wall_lo <= xi <= wall_hi:
                    return xi + PUSH_BACK, edge + back * PUSH_BACK

        # vertical barriers on the dot's side of the wall (the wall face has the door), and the border
        if wall_x > x1:
            left, left_door, right, right_door = float(BORDER), False, float(wall_lo), True
        else:
            left, left_door, right, right_door = float(wall_hi), True, float(GRID - 1 - BORDER), False
        top, bottom = float(BORDER), float(GRID - 1 - BORDER)

        vert = None
        for line, has_door in ((left, left_door), (right, right_door)):
            if _crosses(x1, x2, line):
                yi = y1 if dx == 0.0 else y1 + (line - x1) * dy / dx
                if not (has_door and door_lo <= yi <= door_hi):
                    vert = (line, yi)
                    break
        horiz = None
        for line in (top, bottom):
            if _crosses(y1, y2, line):
                horiz = (x1 if dy == 0.0 else x1 + (line - y1) * dx / dy, line)
                break

        if vert is not None and (horiz is None or math.dist((x1, y1), vert) < math.dist((x1, y1), horiz)):
            hit, push = vert, (math.copysign(PUSH_BACK, x1 - vert[0]) if x1 != vert[0] else 0.0, PUSH_BACK)
        elif horiz is not None:
            hit, push = horiz, (PUSH_BACK, math.copysign(PUSH_BACK, y1 - horiz[1]) if y1 != horiz[1] else 0.0)
        else:
            return x2, y2
        # keep the pushed-back point inside the dot's room, 0.3 px clear of its walls (as the reference)
        px = min(max(hit[0] + push[0], left), right)
        py = min(max(hit[1] + push[1], top), bottom)
        px = left + 0.3 if px <= left else (right - 0.3 if px >= right else px)
        py = top + 0.3 if py <= top else (bottom - 0.3 if py >= bottom else py)
        return px, py

    # ---------------------------------------------------------------- TaskEnv API
    def proprio(self) -> np.ndarray:
        return self._pos.astype(np.float32)

    def get_state(self) -> np.ndarray:
        return np.array([self._pos[0], self._pos[1], self._layout[0], self._layout[1]], dtype=np.float64)

    def set_state(self, state) -> None:
        s = self.check_state(state)
        wall_x, door_y = s[2], s[3]
        if wall_x != round(wall_x) or door_y != round(door_y):
            raise ValueError(f"wall: state wall_x and door_y must be integers, got {wall_x}, {door_y}")
        if not (WALL_HALF + BORDER < wall_x < GRID - 1 - BORDER - WALL_HALF) or not (
            BORDER + DOOR_HALF < door_y < GRID - 1 - BORDER - DOOR_HALF
        ):
            raise ValueError(f"wall: layout (wall_x={wall_x}, door_y={door_y}) does not fit in the {GRID}-px grid")
        self.check_position("dot position", s[:2], 0.0, GRID - 1, "grid")
        if (int(wall_x), int(door_y)) != self._layout:
            self._set_layout((int(wall_x), int(door_y)))
        self._pos[:] = s[:2]

    def eval_state(self, goal_state, state) -> dict[str, Any]:
        goal, cur = self.check_state_pair(goal_state, state)
        pos_dist = float(np.linalg.norm(goal[:2] - cur[:2]))
        return {
            "success": bool(pos_dist < SUCCESS_RADIUS),
            "pos_dist": pos_dist,
            "state_dist": float(np.linalg.norm(goal - cur)),
        }

    def sample_start_goal(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        wall_x, door_y = self._sample_layout(rng)
        lo, hi = BORDER + MARGIN, GRID - 1 - BORDER - MARGIN  # 7.4, 56.6
        start_x = rng.uniform(lo, wall_x - WALL_HALF - MARGIN)
        goal_x = rng.uniform(wall_x + WALL_HALF + MARGIN, hi)
        start_y, goal_y = rng.uniform(lo, hi), rng.uniform(lo, hi)
        if rng.uniform() < 0.5:  # the other direction half of the time
            start_x, goal_x = goal_x, start_x
        return (np.array([start_x, start_y, wall_x, door_y], dtype=np.float64),
                np.array([goal_x, goal_y, wall_x, door_y], dtype=np.float64))

    def data_policy(self, rng: np.random.Generator) -> Callable[..., np.ndarray]:
        """Uniform random actions in [-1, 1]^2, drawn from ``rng``."""

        def policy(obs: dict[str, np.ndarray] | None = None) -> np.ndarray:
            return rng.uniform(-1.0, 1.0, size=2).astype(np.float32)

        return policy

"""Push-T: push a T-shaped block onto a goal pose with a circular pusher (diffusion policy's PushTEnv, pymunk)."""

from __future__ import annotations

import math
from typing import Any, Callable

import cv2
import numpy as np
import pymunk
from gymnasium import spaces

from ddpwm.envs import render as draw
from ddpwm.envs.base import TaskEnv

WORLD = 512  # the world is WORLD x WORLD units (the reference's 512-px window)
WALL_LO, WALL_HI, WALL_RADIUS = 5.0, 506.0, 2.0
WALL_THICK_RADIUS = 50.0
AGENT_RADIUS = 15.0
SIM_HZ, CONTROL_HZ = 100, 10
K_P, K_V = 100.0, 20.0  # PD gains of the agent's local controller
ACTION_SCALE = 100.0  # relative action: target = agent_pos + 100 * a (DINO-WM)
GOAL_POSE = (256.0, 256.0, math.pi / 4)  # the original task's goal T, drawn in every frame
SUCCESS_POS, SUCCESS_ANGLE = 20.0, math.pi / 9
START_WALL_GAP = 40.0  # sampled states keep the T this far from the walls, so the agent fits in between
COVERAGE_SUCCESS = 0.95  # the original task's reward is clip(coverage / 0.95, 0, 1)

# the T in its body frame (scale 30, length 4): a 120 x 30 bar and a 30 x 90 stem below it
_S, _L = 30.0, 4.0
BAR = np.array([(-_L * _S / 2, _S), (_L * _S / 2, _S), (_L * _S / 2, 0.0), (-_L * _S / 2, 0.0)])
STEM = np.array([(-_S / 2, _S), (-_S / 2, _L * _S), (_S / 2, _L * _S), (_S / 2, _S)])


def _grow(box: np.ndarray, d: float) -> np.ndarray:
    """An axis-aligned box's 4 vertices moved ``d`` outwards (negative: inwards)."""
    lo = box.min(axis=0)
    return np.where(box == lo, box - d, box + d)  # every coordinate of an axis-aligned box is its min or max


# every vertex the env transforms per frame, in one table (one matrix product per step): the T's two parts
# (physics, coverage), the parts grown by the outline's half width (outline colour) and shrunk by it (fill)
_OUTLINE_HALF = 2.0
_LOCAL = np.concatenate([BAR, STEM, _grow(BAR, _OUTLINE_HALF), _grow(STEM, _OUTLINE_HALF),
                         _grow(BAR, -_OUTLINE_HALF), _grow(STEM, -_OUTLINE_HALF)])  # (24, 2)
BAR_STEM = _LOCAL[:8]
#: outline of the whole T (counter-clockwise in y-down image coordinates), for contact points and overlap tests
T_OUTLINE = np.array([(-60, 0), (60, 0), (60, 30), (15, 30), (15, 120), (-15, 120), (-15, 30), (-60, 30)], float)
T_AREA = 120.0 * 30.0 + 30.0 * 90.0

# reference colours (RGB): pygame "LightGreen", 1.2 x "LightSlateGray" fill with a "LightSlateGray" outline,
# "RoyalBlue" agent with its 1.2x lighter core, "LightGray" walls
GOAL_RGB = (144, 238, 144)
BLOCK_RGB = (143, 163, 184)
BLOCK_OUTLINE_RGB = (119, 136, 153)
AGENT_RGB = (65, 105, 225)
AGENT_CORE_RGB = (78, 126, 255)
WALL_RGB = (211, 211, 211)


def _rot(angle: float) -> np.ndarray:
    """(2, 2) matrix such that ``v @ _rot(a)`` rotates row vectors v by a (pymunk's ``Vec2d.rotated``)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, s], [-s, c]])


def t_parts(pose) -> tuple[np.ndarray, np.ndarray]:
    """World vertices (4, 2) of the bar and the stem of a T whose body origin is at ``pose`` (x, y, angle)."""
    world = BAR_STEM @ _rot(float(pose[2])) + (float(pose[0]), float(pose[1]))
    return world[:4], world[4:]


def _part_boxes(parts: np.ndarray) -> list[list[float]]:
    """Bounding boxes ``[x_lo, y_lo, x_hi, y_hi]`` of the two parts of an (8, 2) vertex table."""
    p = parts.reshape(2, 4, 2)
    return np.concatenate([p.min(axis=1), p.max(axis=1)], axis=1).tolist()


def _coverage_area(parts: np.ndarray, goal_parts: np.ndarray, goal_boxes: list | None = None) -> float:
    """Intersection area of two T's given as (8, 2) float32 vertex tables (bar then stem)."""
    goal_boxes = _part_boxes(goal_parts) if goal_boxes is None else goal_boxes
    area = 0.0
    for i, (ax0, ay0, ax1, ay1) in enumerate(_part_boxes(parts)):
        for j, (bx0, by0, bx1, by1) in enumerate(goal_boxes):
            if ax0 < bx1 and bx0 < ax1 and ay0 < by1 and by0 < ay1:  # only parts whose boxes overlap
                area += cv2.intersectConvexConvex(parts[4 * i : 4 * i + 4], goal_parts[4 * j : 4 * j + 4])[0]
    return area


def t_coverage(pose, goal_pose) -> float:
    """Fraction of the goal T's area covered by the T at ``pose`` (exact convex-polygon intersection).

    The reference computes this with shapely; the two parts of each T are convex and disjoint, so the area
    is the sum of four convex-convex intersections, which OpenCV computes exactly.
    """
    a = np.concatenate(t_parts(pose)).astype(np.float32)
    b = np.concatenate(t_parts(goal_pose)).astype(np.float32)
    return _coverage_area(a, b) / T_AREA


def angle_difference(a: float, b: float) -> float:
    """|a - b| wrapped to [0, pi]."""
    d = abs(a - b) % (2 * math.pi)
    return min(d, 2 * math.pi - d)


class PushTEnv(TaskEnv):
    """Push-T: push the grey T block onto the green goal T with the blue disc.

    ## Description
    Diffusion policy's PushTEnv with DINO-WM's settings, in pymunk. A 512 x 512 world with walls at 5 and 506,
    a kinematic circular agent (radius 15) and a T block of two boxes (a 120 x 30 bar over a 30 x 90 stem,
    mass 1, centre of gravity at the mean of the two box centroids, moment twice the bar's box moment, as
    the reference computes it). No gravity, ``space.damping = 0`` (the block stops as soon as nothing pushes
    it), frictionless shapes. Each env step holds a target for 0.1 s: 10 physics steps at 100 Hz, each with
    the PD update ``v += (100 (target - pos) + 20 (0 - v)) dt``.

    ## Action space
    ``Box(-1, 1, (2,), float32)``, relative: ``target = agent_pos + 100 * a`` (DINO-WM; its data has
    std ~0.2). Values outside [-1, 1] are clipped and the target is clipped to the world [0, 512]^2 (as the
    reference's absolute action space), so the agent cannot leave the picture.

    ## Observation space
    ``Dict(visual=Box(0, 255, (S, S, 3), uint8), proprio=(agent x, y, vx, vy) float32)``. The picture is the
    whole world drawn with OpenCV in the reference colours: white floor, grey walls, the light-green goal T
    at (256, 256, pi/4), the grey T with a darker outline, the royal-blue agent with its lighter core on top.
    Checked against the reference's pygame drawing at 512 px resized to 224 (5 scenes, by hand): mean
    |difference| 1.2-1.4 of 255 per channel, along edges only (at most 0.7% of pixels differ by more than 40).

    ## State
    ``(agent x, agent y, block x, block y, block angle, agent vx, agent vy)``: block x, y is the body
    origin (the middle of the bar's top edge), the angle is taken modulo 2 pi. ``set_state`` sets the angle
    before the position, as the reference does (pymunk rotates about the centre of gravity), so a state
    from DINO-WM's released data reproduces its scene; unlike the reference it runs no physics step, so
    ``get_state()`` returns exactly the state that was set. It rebuilds the pymunk space, so the state alone
    fixes what follows (with the same actions, bit-identical to the reference's physics while targets stay
    inside the world).

    ## Rewards and termination
    Reward ``clip(coverage / 0.95, 0, 1)`` of the fixed goal T (the original task's); ``info["coverage"]``.
    Never terminates or truncates (DINO-WM plans towards goal states, not the fixed T).

    ## Success
    ``eval_state``: L2 of (agent xy, block xy) to the goal < 20 and angle difference < pi/9 (DINO-WM);
    also ``coverage``, the fraction of the goal state's T covered by the block, and the two parts of the L2,
    ``agent_dist`` and ``block_dist``.

    ## Starting state
    DINO-WM's sampler: agent xy integers in [50, 450), block xy integers in [100, 400), angle
    ``N(0, 1) * 2 pi - pi``, velocity 0; draws where the agent would touch the block, or where the block
    comes within 40 of a wall (the agent could not get between them to push it free), are redrawn.

    ## Arguments
    ``render_mode="rgb_array"``, ``image_size=224``.

    ## Data policy
    A noisy scripted pusher (``data_policy``): it picks a point on the T's outline, approaches it from outside
    and pushes through it for 30-120 units at a random speed, with Gaussian action noise, then picks another.
    """

    name = "pusht"
    action_dim = 2
    proprio_dim = 4
    state_dim = 7
    default_frameskip = 5
    primary_metric = "success_rate"

    def __init__(self, render_mode: str | None = "rgb_array", image_size: int = 224, img_size: int | None = None):
        self.init_render(render_mode, image_size, img_size=img_size)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.observation_space = spaces.Dict(
            {
                "visual": spaces.Box(0, 255, shape=(self.image_size, self.image_size, 3), dtype=np.uint8),
                "proprio": spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32),
            }
        )
        self.goal_pose = np.array(GOAL_POSE)
        self._verts, self._verts_pose = np.empty((len(_LOCAL), 2)), None
        self._goal_parts = np.concatenate(t_parts(self.goal_pose)).astype(np.float32)
        self._goal_boxes = _part_boxes(self._goal_parts)
        self._build_space()
        self._scale = self.image_size / WORLD
        self._background = self._draw_background()

    # ---------------------------------------------------------------- physics
    def _build_space(self) -> None:
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.damping = 0.0  # velocities vanish every step: the block moves only while it is pushed
        # the reference's walls are segments of radius 2 at 5 and 506 (inner faces at 7 and 504). The kinematic
        # agent can squeeze the block through so thin a wall, so each is a thick segment with the same inner
        # face, reaching past the corners: identical contacts, no tunnelling
        r, lo, hi = WALL_THICK_RADIUS, WALL_LO + WALL_RADIUS, WALL_HI - WALL_RADIUS
        far_lo, far_hi = -2.0 * r, WORLD + 2.0 * r
        for a, b in (((lo - r, far_lo), (lo - r, far_hi)), ((hi + r, far_lo), (hi + r, far_hi)),
                     ((far_lo, lo - r), (far_hi, lo - r)), ((far_lo, hi + r), (far_hi, hi + r))):
            space.add(pymunk.Segment(space.static_body, a, b, r))

        agent = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        agent.position = (256.0, 400.0)
        space.add(agent, pymunk.Circle(agent, AGENT_RADIUS))

        bar_moment = pymunk.moment_for_poly(1.0, [tuple(v) for v in BAR])
        block = pymunk.Body(1.0, 2.0 * bar_moment)  # the reference computes both parts' moments from the bar
        bar, stem = pymunk.Poly(block, [tuple(v) for v in BAR]), pymunk.Poly(block, [tuple(v) for v in STEM])
        block.center_of_gravity = (bar.center_of_gravity + stem.center_of_gravity) / 2  # (0, 45)
        block.position = (256.0, 300.0)
        space.add(block, bar, stem)
        for shape in space.shapes:
            shape.friction, shape.elasticity = 0.0, 0.0
        self._space, self._agent, self._block = space, agent, block

    # ---------------------------------------------------------------- rendering
    def _px(self, pts: np.ndarray) -> np.ndarray:
        """World coordinates -> OpenCV pixel coordinates (pixel centres at integers)."""
        return pts * self._scale - 0.5

    def _draw_background(self) -> np.ndarray:
        img = np.full((self.image_size, self.image_size, 3), 255, dtype=np.uint8)
        draw.fill_polygons(img, [self._px(p) for p in t_parts(self.goal_pose)], GOAL_RGB)
        walls = np.array([(WALL_LO, WALL_HI), (WALL_LO, WALL_LO), (WALL_HI, WALL_LO), (WALL_HI, WALL_HI)])
        draw.outline_polygons(img, [self._px(walls)], WALL_RGB, max(1, int(round(2 * WALL_RADIUS * self._scale))))
        return img

    def _block_vertices(self) -> np.ndarray:
        """(24, 2) world vertices of ``_LOCAL`` for the block's current pose (cached per pose)."""
        (bx, by), angle = self._block.position, self._block.angle
        if self._verts_pose != (bx, by, angle):
            self._verts = _LOCAL @ _rot(angle) + (bx, by)
            self._verts_pose = (bx, by, angle)
        return self._verts

    def render(self) -> np.ndarray:
        """(S, S, 3) uint8 RGB picture of the world."""
        img = self._background.copy()
        # outline = the parts grown by 2 in the outline colour, then the parts shrunk by 2 in the fill colour
        # (the reference strokes every edge with a 4-wide line, the bar/stem joint included)
        verts = draw.fixed_point(self._px(self._block_vertices()[8:])).reshape(4, 4, 2)
        cv2.fillPoly(img, verts[:2], BLOCK_OUTLINE_RGB, cv2.LINE_AA, draw.SHIFT)
        cv2.fillPoly(img, verts[2:], BLOCK_RGB, cv2.LINE_AA, draw.SHIFT)
        # the agent on top, as the reference's pymunk debug draw puts it
        ax, ay = self._agent.position
        center = (ax * self._scale - 0.5, ay * self._scale - 0.5)
        draw.fill_circle(img, center, AGENT_RADIUS * self._scale, AGENT_RGB)
        draw.fill_circle(img, center, (AGENT_RADIUS - 4) * self._scale, AGENT_CORE_RGB)
        return img

    # ---------------------------------------------------------------- gymnasium API
    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return self._sample_state(rng)

    def step(self, action):
        a = np.clip(self.check_action(action), -1.0, 1.0)
        agent, space = self._agent, self._space
        px, py = agent.position
        tx = min(max(px + ACTION_SCALE * float(a[0]), 0.0), float(WORLD))
        ty = min(max(py + ACTION_SCALE * float(a[1]), 0.0), float(WORLD))
        dt = 1.0 / SIM_HZ
        vx, vy = agent.velocity
        for _ in range(SIM_HZ // CONTROL_HZ):
            vx += (K_P * (tx - px) - K_V * vx) * dt
            vy += (K_P * (ty - py) - K_V * vy) * dt
            agent.velocity = (vx, vy)
            space.step(dt)
            # nothing pushes a kinematic body: pymunk moves it by exactly v dt, so track it here (bit-identical
            # to reading agent.position, which costs more than the physics step itself)
            px += vx * dt
            py += vy * dt
        info = self.info()
        reward = min(max(info["coverage"] / COVERAGE_SUCCESS, 0.0), 1.0)
        return self.observation(), reward, False, False, info

    def info(self) -> dict[str, Any]:
        parts = self._block_vertices()[:8].astype(np.float32)
        coverage = _coverage_area(parts, self._goal_parts, self._goal_boxes) / T_AREA
        return {"state": self.get_state(), "coverage": coverage}

    # ---------------------------------------------------------------- TaskEnv API
    def proprio(self) -> np.ndarray:
        (x, y), (vx, vy) = self._agent.position, self._agent.velocity
        return np.array([x, y, vx, vy], dtype=np.float32)

    def get_state(self) -> np.ndarray:
        (ax, ay), (vx, vy) = self._agent.position, self._agent.velocity
        bx, by = self._block.position
        return np.array([ax, ay, bx, by, self._block.angle % (2 * math.pi), vx, vy], dtype=np.float64)

    def set_state(self, state) -> None:
        """Place agent and block at ``state`` (see the class docstring); a bad state raises ``ValueError``.

        Refused: a wrong number of values, NaN/inf, and an agent or block position outside the arena, the
        world ``[0, 512]^2`` (the picture; the env's own steps keep both inside it, the agent by clipping its
        targets, the block by the walls). The angle (any finite value, taken modulo 2 pi) and the agent's
        velocity are not range-checked.
        """
        s = self.check_state(state)
        self.check_position("agent position", s[0:2], 0.0, float(WORLD), "arena")
        self.check_position("block position", s[2:4], 0.0, float(WORLD), "arena")
        # a fresh pymunk space: cached contacts (warm-start impulses) and the spatial index of the old one
        # would make what follows depend on the history, not only on the state (about 0.5 ms)
        self._build_space()
        agent, block = self._agent, self._block
        agent.velocity = (float(s[5]), float(s[6]))
        agent.position = (float(s[0]), float(s[1]))
        # angle first: pymunk rotates about the centre of gravity, so the position set afterwards is exact
        block.angle = float(s[4])
        block.position = (float(s[2]), float(s[3]))
        self._space.reindex_shapes_for_body(agent)
        self._space.reindex_shapes_for_body(block)

    def eval_state(self, goal_state, state) -> dict[str, Any]:
        goal, cur = self.check_state_pair(goal_state, state)
        pos_dist = float(np.linalg.norm(goal[:4] - cur[:4]))
        angle_dist = angle_difference(goal[4], cur[4])
        return {
            "success": bool(pos_dist < SUCCESS_POS and angle_dist < SUCCESS_ANGLE),
            "pos_dist": pos_dist,
            "angle_dist": angle_dist,
            "state_dist": float(np.linalg.norm(goal - cur)),
            "coverage": t_coverage(cur[2:5], goal[2:5]),
            # the two parts of pos_dist: what the action moves directly, and what only contact moves
            "agent_dist": float(np.linalg.norm(goal[:2] - cur[:2])),
            "block_dist": float(np.linalg.norm(goal[2:4] - cur[2:4])),
        }

    def agent_block_distance(self, state: np.ndarray) -> float:
        """Signed distance from the agent's centre to the T's outline (negative inside the T)."""
        outline = (T_OUTLINE @ _rot(state[4]) + state[2:4]).astype(np.float32)
        return -cv2.pointPolygonTest(outline.reshape(-1, 1, 2), (float(state[0]), float(state[1])), True)

    def _sample_state(self, rng: np.random.Generator) -> np.ndarray:
        inner_lo, inner_hi = WALL_LO + WALL_RADIUS + START_WALL_GAP, WALL_HI - WALL_RADIUS - START_WALL_GAP
        while True:  # DINO-WM's distribution, redrawn where the agent touches the T or the T is near a wall
            s = np.array([
                rng.integers(50, 450), rng.integers(50, 450), rng.integers(100, 400), rng.integers(100, 400),
                (rng.standard_normal() * 2 * math.pi - math.pi) % (2 * math.pi), 0.0, 0.0,
            ], dtype=np.float64)
            verts = T_OUTLINE @ _rot(s[4]) + s[2:4]
            if self.agent_block_distance(s) > AGENT_RADIUS + 1.0 and verts.min() > inner_lo and verts.max() < inner_hi:
                return s

    def sample_start_goal(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        start = self._sample_state(rng)
        return start, self._sample_state(rng)

    def data_policy(self, rng: np.random.Generator) -> Callable[..., np.ndarray]:
        """A noisy scripted pusher bound to this env: ``policy(obs, state=None) -> action``.

        It reads the scene from ``state`` (default: this env's ``get_state()``), so it runs in the env's
        process. Each push picks, of 8 random candidates (a point on the T's outline, uniform over its length,
        and a direction within 35 degrees of the inward normal, 30-120 units long), the one that brings the
        block's centre of gravity closest to a random aim point in the central [100, 412]^2; the agent goes
        round the block's bounding circle to the push's entry point, moves in to 25 units before the contact
        and pushes through it. Commanded steps: 40-60 units while approaching, 10-30 while pushing (the PD
        agent covers about half); Gaussian noise of std 0.03 on every action. Pushes that would drive the
        block into a wall closer than 40 are cut short, and unfinished approaches are abandoned.
        """
        return _ScriptedPusher(self, rng)


class _ScriptedPusher:
    """State machine of ``PushTEnv.data_policy``.

    Phases: ``orbit`` (go around the block, outside its bounding circle, to the entry point of the push),
    ``enter`` (straight in along the push direction to just outside the contact point), ``push`` (through
    the contact point). Going around the block matters: driving straight through it would shove the block
    into a wall, where the kinematic agent squeezes it into the wall.
    """

    NOISE = 0.03  # action noise std (3 world units)
    CLEARANCE = AGENT_RADIUS + 10.0  # the approach ends this far outside the contact point
    MAX_APPROACH = 60  # steps before an unfinished approach is abandoned
    MAX_STEPS = 100  # steps before an unfinished push (a block stuck at a wall) is abandoned
    SAFE_LO, SAFE_HI = 100.0, WORLD - 100.0  # pushes aim the block's centre of gravity into this square
    ENTRY_LO, ENTRY_HI = 25.0, WORLD - 25.0  # entry points must lie inside the walls
    CANDIDATES = 8
    WALL_GAP = 40.0  # a push ends when it would move the block further towards a wall closer than this
    COG = np.array([0.0, 45.0])  # the block's centre of gravity in its body frame
    #: the block's bounding circle about its centre of gravity, grown by the agent's radius and a margin
    RADIUS = float(np.max(np.linalg.norm(T_OUTLINE - COG, axis=1))) + AGENT_RADIUS + 8.0

    def __init__(self, env: PushTEnv, rng: np.random.Generator):
        self.env, self.rng = env, rng
        self._edges = np.roll(T_OUTLINE, -1, axis=0) - T_OUTLINE
        self._lengths = np.linalg.norm(self._edges, axis=1)
        x, y = T_OUTLINE[:, 0], T_OUTLINE[:, 1]
        orientation = np.sign(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))  # shoelace sign
        self._normals = orientation * np.stack([self._edges[:, 1], -self._edges[:, 0]], 1) / self._lengths[:, None]
        self._phase: str | None = None

    def _new_push(self, state: np.ndarray) -> None:
        """Pick the contact point, direction and length of the next push: of a few random candidates whose
        entry point lies inside the walls, the one that brings the block's centre of gravity closest to a
        random aim point in the central square (so the block travels around instead of jamming at a wall)."""
        rng, rot, pos = self.rng, _rot(state[4]), state[2:4]
        cog = self.COG @ rot + pos
        aim = rng.uniform(self.SAFE_LO, self.SAFE_HI, size=2)
        best, best_score = None, np.inf
        for _ in range(self.CANDIDATES):
            i = rng.choice(len(self._lengths), p=self._lengths / self._lengths.sum())
            contact = (T_OUTLINE[i] + rng.uniform(0.1, 0.9) * self._edges[i]) @ rot + pos
            direction = -(self._normals[i] @ rot) @ _rot(rng.uniform(-math.radians(35), math.radians(35)))
            length = rng.uniform(30.0, 120.0)
            # entry: back from the contact along the push direction until outside the bounding circle, or as
            # far as the walls allow; a push whose start (CLEARANCE back) is outside the walls is unusable
            q = contact - cog
            qd = float(q @ direction)
            back = max(self.CLEARANCE, qd + math.sqrt(max(qd * qd - q @ q + self.RADIUS**2, 0.0)))
            room = self._room(contact, -direction)
            entry = contact - direction * min(back, room)
            score = float(np.linalg.norm(cog + direction * length - aim))
            score += (1e6 if room < self.CLEARANCE else 0.0) + (1e3 if self._towards_wall(state, direction) else 0.0)
            if score < best_score:
                best, best_score = (contact, direction, length, entry), score
        contact, direction, length, entry = best
        self._entry = np.clip(entry, self.ENTRY_LO, self.ENTRY_HI)
        self._start = np.clip(contact - direction * self.CLEARANCE, self.ENTRY_LO, self.ENTRY_HI)
        self._direction, self._length, self._steps = direction, length, 0
        self._approach_step, self._push_step = rng.uniform(40.0, 60.0), rng.uniform(10.0, 30.0)
        self._phase = "orbit"

    def _room(self, point: np.ndarray, direction: np.ndarray) -> float:
        """How far one can go from ``point`` along the unit ``direction`` before leaving the entry square."""
        room = np.inf
        for p, d in zip(point, direction):
            if d > 1e-9:
                room = min(room, (self.ENTRY_HI - p) / d)
            elif d < -1e-9:
                room = min(room, (self.ENTRY_LO - p) / d)
        return float(room)

    def _near_walls(self, state: np.ndarray) -> tuple[list[bool], list[bool]]:
        """Per axis, whether the block is closer than ``WALL_GAP`` to the low / the high wall."""
        verts = T_OUTLINE @ _rot(state[4]) + state[2:4]
        lo, hi = verts.min(axis=0).tolist(), verts.max(axis=0).tolist()
        return [v < WALL_LO + self.WALL_GAP for v in lo], [v > WALL_HI - self.WALL_GAP for v in hi]

    def _towards_wall(self, state: np.ndarray, direction: np.ndarray) -> bool:
        """Whether pushing along ``direction`` moves the block into a wall closer than ``WALL_GAP``."""
        near_lo, near_hi = self._near_walls(state)
        return any((lo and d < 0) or (hi and d > 0) for lo, hi, d in zip(near_lo, near_hi, direction.tolist()))

    def _orbit_move(self, agent: np.ndarray, state: np.ndarray) -> np.ndarray | None:
        """Next displacement towards the entry point around the block's bounding circle; None once there."""
        to_entry = self._entry - agent
        dist = float(np.linalg.norm(to_entry))
        if dist < 5.0:
            return None
        cog = self.COG @ _rot(state[4]) + state[2:4]
        rel, entry_rel = agent - cog, self._entry - cog
        r = float(np.linalg.norm(rel))
        # the circle to stay out of: the bounding circle, or smaller when a wall forced the entry inside it
        radius = min(self.RADIUS, float(np.linalg.norm(entry_rel)) - 1.0)
        step = self._approach_step
        if r < radius - 2.0:  # too close to the block: back away from its centre
            return rel / max(r, 1e-6) * step
        t = float(np.clip(-(rel @ to_entry) / (dist * dist), 0.0, 1.0))
        if np.linalg.norm(rel + t * to_entry) >= radius - 2.0:  # the straight way stays outside the circle
            return to_entry * min(1.0, step / dist)
        here, there = math.atan2(rel[1], rel[0]), math.atan2(entry_rel[1], entry_rel[0])
        turn = (there - here + math.pi) % (2 * math.pi) - math.pi  # walk along the circle, the short way round
        nxt = here + math.copysign(min(abs(turn), step / radius), turn)
        return cog + radius * np.array([math.cos(nxt), math.sin(nxt)]) - agent

    def _guard(self, move: np.ndarray, agent: np.ndarray, state: np.ndarray) -> np.ndarray:
        """Drop the components of ``move`` towards a wall that the block is close to while the agent is near
        the block: the kinematic agent would squeeze the block into that wall."""
        near_lo, near_hi = self._near_walls(state)
        if not (any(near_lo) or any(near_hi)) or self.env.agent_block_distance(state) > AGENT_RADIUS + 20.0:
            return move
        return np.array([0.0 if (lo and m < 0) or (hi and m > 0) else m
                         for lo, hi, m in zip(near_lo, near_hi, move.tolist())])

    def __call__(self, obs: dict[str, np.ndarray] | None = None, state: np.ndarray | None = None) -> np.ndarray:
        state = self.env.get_state() if state is None else np.asarray(state, dtype=np.float64)
        agent = state[:2]
        move = None
        for _ in range(4):  # at most: finish a push, start a new one, change phase twice, act
            if self._phase is None:
                self._new_push(state)
            if self._steps >= (self.MAX_APPROACH if self._phase in ("orbit", "enter") else self.MAX_STEPS):
                self._phase = None
                continue
            if self._phase == "orbit":
                move = self._orbit_move(agent, state)
                if move is None:
                    self._phase = "enter"
                    continue
                break
            if self._phase == "enter":
                offset = self._start - agent
                dist = float(np.linalg.norm(offset))
                if dist >= 4.0:  # slow down to the push speed for the last 40 units, to arrive without overshoot
                    move = offset * min(1.0, (self._approach_step if dist > 40.0 else self._push_step) / dist)
                    break
                self._phase = "push"
            # push until the agent has travelled the push length past the contact point, or until the block
            # would be pushed into a wall it is already close to
            if self._towards_wall(state, self._direction) or (
                float((agent - self._start) @ self._direction) >= self.CLEARANCE + self._length
            ):
                self._phase = None
                continue
            move = self._direction * self._push_step
            break
        self._steps += 1
        move = np.zeros(2) if move is None else self._guard(move, agent, state)
        a = move / ACTION_SCALE + self.rng.normal(0.0, self.NOISE, size=2)
        return np.clip(a, -1.0, 1.0).astype(np.float32)

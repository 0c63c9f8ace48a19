"""PointMaze env: registration, gymnasium checks, determinism, dynamics, walls, success, colours, bad input."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ddpwm.envs  # noqa: F401  (registers the ids)
from ddpwm.envs import pointmaze as pm
from env_helpers import policy_rollout

IMG = 64


def make(image_size: int = IMG) -> pm.PointMazeEnv:
    return gym.make("ddpwm/PointMaze-v0", image_size=image_size).unwrapped


def distance_to_walls(env: pm.PointMazeEnv, x: float, y: float) -> float:
    """Euclidean distance from (x, y) to the nearest wall cell (0 inside one)."""
    b = env._boxes
    dx = np.maximum(np.maximum(b[:, 0] - x, x - b[:, 1]), 0.0)
    dy = np.maximum(np.maximum(b[:, 2] - y, y - b[:, 3]), 0.0)
    return float(np.min(np.hypot(dx, dy)))


def test_registered_and_passes_check_env():
    env = make()
    assert isinstance(env, pm.PointMazeEnv)
    check_env(env, skip_render_check=False)
    obs, info = env.reset(seed=0)
    assert obs["visual"].shape == (IMG, IMG, 3) and obs["visual"].dtype == np.uint8
    assert obs["proprio"].shape == (4,) and obs["proprio"].dtype == np.float32
    np.testing.assert_allclose(obs["proprio"], info["state"], rtol=1e-6)
    assert env.is_free(*info["state"][:2])


def test_same_seed_and_actions_give_same_states_and_frames():
    runs = []
    for _ in range(2):
        env = make()
        runs.append(policy_rollout(env, seed=11, policy_seed=5, steps=40))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert np.abs(np.diff(runs[0][0][:, :2], axis=0)).sum() > 0.1


def test_free_space_dynamics_match_the_mujoco_point_model():
    env = make()
    env.reset(seed=0, options={"state": [2.8, 1.0, 0.0, 0.0]})  # bottom corridor, far from walls
    x, v = 2.8, 0.0
    m, dt, b = pm.BALL_MASS, pm.DT, pm.JOINT_DAMPING
    for _ in range(3):
        _, _, _, _, info = env.step(np.array([0.0, 1.0]))
        for _ in range(pm.FRAME_SKIP):  # implicit-damping Euler, force 100 * a
            v = (m * v + dt * 100.0) / (m + dt * b)
            x += v * dt
    np.testing.assert_allclose(info["state"][[1, 3]], [1.0 + (x - 2.8), v], rtol=1e-9, atol=1e-12)
    assert info["state"][0] == pytest.approx(2.8) and info["state"][2] == pytest.approx(0.0)
    assert pm.BALL_MASS == pytest.approx(4.18879, abs=1e-5)


def test_velocity_is_clipped_before_each_step():
    env = make()
    env.reset(seed=0, options={"state": [2.8, 0.8, 0.0, 50.0]})
    _, _, _, _, info = env.step(np.zeros(2))
    moved = info["state"][1] - 0.8
    assert 0.2 < moved <= pm.MAX_SPEED * pm.DT * pm.FRAME_SKIP + 1e-9  # at most 5 units/s for 0.05 s
    assert info["state"][3] <= pm.MAX_SPEED


def test_ball_cannot_pass_the_middle_wall():
    env = make()
    env.reset(seed=0, options={"state": [0.8, 0.8, 0.0, 0.0]})  # top corridor, middle wall below
    for _ in range(100):
        _, _, _, _, info = env.step(np.array([1.0, 0.0]))  # full force into the wall
        assert info["state"][0] < 1.3 - pm.BALL_RADIUS + 0.02
    assert info["state"][0] > 1.3 - pm.BALL_RADIUS - 0.01  # it does rest against the wall


def test_random_walk_never_enters_walls_and_crosses_only_via_the_open_side():
    env = make()
    rng = np.random.default_rng(0)
    visited_bottom = False
    for episode in range(4):
        _, info = env.reset(seed=episode)
        for t in range(300):
            a = np.clip(rng.normal(0.0, 1.0, size=2) + np.array([0.6, 0.8]) * np.sign(np.sin(t / 30 + episode)), -1, 1)
            _, _, _, _, info = env.step(a)
            x, y = info["state"][:2]
            assert distance_to_walls(env, x, y) > pm.BALL_RADIUS - 0.02, (episode, t, x, y)
            if 1.3 - pm.BALL_RADIUS + 0.03 < x < 2.3 + pm.BALL_RADIUS - 0.03:  # between the corridors: open side
                assert y > 2.3 + pm.BALL_RADIUS - 0.03
            visited_bottom |= x > 2.3
    assert visited_bottom


def test_success_criterion_on_hand_made_states():
    env = make()
    goal = np.array([0.8, 0.8, 0.0, 0.0])
    assert env.eval_state(goal, np.array([0.8, 1.29, 3.0, -3.0]))["success"]  # velocity does not matter
    res = env.eval_state(goal, np.array([0.8, 1.31, 0.0, 0.0]))
    assert not res["success"] and res["pos_dist"] == pytest.approx(0.51)
    start, goal = env.sample_start_goal(np.random.default_rng(0))
    assert env.is_free(*start[:2]) and env.is_free(*goal[:2])
    assert np.all(np.abs(start[2:]) <= pm.SAMPLE_SPEED)


def test_render_colours_at_known_pixels():
    env = make(image_size=224)
    obs, _ = env.reset(seed=0, options={"state": [2.5, 1.5, 0.0, 0.0]})  # checker edges at 0.8, 2.8
    img = obs["visual"]

    def px(x, y):
        u, v = env.to_pixels(x, y)
        return img[int(round(v)), int(round(u))]

    np.testing.assert_array_equal(px(1.8, 0.8), pm.WALL_RGB)  # middle wall cell (row 2, col 1)
    np.testing.assert_array_equal(px(-0.2, -0.2), pm.WALL_RGB)  # corner cell
    np.testing.assert_array_equal(px(2.5, 1.5), pm.BALL_RGB)  # the ball
    assert tuple(px(0.5, 2.5)) in pm.FLOOR_RGB  # free cell, far from the ball
    # the ball is drawn with radius 0.2: 0.15 from its centre is green, 0.25 away is floor
    np.testing.assert_array_equal(px(2.5, 1.65), pm.BALL_RGB)
    assert tuple(px(2.5, 1.75)) in pm.FLOOR_RGB


def test_bad_input_raises_or_clips():
    env = make()
    env.reset(seed=0, options={"state": [2.8, 1.0, 0.0, 0.0]})
    with pytest.raises(ValueError, match="pointmaze.*inf"):
        env.step(np.array([np.inf, 0.0]))
    with pytest.raises(ValueError, match="pointmaze.*shape"):
        env.step(np.zeros((1, 2)))
    with pytest.raises(ValueError, match="pointmaze.*4 values"):
        env.set_state(np.zeros(3))
    with pytest.raises(ValueError, match="pointmaze.*outside"):
        env.set_state([9.0, 1.0, 0.0, 0.0])
    env.step(np.array([0.0, 30.0]))  # clipped to (0, 1)
    clipped = env.get_state()
    env.set_state([2.8, 1.0, 0.0, 0.0])
    env.step(np.array([0.0, 1.0]))
    np.testing.assert_array_equal(env.get_state(), clipped)


def test_a_reused_env_behaves_like_a_fresh_one():
    """Resetting into a state must not carry pymunk's cached contacts over from the previous episode."""
    used = make()
    used.reset(seed=0, options={"state": [0.8, 0.8, 0.0, 0.0]})
    for _ in range(30):  # rest against the middle wall
        used.step(np.array([1.0, 0.3]))
    runs = []
    for env in (used, make()):
        _, info = env.reset(seed=0, options={"state": [1.1, 1.0, 4.0, 0.0]})  # towards the same wall
        states = [info["state"]]
        for _ in range(10):
            _, _, _, _, info = env.step(np.array([1.0, -0.2]))
            states.append(info["state"])
        runs.append(np.stack(states))
    np.testing.assert_array_equal(runs[0], runs[1])

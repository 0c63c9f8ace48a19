"""Rope env (Taichi MPM): gymnasium checks, pushes that hit or miss, conservation, determinism, goals, render."""

import dataclasses

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ddpwm.envs  # noqa: F401  (registers the ids)
from ddpwm.envs.mpm import MPMSimulator, SimulationError
from ddpwm.envs.mpm.env import BACKGROUND_RGB, world_to_pixel
from ddpwm.envs.rope import RopeEnv
from env_helpers import deterministic_mpm_env

IMG = 64


@pytest.fixture(scope="module")
def env(request):
    """One deterministic Rope env for the module (its kernels compile once); cache in pytest's cache folder."""
    yield from deterministic_mpm_env(request, "ddpwm/Rope-v0", IMG)


def straight_rope(env: RopeEnv) -> np.ndarray:
    """The start state of a horizontal rope centred at the origin."""
    obs, info = env.reset(seed=0, options={"state": env._straight.reshape(-1)})
    return info["state"]


def rope_length(env: RopeEnv, state: np.ndarray) -> float:
    line = env.centreline(state.reshape(-1, 2))
    return float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())


def test_registered_and_passes_check_env(env):
    assert isinstance(env, RopeEnv) and env.state_dim == 800 and env.n_particles == 400
    check_env(env, skip_render_check=False)
    obs, info = env.reset(seed=0)
    assert obs["visual"].shape == (IMG, IMG, 3) and obs["visual"].dtype == np.uint8
    assert obs["proprio"].shape == (2,) and obs["proprio"].dtype == np.float32
    assert info["state"].shape == (800,) and info["state"].dtype == np.float32


def test_push_through_the_rope_moves_it_and_a_miss_leaves_it_still(env):
    s0 = straight_rope(env)
    obs, _, _, _, info = env.step(np.array([2.5, 2.0, 2.5, 1.0]))  # far from the rope (y = 0)
    np.testing.assert_allclose(info["state"], s0, atol=1e-6)
    np.testing.assert_array_equal(obs["proprio"], [2.5, 1.0])
    obs, _, _, _, info = env.step(np.array([0.0, -0.6, 0.0, 0.6]))  # across the rope's middle
    moved = info["state"].reshape(-1, 2)
    middle = np.abs(env._straight[:, 0]) < 0.2
    assert moved[middle, 1].min() > 0.6  # the middle went with the pusher (radius 0.1) past y = 0.6
    assert np.abs(moved[~middle, 1]).min() < 0.2  # the ends lag behind: the rope bent
    assert abs(rope_length(env, info["state"]) / rope_length(env, s0) - 1) < 0.03  # and did not stretch


def test_push_sequence_conserves_mass_stays_finite_and_on_the_table(env):
    env.reset(seed=3)
    policy = env.data_policy(np.random.default_rng(3))
    obs, info = env.observation(), {"state": env.get_state()}
    l0 = rope_length(env, info["state"])
    for _ in range(5):
        before = info["state"]
        obs, _, _, _, info = env.step(policy(obs))
        assert np.isfinite(info["state"]).all()
        assert np.abs(info["state"]).max() < 3.5  # nothing left the table
        np.testing.assert_allclose(env.sim.grid_mass(), env.sim.total_mass, rtol=1e-5)
    assert np.abs(info["state"] - before).max() > 0.05  # the data policy's pushes hit the rope
    assert abs(rope_length(env, info["state"]) / l0 - 1) < 0.05


def test_deterministic_mode_replays_bit_identically(env):
    runs = []
    for _ in range(2):
        obs, info = env.reset(seed=11)
        policy = env.data_policy(np.random.default_rng(5))
        states = [info["state"]]
        for _ in range(2):
            obs, _, _, _, info = env.step(policy(obs))
            states.append(info["state"])
        runs.append(np.stack(states))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert np.abs(runs[0][-1] - runs[0][0]).max() > 0.05


def test_render_shows_the_rope_where_the_state_says(env):
    obs, info = env.reset(seed=4)
    img = obs["visual"].astype(int)
    px = world_to_pixel(info["state"].reshape(-1, 2), IMG)
    cols, rows = px[:, 0].astype(int), px[:, 1].astype(int)
    diff = np.abs(img - np.array(BACKGROUND_RGB)).sum(-1)  # (S, S) distance from the table colour
    assert (diff[rows, cols] > 60).all()  # every particle's pixel shows rope
    drawn = np.argwhere(diff > 60)  # (K, 2) rows, cols
    np.testing.assert_allclose(drawn.mean(0) + 0.5, [px[:, 1].mean(), px[:, 0].mean()], atol=1.0)
    near = np.zeros((IMG, IMG), bool)
    for r, c in zip(rows, cols):
        near[max(r - 3, 0) : r + 4, max(c - 3, 0) : c + 4] = True
    assert (img[~near] == BACKGROUND_RGB).all()  # away from the rope only the table


def test_state_round_trip_eval_and_bad_state(env):
    start, goal = env.sample_start_goal(np.random.default_rng(0))
    obs, info = env.reset(seed=0, options={"state": goal})
    np.testing.assert_array_equal(info["state"], goal)
    assert env.eval_state(goal, info["state"]) == {"success": True, "chamfer": 0.0}
    far = env.eval_state(goal, start)
    assert not far["success"] and far["chamfer"] > env.success_threshold
    with pytest.raises(ValueError, match="rope: state must have 800 values"):
        env.set_state(np.zeros(10))
    with pytest.raises(ValueError, match="rope: invalid state"):
        env.set_state(np.full(800, 3.45))
    with pytest.raises(ValueError, match="rope: action must have shape"):
        env.step(np.zeros(3))


def test_goals_are_the_start_rotated_up_to_90_degrees_and_shifted(env):
    rng = np.random.default_rng(1)
    for _ in range(20):
        start, goal = (x.reshape(-1, 2).astype(np.float64) for x in env.sample_start_goal(rng))
        a, b = start - start.mean(0), goal - goal.mean(0)
        angle = np.arctan2((a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum(), (a * b).sum())  # best rotation a -> b
        assert -1e-3 <= np.degrees(angle) <= 90 + 1e-3
        c, s = np.cos(angle), np.sin(angle)
        np.testing.assert_allclose(a @ np.array([[c, s], [-s, c]]), b, atol=1e-4)  # rigid: shape kept
        rotated_centre = start.mean(0)  # rotation is about the centroid, so the centroid moves by the shift only
        assert np.abs(goal.mean(0) - rotated_centre).max() <= 1.0 + 1e-4
        assert np.abs(start).max() <= 3.0 and np.abs(goal).max() <= 3.0


def test_a_blown_up_step_raises_naming_the_env_and_step(env):
    env.reset(seed=0, options={"state": env._straight.reshape(-1)})
    stable = env.sim
    try:
        env.sim = MPMSimulator(dataclasses.replace(stable.cfg, cfl=40.0))  # dt far beyond the stable limit
        env.sim.set_positions(env._straight)
        with pytest.raises(SimulationError, match=r"rope: MPM simulation blew up in env step \d"):
            for _ in range(3):
                env.step(np.array([0.0, -0.6, 0.0, 0.6]))
    finally:
        env.sim = stable


@pytest.mark.slow
def test_a_collection_sized_run_stays_stable(env):
    """30 data-policy episodes of 5 steps and one of 40: no blow-up, nothing leaves the table, mass kept."""
    for episode in range(31):
        obs, info = env.reset(seed=episode)
        policy = env.data_policy(np.random.default_rng(episode))
        for _ in range(5 if episode < 30 else 40):
            obs, _, _, _, info = env.step(policy(obs))
        assert np.isfinite(info["state"]).all() and np.abs(info["state"]).max() < 3.5
        np.testing.assert_allclose(env.sim.grid_mass(), env.sim.total_mass, rtol=1e-5)

"""Granular env (Taichi MPM sand): gymnasium checks, a push moves and spreads the pile, conservation, goals."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ddpwm.envs  # noqa: F401  (registers the ids)
from ddpwm.envs.granular import GranularEnv
from ddpwm.envs.mpm.env import BACKGROUND_RGB, world_to_pixel
from env_helpers import deterministic_mpm_env

IMG = 64


@pytest.fixture(scope="module")
def env(request):
    """One deterministic Granular env for the module (its kernels compile once); cache in pytest's cache folder."""
    yield from deterministic_mpm_env(request, "ddpwm/Granular-v0", IMG)


def test_registered_and_passes_check_env(env):
    assert isinstance(env, GranularEnv) and env.state_dim == 2048 and env.n_particles == 1024
    check_env(env, skip_render_check=False)
    obs, info = env.reset(seed=0)
    assert obs["visual"].shape == (IMG, IMG, 3) and obs["proprio"].dtype == np.float32
    assert info["state"].shape == (2048,)


def test_a_board_push_clears_its_path_and_gathers_the_sand_in_front(env):
    p0 = env._lattice  # the 2.2 x 2.2 patch centred at the origin, unjittered
    env.reset(seed=0, options={"state": p0.reshape(-1)})
    _, _, _, _, info = env.step(np.array([0.0, -1.7, 0.0, 0.2]))  # board 1.3 wide, up into the middle
    p = info["state"].reshape(-1, 2)

    def swept(q):
        return ((np.abs(q[:, 0]) < 0.5) & (q[:, 1] > -1.1) & (q[:, 1] < 0.0)).sum()

    def in_front(q):
        return ((np.abs(q[:, 0]) < 0.6) & (q[:, 1] > 0.3) & (q[:, 1] < 0.7)).sum()

    assert swept(p0) > 150 and swept(p) < 10  # the board's path is (almost) empty now
    assert in_front(p) > 2 * in_front(p0)  # the sand it met is heaped up in front of it
    corner = (p0[:, 0] < -0.9) & (p0[:, 1] < -0.9)
    np.testing.assert_allclose(p[corner], p0[corner], atol=0.02)  # far from the board (almost) nothing moved
    _, _, _, _, info2 = env.step(np.array([2.5, 2.5, 2.5, 2.0]))  # a push that misses: the sand stays put
    np.testing.assert_allclose(info2["state"], info["state"], atol=1e-6)


def test_a_push_out_of_the_pile_spreads_it(env):
    p0 = env._lattice
    env.reset(seed=0, options={"state": p0.reshape(-1)})
    _, _, _, _, info = env.step(np.array([0.0, 0.0, 0.0, 2.0]))  # from the centre out past the top edge
    p = info["state"].reshape(-1, 2)
    assert (p[:, 1] > p0[:, 1].max() + 0.1).sum() > 100  # sand was carried out of the patch
    assert np.ptp(p[:, 1]) > np.ptp(p0[:, 1]) + 1.0  # the pile now covers a longer stretch of the table


def test_push_sequence_conserves_mass_stays_finite_and_on_the_table(env):
    obs, info = env.reset(seed=2)
    policy = env.data_policy(np.random.default_rng(2))
    changed = 0
    for _ in range(4):
        before = info["state"]
        obs, _, _, _, info = env.step(policy(obs))
        assert np.isfinite(info["state"]).all() and np.abs(info["state"]).max() < 3.5
        np.testing.assert_allclose(env.sim.grid_mass(), env.sim.total_mass, rtol=1e-5)
        changed += np.abs(info["state"] - before).max() > 0.05
    assert changed >= 3  # the data policy's pushes pass through the material


def test_deterministic_mode_replays_bit_identically(env):
    runs = []
    for _ in range(2):
        obs, info = env.reset(seed=5)
        policy = env.data_policy(np.random.default_rng(6))
        obs, _, _, _, info = env.step(policy(obs))
        runs.append(info["state"])
    np.testing.assert_array_equal(runs[0], runs[1])


def test_goals_are_the_start_shrunk_and_shifted(env):
    rng = np.random.default_rng(0)
    for _ in range(20):
        start, goal = (x.reshape(-1, 2).astype(np.float64) for x in env.sample_start_goal(rng))
        a, b = start - start.mean(0), goal - goal.mean(0)
        scale = (a * b).sum() / (a * a).sum()
        assert 0.6 - 1e-4 <= scale <= 0.9 + 1e-4
        np.testing.assert_allclose(scale * a, b, atol=1e-4)
        assert np.abs(goal.mean(0) - start.mean(0)).max() <= 1.0 + 1e-4
        assert np.abs(goal).max() <= 3.0
    res = env.eval_state(goal.reshape(-1), goal.reshape(-1))
    assert res == {"success": True, "chamfer": 0.0}


def test_render_shows_the_sand_where_the_state_says(env):
    obs, info = env.reset(seed=1)
    img = obs["visual"].astype(int)
    px = world_to_pixel(info["state"].reshape(-1, 2), IMG)
    diff = np.abs(img - np.array(BACKGROUND_RGB)).sum(-1)
    assert (diff[px[:, 1].astype(int), px[:, 0].astype(int)] > 60).all()
    drawn = np.argwhere(diff > 60)
    np.testing.assert_allclose(drawn.mean(0) + 0.5, [px[:, 1].mean(), px[:, 0].mean()], atol=1.0)
    corner = img[:8, :8]  # the pile starts within 2.3 of the centre: the image corners show the table
    assert (corner == BACKGROUND_RGB).all()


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

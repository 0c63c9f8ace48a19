"""Wall env: registration, gymnasium checks, determinism, door-only crossing, success, colours, bad input."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ddpwm.envs  # noqa: F401  (registers the ids)
from ddpwm.envs.wall import WallEnv
from env_helpers import policy_rollout

IMG = 64


def make(**kw) -> WallEnv:
    return gym.make("ddpwm/Wall-v0", image_size=kw.pop("image_size", IMG), **kw).unwrapped


@pytest.mark.parametrize("random_wall", [False, True])
def test_registered_and_passes_check_env(random_wall):
    env = make(random_wall=random_wall)
    assert isinstance(env, WallEnv)
    check_env(env, skip_render_check=False)
    obs, info = env.reset(seed=0)
    assert obs["visual"].shape == (IMG, IMG, 3) and obs["visual"].dtype == np.uint8
    assert obs["proprio"].shape == (2,) and obs["proprio"].dtype == np.float32
    assert info["state"].shape == (env.state_dim,)
    np.testing.assert_array_equal(env.render(), obs["visual"])


def test_same_seed_and_actions_give_same_states_and_frames():
    runs = []
    for _ in range(2):
        env = make(random_wall=True)
        runs.append(policy_rollout(env, seed=7, policy_seed=3, steps=30))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert np.ptp(runs[0][0][:, 0]) > 1.0  # the dot did move


def test_reset_into_given_state_and_set_state_round_trip():
    env = make(random_wall=True)
    s = np.array([12.25, 40.5, 25, 17], dtype=np.float64)
    obs, info = env.reset(seed=1, options={"state": s})
    np.testing.assert_array_equal(info["state"], s)
    np.testing.assert_allclose(obs["proprio"], s[:2])
    assert env.layout == (25, 17)
    env.set_state([50.0, 20.0, 32, 30])
    np.testing.assert_array_equal(env.get_state(), [50.0, 20.0, 32, 30])


def test_dot_stops_at_the_wall_outside_the_door():
    env = make()
    env.reset(seed=0, options={"state": [20.0, 10.0, 32, 30]})  # row 10: far from the door (26..34)
    for _ in range(4):  # 22, 24, 26, 28
        env.step(np.array([1.0, 0.0], dtype=np.float32))
    for hit in range(1, 9):
        _, _, _, _, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
        # stopped 0.5 px before the wall face (column 29); the reference's push-back also adds 0.5 px in y
        np.testing.assert_allclose(info["state"][:2], [28.5, 10.0 + 0.5 * hit])


def test_dot_passes_through_the_door():
    env = make()
    env.reset(seed=0, options={"state": [20.0, 30.0, 32, 30]})
    for _ in range(15):
        _, _, _, _, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
    assert info["state"][0] == pytest.approx(50.0)  # 15 * 2 px, straight through the door
    assert info["state"][1] == pytest.approx(30.0)


def test_random_walk_crosses_only_through_the_door_and_stays_inside():
    env = make(random_wall=True)
    rng = np.random.default_rng(0)
    crossings = 0
    for episode in range(6):
        _, info = env.reset(seed=episode)
        wall_x, door_y = env.layout
        prev = info["state"][:2]
        for t in range(400):
            # noisy walk, steered towards the door row and back and forth across the wall
            a = rng.uniform(-0.8, 0.8, size=2)
            a[0] += 0.5 if (t // 50) % 2 == 0 else -0.5
            a[1] += 0.4 * np.clip(door_y - prev[1], -1, 1)
            _, _, _, _, info = env.step(a)
            cur = info["state"][:2]
            assert 4.0 < cur[0] < 60.0 and 4.0 < cur[1] < 60.0, cur
            in_wall_cols = wall_x - 3 <= cur[0] <= wall_x + 3
            assert not (in_wall_cols and abs(cur[1] - door_y) > 4), (cur, env.layout)
            if np.sign(prev[0] - wall_x) != np.sign(cur[0] - wall_x):
                crossings += 1
                t = (wall_x - prev[0]) / (cur[0] - prev[0])
                assert abs(prev[1] + t * (cur[1] - prev[1]) - door_y) <= 4.0
            prev = cur
    assert crossings >= 6  # the walk did go through the door, so the checks above were exercised


def test_door_is_the_only_way_across_when_pushed_at_every_row():
    env = make()
    passed = []
    for y in np.arange(6.0, 59.0, 1.0):
        env.reset(seed=0, options={"state": [22.0, y, 32, 30]})
        for _ in range(7):  # through the door at step 7; a blocked dot stays at x = 28.5
            _, _, _, _, info = env.step(np.array([1.0, 0.0]))
        passed.append(info["state"][0] > 35.0)
    rows = np.arange(6.0, 59.0, 1.0)[np.array(passed)]
    assert rows.min() == 26.0 and rows.max() == 34.0 and len(rows) == 9


def test_success_criterion_on_hand_made_states():
    env = make()
    goal = np.array([40.0, 30.0, 32, 30])
    assert env.eval_state(goal, np.array([40.0, 34.4, 32, 30]))["success"]
    res = env.eval_state(goal, np.array([40.0, 34.6, 32, 30]))
    assert not res["success"] and res["pos_dist"] == pytest.approx(4.6)
    start, goal = env.sample_start_goal(np.random.default_rng(0))
    assert (start[0] - 32) * (goal[0] - 32) < 0  # opposite rooms
    assert not env.eval_state(goal, start)["success"]


def test_render_colours_at_known_pixels():
    env = make(image_size=224)
    obs, _ = env.reset(seed=0, options={"state": [15.0, 45.0, 32, 30]})
    img = obs["visual"]

    def px(gx, gy):  # output pixel whose centre maps onto the centre of grid cell (gx, gy)
        return img[int(round((gy + 0.5) * 224 / 65 - 0.5)), int(round((gx + 0.5) * 224 / 65 - 0.5))]

    np.testing.assert_array_equal(px(32, 10), [0, 0, 0])  # wall, away from the door
    np.testing.assert_array_equal(px(32, 30), [255, 255, 255])  # the open door
    assert px(4, 20).max() <= 8  # the 1-px left border (bilinear upscaling blurs its edge)
    np.testing.assert_array_equal(px(45, 20), [255, 255, 255])  # floor
    r, g, b = px(15, 45).astype(int)  # the dot: red
    assert r == 255 and g < 40 and b < 40


def test_random_wall_layouts_vary_and_are_drawn():
    env = make(random_wall=True, image_size=65)
    layouts = set()
    for seed in range(8):
        obs, _ = env.reset(seed=seed)
        wall_x, door_y = env.layout
        layouts.add(env.layout)
        assert 20 <= wall_x < 45 and 10 <= door_y < 55
        far = 5 if door_y > 30 else 58
        np.testing.assert_array_equal(obs["visual"][far, wall_x], [0, 0, 0])
        assert obs["visual"][door_y, wall_x].min() > 200
    assert len(layouts) > 1


def test_bad_input_raises_or_clips():
    env = make()
    env.reset(seed=0, options={"state": [15.0, 15.0, 32, 30]})
    with pytest.raises(ValueError, match="wall.*nan"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="wall.*shape"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="wall.*4 values"):
        env.set_state(np.zeros(2))
    with pytest.raises(ValueError, match="wall"):
        env.reset(options={"goal": 1})
    env.step(np.array([5.0, -7.0]))  # clipped to (1, -1)
    np.testing.assert_allclose(env.get_state()[:2], [17.0, 13.0])

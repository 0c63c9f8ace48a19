"""Push-T env: registration, gymnasium checks, determinism, contact physics, state convention, success,
coverage, colours, the scripted data policy and bad input."""

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ddpwm.envs  # noqa: F401  (registers the ids)
from ddpwm.envs import pusht as pt
from env_helpers import policy_rollout

IMG = 96


def make(image_size: int = IMG) -> pt.PushTEnv:
    return gym.make("ddpwm/PushT-v0", image_size=image_size).unwrapped


def pymunk_vertices(env: pt.PushTEnv) -> np.ndarray:
    """World vertices of the block's pymunk shapes (what the physics collides), bar then stem."""
    body = env._block
    parts = [np.array([tuple(body.local_to_world(v)) for v in sh.get_vertices()]) for sh in body.shapes]
    return np.concatenate([p[np.lexsort(p.T[::-1])] for p in parts])  # vertex order does not matter


def test_registered_and_passes_check_env():
    env = make()
    assert isinstance(env, pt.PushTEnv)
    check_env(env, skip_render_check=False)
    obs, info = env.reset(seed=0)
    assert obs["visual"].shape == (IMG, IMG, 3) and obs["visual"].dtype == np.uint8
    assert obs["proprio"].shape == (4,) and obs["proprio"].dtype == np.float32
    np.testing.assert_allclose(obs["proprio"], info["state"][[0, 1, 5, 6]], rtol=1e-6)
    assert 0.0 <= info["coverage"] <= 1.0


def test_same_seed_and_actions_give_same_states_and_frames():
    runs = []
    for _ in range(2):
        env = make()
        runs.append(policy_rollout(env, seed=3, policy_seed=4, steps=60))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])


def test_block_moves_only_when_the_agent_touches_it():
    env = make()
    env.reset(seed=0, options={"state": [60.0, 60.0, 300.0, 300.0, 0.0, 0.0, 0.0]})
    rng = np.random.default_rng(0)
    for _ in range(40):  # wander in the top-left corner, far from the block
        _, _, _, _, info = env.step(rng.uniform(-0.2, 0.2, size=2) + (60.0 - env.get_state()[:2]) / 100.0)
        assert info["state"][0] < 150.0 and info["state"][1] < 150.0
        np.testing.assert_array_equal(info["state"][2:5], [300.0, 300.0, 0.0])
    # agent left of the stem (x in [285, 315], y in [330, 420] in the world), pushing right
    env.set_state([240.0, 370.0, 300.0, 300.0, 0.0, 0.0, 0.0])
    for _ in range(8):
        _, _, _, _, info = env.step(np.array([0.3, 0.0]))
    moved = info["state"][2] - 300.0
    assert moved > 20.0, moved
    assert abs(info["state"][4] - 0.0) > 0.01  # pushed below the centre of gravity: it also turns
    # quasi-static: once the agent backs off, the block stays where it is
    for _ in range(3):
        env.step(np.array([-0.5, 0.0]))
    rest = env.get_state()[2:5]
    for _ in range(5):
        _, _, _, _, info = env.step(np.array([-0.1, 0.0]))
        np.testing.assert_array_equal(info["state"][2:5], rest)


def test_block_keeps_its_shape_and_the_state_fixes_the_scene():
    env = make()
    obs, _ = env.reset(seed=5)
    policy = env.data_policy(np.random.default_rng(5))
    area0 = None
    for t in range(150):
        obs, _, _, _, info = env.step(policy(obs))
        s = info["state"]
        # the collision shapes are the T of the state's pose: the block is rigid and the state describes it
        ours = [p[np.lexsort(p.T[::-1])] for p in pt.t_parts(s[2:5])]
        np.testing.assert_allclose(pymunk_vertices(env), np.concatenate(ours), atol=1e-6)
        if t % 30 == 0:
            area = cv2_area(env)
            area0 = area if area0 is None else area0
            assert area == pytest.approx(area0, rel=0.08)  # anti-aliased edges vary with the angle at 96 px
            # set_state(get_state()) reproduces the same picture
            env2 = make()
            env2.reset(seed=0, options={"state": s})
            np.testing.assert_array_equal(env2.render(), obs["visual"])


def cv2_area(env: pt.PushTEnv) -> int:
    """Pixels of the block's fill colour (grey) in the current render."""
    img = env.render().astype(int)
    return int(np.sum(np.abs(img - np.array(pt.BLOCK_RGB)).sum(axis=-1) <= 6))


def test_set_state_follows_the_reference_convention():
    env = make()
    s = np.array([100.0, 120.0, 250.0, 260.0, 1.2, 3.0, -4.0])
    env.set_state(s)
    np.testing.assert_allclose(env.get_state(), s)
    # the block's position is its body origin; its centre of gravity sits at (0, 45) in the body frame
    cog = np.array(env._block.local_to_world(env._block.center_of_gravity))
    expected = np.array([250.0, 260.0]) + np.array([-45.0 * math.sin(1.2), 45.0 * math.cos(1.2)])
    np.testing.assert_allclose(cog, expected, atol=1e-9)
    # changing only the angle keeps the position (the angle is set before the position)
    env.set_state([100.0, 120.0, 250.0, 260.0, 2.5, 0.0, 0.0])
    np.testing.assert_allclose(env.get_state()[2:5], [250.0, 260.0, 2.5])
    assert env._block.center_of_gravity == (0.0, 45.0)
    # twice the bar's moment about the body origin: (120^2 + 30^2) / 12 + 15^2 = 1500 for mass 1
    assert env._block.moment == pytest.approx(3000.0)


def test_success_criterion_and_coverage_on_hand_made_states():
    env = make()
    goal = np.array([200.0, 200.0, 256.0, 256.0, 0.05, 0.0, 0.0])
    near = goal + [10.0, 0.0, 10.0, 0.0, 0.3, 5.0, 5.0]  # L2 14.1, angle 0.3 < pi/9
    res = env.eval_state(goal, near)
    assert res["success"] and res["pos_dist"] == pytest.approx(math.sqrt(200.0))
    assert not env.eval_state(goal, goal + [0, 0, 0, 0, 0.36, 0, 0])["success"]  # angle 0.36 > pi/9
    assert not env.eval_state(goal, goal + [15.0, 0, 15.0, 0, 0, 0, 0])["success"]  # L2 21.2
    parts = env.eval_state(goal, goal + [3.0, 4.0, 0, 12.0, 0, 0, 0])
    assert parts["agent_dist"] == pytest.approx(5.0) and parts["block_dist"] == pytest.approx(12.0)
    assert parts["pos_dist"] == pytest.approx(13.0)
    wrapped = goal.copy()
    wrapped[4] = 2 * math.pi - 0.05  # 0.1 away across 0
    res = env.eval_state(goal, wrapped)
    assert res["success"] and res["angle_dist"] == pytest.approx(0.1)
    assert env.eval_state(goal, goal)["coverage"] == pytest.approx(1.0)
    assert env.eval_state(goal, goal + [0, 0, 0, 200.0, 0, 0, 0])["coverage"] == 0.0
    # shifted by half the bar height along the stem: the bar covers half the goal bar and the stem's top 15,
    # the stem 75 of the goal stem's 90
    half = env.eval_state(goal, goal + [0, 0, 15.0 * -math.sin(0.05), 15.0 * math.cos(0.05), 0, 0, 0])
    assert half["coverage"] == pytest.approx((120 * 15 + 30 * 15 + 30 * 75) / pt.T_AREA, abs=1e-4)
    # the reward is the coverage of the fixed goal T
    _, info = env.reset(seed=0, options={"state": [50.0, 50.0, *pt.GOAL_POSE, 0.0, 0.0]})
    _, reward, _, _, info = env.step(np.zeros(2))
    assert info["coverage"] == pytest.approx(1.0) and reward == 1.0


def test_render_colours_at_known_pixels():
    env = make(image_size=224)
    obs, _ = env.reset(seed=0, options={"state": [100.0, 100.0, 300.0, 380.0, 0.0, 0.0, 0.0]})
    img = obs["visual"]

    def px(x, y):
        return img[int(round(y * 224 / 512 - 0.5)), int(round(x * 224 / 512 - 0.5))]

    np.testing.assert_array_equal(px(100, 100), pt.AGENT_CORE_RGB)  # the agent's centre
    np.testing.assert_array_equal(px(300, 395), pt.BLOCK_RGB)  # middle of the bar (y in [380, 410])
    np.testing.assert_array_equal(px(300, 470), pt.BLOCK_RGB)  # the stem (y in [410, 500])
    np.testing.assert_array_equal(px(256 - 75 * math.sin(math.pi / 4), 256 + 75 * math.cos(math.pi / 4)),
                                  pt.GOAL_RGB)  # middle of the goal T's stem
    np.testing.assert_array_equal(px(420, 150), [255, 255, 255])  # floor
    assert np.abs(px(5, 256).astype(int) - pt.WALL_RGB).max() <= 40  # left wall line
    env.set_state([300.0, 400.0, 300.0, 380.0, 0.0, 0.0, 0.0])  # agent overlapping the bar: drawn on top
    img = env.render()
    np.testing.assert_array_equal(px(300, 400), pt.AGENT_CORE_RGB)


def test_data_policy_moves_the_block_without_jamming_it_into_walls():
    env = make()
    moved = []
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        start = info["state"]
        policy = env.data_policy(np.random.default_rng(seed))
        for _ in range(150):
            obs, _, _, _, info = env.step(policy(obs))
            verts = np.concatenate(pt.t_parts(info["state"][2:5]))
            assert verts.min() > pt.WALL_LO + pt.WALL_RADIUS - 1.0
            assert verts.max() < pt.WALL_HI - pt.WALL_RADIUS + 1.0
        s = info["state"]
        moved.append((np.linalg.norm(s[2:4] - start[2:4]), pt.angle_difference(s[4], start[4])))
    assert all(d > 30.0 or a > 0.3 for d, a in moved), moved


def test_bad_input_raises_or_clips():
    env = make()
    env.reset(seed=0, options={"state": [200.0, 200.0, 300.0, 380.0, 0.0, 0.0, 0.0]})
    with pytest.raises(ValueError, match="pusht.*nan"):
        env.step(np.array([0.0, np.nan]))
    with pytest.raises(ValueError, match="pusht.*shape"):
        env.step(np.zeros(4))
    with pytest.raises(ValueError, match="pusht.*7 values"):
        env.set_state(np.zeros(5))
    with pytest.raises(ValueError, match="pusht.*7 values"):
        env.eval_state(np.zeros(7), np.zeros(4))
    env.step(np.array([10.0, -3.0]))  # clipped to (1, -1)
    clipped = env.get_state()
    env.set_state([200.0, 200.0, 300.0, 380.0, 0.0, 0.0, 0.0])
    env.step(np.array([1.0, -1.0]))
    np.testing.assert_array_equal(env.get_state(), clipped)
    env.set_state([500.0, 20.0, 300.0, 380.0, 0.0, 0.0, 0.0])
    for _ in range(20):  # targets beyond the world are clipped to it
        _, _, _, _, info = env.step(np.array([1.0, -1.0]))
    assert info["state"][0] <= pt.WORLD + 1.0 and info["state"][1] >= -1.0


def test_a_reused_env_behaves_like_a_fresh_one():
    """Resetting into a state must not carry pymunk's cached contacts over from the previous episode."""
    used = make()
    obs, _ = used.reset(seed=8)
    policy = used.data_policy(np.random.default_rng(8))
    for _ in range(200):  # an episode with plenty of agent-block contacts
        obs, *_ = used.step(policy(obs))
    runs = []
    for env in (used, make()):
        obs, info = env.reset(seed=9)
        policy = env.data_policy(np.random.default_rng(9))
        states = [info["state"]]
        for _ in range(30):
            obs, _, _, _, info = env.step(policy(obs))
            states.append(info["state"])
        runs.append(np.stack(states))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_set_state_refuses_positions_outside_the_arena_and_non_finite_values():
    env = make()
    good = [200.0, 200.0, 300.0, 380.0, 0.5, 1.0, -1.0]
    env.set_state(good)
    for bad, match in [
        ([1e9, 200.0, 300.0, 380.0, 0.0, 0.0, 0.0], r"pusht: agent position \(1e\+09, 200\) is outside the arena \[0, 512\]\^2"),
        ([200.0, -0.5, 300.0, 380.0, 0.0, 0.0, 0.0], r"pusht: agent position \(200, -0.5\) is outside the arena"),
        ([200.0, 200.0, 300.0, 1e9, 0.0, 0.0, 0.0], r"pusht: block position \(300, 1e\+09\) is outside the arena \[0, 512\]\^2"),
        ([200.0, 200.0, -600.0, 300.0, 0.0, 0.0, 0.0], r"pusht: block position \(-600, 300\) is outside"),
        ([200.0, 200.0, 300.0, 380.0, np.nan, 0.0, 0.0], r"pusht: state must be finite"),
        ([200.0, 200.0, 300.0, 380.0, 0.0, np.inf, 0.0], r"pusht: state must be finite"),
        (np.zeros(6), r"pusht: state must have 7 values, got 6"),
        (np.zeros(14), r"pusht: state must have 7 values, got 14"),
    ]:
        with pytest.raises(ValueError, match=match):
            env.set_state(bad)
        with pytest.raises(ValueError, match=match):
            env.reset(seed=0, options={"state": bad})
        # a refused state leaves the scene as it was
        np.testing.assert_allclose(env.get_state(), good)
    # the arena's edges are inside it
    env.set_state([0.0, float(pt.WORLD), float(pt.WORLD), 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(env.get_state()[:4], [0.0, pt.WORLD, pt.WORLD, 0.0])

"""The MPC loop with the true simulator as the world model (an oracle): it must solve instances, be seeded,
execute de-normalised clipped actions, respect the step budget and write videos."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from oracle_model import OracleWorldModel

from ddpwm.planning.cem import CEMPlanner
from ddpwm.planning.config import EvalConfig
from ddpwm.planning.evaluator import MPCEvaluator
from ddpwm.planning.instances import episode_seed, make_env, sample_instance
from ddpwm.planning.normalize import Normalizer

WALL_STATS = {"action_mean": [0.0, 0.0], "action_std": [0.577, 0.577], "proprio_mean": [32.0, 32.0],
              "proprio_std": [15.0, 15.0]}
WALL_LAYOUT = (32, 30)  # the fixed-wall task: proprio + this layout is the full state


def wall_oracle():
    return OracleWorldModel("wall", WALL_STATS, frameskip=5, state_of=lambda p: np.array([p[0], p[1], *WALL_LAYOUT]),
                            env_kwargs={"image_size": 16})


def eval_config(**kw) -> EvalConfig:
    """conf/eval/default.yaml with one rollout call per decision and no progress bars, plus ``kw``."""
    return EvalConfig.default(**{"max_rollout_batch": None, "progress": False, **kw})


def wall_evaluator(planner=None, **kw):
    planner = planner or CEMPlanner(horizon=5, num_samples=100, num_elites=10, iterations=5)
    settings = dict(episodes=4, seed=1, step_budget=75, alpha=0.0, cost_mask={"enabled": False}, batch_episodes=4,
                    record_videos=0)
    settings.update(kw)
    return MPCEvaluator("wall", planner, WALL_STATS, 5, eval_config(**settings), env_kwargs={"image_size": 16})


def test_oracle_state_matches_env():
    env = make_env("wall", {"image_size": 16})
    obs, info = env.reset(seed=3)
    assert np.allclose(np.array([*obs["proprio"], *WALL_LAYOUT]), info["state"], atol=1e-5)


def test_mpc_with_true_simulator_solves_wall_and_is_seeded(tmp_path):
    out = wall_evaluator(record_videos=1).run(wall_oracle(), out_dir=tmp_path)
    eps = out["episodes"]
    assert [e["index"] for e in eps] == [0, 1, 2, 3]
    assert [e["seed"] for e in eps] == [episode_seed(1, n) for n in range(4)]
    # the greedy last-frame cost (DINO-WM's) can stall against the wall when the door is far from the straight
    # line; with the true simulator most instances are still solved, and a solved one is really at its goal
    assert out["metrics"]["success_rate"] >= 0.5
    for e in eps:
        if e["success"]:  # episodes stop at success: the final state is the one that reached the goal
            assert e["final"]["pos_dist"] < 4.5
        assert e["env_steps"] <= 75 and len(e["actions"]) == e["env_steps"]
        assert np.abs(np.array(e["actions"])).max() <= 1.0  # clipped to the env's bounds
        if not e["success"]:
            assert e["env_steps"] == 75  # a failure uses the whole budget
    assert out["metrics"]["decision_time_s"] > 0 and len(out["decision_times"]) >= 2
    # several episodes planned at once: the first decision plans all four in one batch
    assert out["decision_times"][0]["episodes"] == 4
    assert len(out["videos"]) == 1 and (tmp_path / "videos").is_dir()
    import cv2

    cap = cv2.VideoCapture(out["videos"][0])
    ok, frame = cap.read()
    assert ok and frame.shape == (256, 512, 3)  # real | goal side by side, each 16 px upscaled x 16
    # same seed -> same executed actions, also for episodes planned in another batch (each has its own
    # generator); the first decision (25 env steps) suffices to compare
    again = wall_evaluator(episodes=2, step_budget=25).run(wall_oracle())
    assert [e["actions"] for e in again["episodes"]] == [e["actions"][:25] for e in eps[:2]]
    # another seed -> other instances and actions (episode 0 has seed * 0 + 1 = 1 for every seed: DINO-WM's rule)
    other = wall_evaluator(episodes=2, step_budget=25, seed=2).run(wall_oracle())
    assert other["episodes"][1]["actions"] != eps[1]["actions"][:25]


def test_zero_plan_does_not_solve_wall():
    """Without planning (one iteration of a zero-width search around mu = 0) the same instances fail: the
    successes above come from the planner."""
    ev = wall_evaluator(planner=CEMPlanner(horizon=5, num_samples=1, num_elites=1, iterations=1, init_std=1e-6))
    assert ev.run(wall_oracle())["metrics"]["success_rate"] == 0.0


def test_instances_and_normaliser():
    env = make_env("wall", {"image_size": 16})
    a, b = sample_instance(env, 3, 99), sample_instance(env, 3, 99)
    assert np.array_equal(a.start_state, b.start_state) and np.array_equal(a.goal_visual, b.goal_visual)
    assert a.seed == 99 * 3 + 1 and a.goal_visual.shape == (16, 16, 3)
    norm = Normalizer.from_stats({"action_mean": [1.0, 2.0], "action_std": [2.0, 4.0], "proprio_mean": [0, 0],
                                  "proprio_std": [1, 1]})
    z = torch.tensor([[0.0, 0.0, 1.0, 1.0]])  # one model step of frameskip 2
    assert np.allclose(norm.env_actions(z, 2), [[[1.0, 2.0], [3.0, 6.0]]])
    assert np.allclose(norm.model_action(norm.env_actions(z, 2)[0]), z[0].numpy())
    with pytest.raises(ValueError, match="action_std"):
        Normalizer.from_stats({"action_mean": [0.0]})


def test_mpc_bad_input():
    oracle = wall_oracle()
    oracle.action_dim = 4
    with pytest.raises(ValueError, match="action_dim 4 != frameskip 5"):
        wall_evaluator(episodes=1).run(oracle)
    with pytest.raises(ValueError, match="n_exec"):
        wall_evaluator(n_exec=6)
    # 0 is refused, not read as "the default"
    for setting, value in [("episodes", 0), ("step_budget", 0), ("step_budget", -2), ("context_frames", 0),
                           ("batch_episodes", 0), ("max_rollout_batch", 0), ("record_videos", -1)]:
        with pytest.raises(ValueError, match=rf"^{setting}={value} is invalid: {setting} must be an integer >="):
            wall_evaluator(**{setting: value})
    with pytest.raises(ValueError, match=r"^episodes=0 is invalid"):
        wall_evaluator(episodes=1).run(oracle, episodes=0)


POINTMAZE_STATS = {"action_mean": [0.0, 0.0], "action_std": [0.577, 0.577], "proprio_mean": [1.5, 1.5, 0.0, 0.0],
                   "proprio_std": [1.0, 1.0, 3.0, 3.0]}


def pointmaze_evaluator(planner):
    settings = eval_config(episodes=3, seed=99, step_budget=50, alpha=0.0, cost_mask={"enabled": False},
                           batch_episodes=3, record_videos=0)
    return MPCEvaluator("pointmaze", planner, POINTMAZE_STATS, 5, settings, env_kwargs={"image_size": 16})


def test_mpc_with_true_simulator_solves_pointmaze():
    """The force-driven ball (momentum, walls): PointMaze's proprio is its full state, the cost is the position MSE."""
    env = make_env("pointmaze", {"image_size": 16})
    obs, info = env.reset(seed=0)
    assert np.allclose(obs["proprio"], info["state"], atol=1e-4)
    oracle = OracleWorldModel("pointmaze", POINTMAZE_STATS, frameskip=5, state_of=lambda p: p,
                              env_kwargs={"image_size": 16}, token_dims=(0, 1))
    out = pointmaze_evaluator(CEMPlanner(horizon=5, num_samples=60, num_elites=6, iterations=3)).run(oracle)
    assert out["metrics"]["success_rate"] == 1.0
    assert all(e["final"]["pos_dist"] < 0.5 for e in out["episodes"])
    # without planning (zero actions) the ball only drifts on its start velocity: it misses most of the same goals
    zero = pointmaze_evaluator(CEMPlanner(horizon=5, num_samples=1, num_elites=1, iterations=1, init_std=1e-6))
    assert zero.run(oracle)["metrics"]["success_rate"] <= 1 / 3


def test_mpc_context_frames_feed_observed_frames_and_executed_actions():
    oracle = OracleWorldModel("wall", WALL_STATS, frameskip=5, state_of=lambda p: np.array([p[0], p[1], *WALL_LAYOUT]),
                              env_kwargs={"image_size": 16}, num_hist=2)
    ev = wall_evaluator(episodes=1, context_frames=2, step_budget=50,
                        planner=CEMPlanner(horizon=5, num_samples=4, num_elites=2, iterations=1))
    ev.run(oracle)
    assert oracle.hist_shapes and oracle.hist_shapes[0] == (4, 1, 10)  # 1 episode x 4 samples, h - 1 = 1 action
    with pytest.raises(ValueError, match="num_hist"):
        wall_evaluator(episodes=1, context_frames=3).run(oracle)
    with pytest.raises(ValueError, match=r"history=2: the plan-time frame count is now called context_frames"):
        wall_evaluator(history=2)  # the old name


def test_pusht_goal_from_replayed_dataset_segment(tmp_path):
    """DINO-WM's Push-T goals: a dataset segment's first state, and the state its 25 actions reach in the env."""
    from ddpwm.data import TrajectoryDataset
    from ddpwm.data.collect import collect

    collect(env="pusht", episodes=2, output_dir=tmp_path, episode_length=40, env_kwargs={"image_size": 32},
            workers=0, seed=0, progress=False)
    ds = TrajectoryDataset(tmp_path)
    env = make_env("pusht", {"image_size": 32})
    inst = sample_instance(env, 0, 99, dataset=ds, goal_steps=25)
    starts = [ds.episode(i).states for i in range(len(ds))]
    hit = [(i, t) for i, st in enumerate(starts) for t in range(len(st)) if np.allclose(st[t], inst.start_state)]
    assert hit, "the start state is a dataset state"
    i, t = hit[0]
    env.reset(options={"state": ds.episode(i).states[t]})
    for a in ds.episode(i).actions[t : t + 25]:
        env.step(np.asarray(a, dtype=np.float64))
    assert np.allclose(env.get_state(), inst.goal_state)
    assert inst.goal_visual.shape == (32, 32, 3)
    with pytest.raises(ValueError, match="no episode with >= 61 frames"):
        sample_instance(env, 0, 99, dataset=ds, goal_steps=60)


def test_mpc_replans_after_n_exec_steps_with_a_warm_start():
    seen = []

    class Recorder(CEMPlanner):
        def plan(self, rollout_cost, batch, action_dim, init_mean=None, **kw):
            seen.append(None if init_mean is None else init_mean.clone())
            return super().plan(rollout_cost, batch, action_dim, init_mean=init_mean, **kw)

    ev = wall_evaluator(episodes=1, n_exec=2, step_budget=20,
                        planner=Recorder(horizon=5, num_samples=4, num_elites=2, iterations=1))
    out = ev.run(wall_oracle())
    assert out["episodes"][0]["env_steps"] == 20 and out["episodes"][0]["decisions"] == 2  # 2 x 2 model steps x 5
    assert seen[0] is None and seen[1].shape == (1, 5, 10) and torch.equal(seen[1][0, 3:], torch.zeros(2, 10))


def test_seed_zero_is_refused_since_every_episode_would_be_the_same():
    assert episode_seed(99, 0) == 1 and episode_seed(99, 2) == 199
    with pytest.raises(ValueError, match="seed 0"):
        episode_seed(0, 3)


class _Segments:
    """A held-out dataset stand-in: Wall episodes whose actions are given (the dot at x=20, y=30 at each start)."""

    def __init__(self, actions_per_episode):
        self.eps = []
        for acts in actions_per_episode:
            acts = np.asarray(acts, dtype=np.float64)
            T = len(acts) + 1
            self.eps.append(SimpleNamespace(images=[None] * T, actions=acts,
                                            states=np.tile([20.0, 30.0, 32.0, 30.0], (T, 1))))
        self.episode_lengths = [len(e.images) for e in self.eps]

    def episode(self, i):
        return self.eps[i]


def test_instances_already_solved_at_the_start_are_drawn_again():
    """A segment with no motion has its goal met at the start: doing nothing would solve it. It is redrawn (from
    the same generator), so every instance is a planning problem; DINO-WM's protocol keeps it (redraw_solved=False)."""
    env = make_env("wall", {"image_size": 16})
    still, moving = np.zeros((30, 2)), np.tile([0.0, 0.5], (30, 1))  # the moving one ends 25 px away
    ds = _Segments([still, moving])
    kept = [sample_instance(env, i, 99, ds, 25, redraw_solved=False) for i in range(12)]
    redrawn = [sample_instance(env, i, 99, ds, 25) for i in range(12)]
    solved = [env.eval_state(k.goal_state, k.start_state)["success"] for k in kept]
    assert any(solved) and not all(solved)
    for k, r, s in zip(kept, redrawn, solved):
        assert not env.eval_state(r.goal_state, r.start_state)["success"]
        if not s:  # an unsolved first draw is the same instance either way
            assert np.array_equal(k.start_state, r.start_state) and np.array_equal(k.goal_state, r.goal_state)
    with pytest.raises(ValueError, match=r"100 draws of a start and goal all met the goal"):
        sample_instance(env, 0, 99, _Segments([still]), 25)
    kept_still = sample_instance(env, 0, 99, _Segments([still]), 25, redraw_solved=False)
    assert env.eval_state(kept_still.goal_state, kept_still.start_state)["success"]

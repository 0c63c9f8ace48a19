"""Planning with the true dynamics (ddpwm.analysis.oracle_plan): the ceiling of any world model on an encoder."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ddpwm.analysis import oracle_plan as op
from ddpwm.data.collect import collect
from ddpwm.models.encoders.ssl import SSLEncoderConfig, SSLViT, save_encoder_checkpoint
from ddpwm.planning.instances import make_env


def _dataset(tmp_path_factory, env: str, episodes: int):
    """``episodes`` data-policy episodes of 30 steps at 16 px (seed 0)."""
    out = tmp_path_factory.mktemp(f"{env}16")
    collect(env=env, episodes=episodes, output_dir=out, episode_length=30, env_kwargs={"image_size": 16}, workers=0,
            seed=0, progress=False)
    return out


@pytest.fixture(scope="module")
def wall_data(tmp_path_factory):
    return _dataset(tmp_path_factory, "wall", 4)


def test_state_from_proprio_rebuilds_wall_and_pointmaze_states():
    env = make_env("wall", {"image_size": 16})
    obs, info = env.reset(seed=5)
    np.testing.assert_allclose(op.state_from_proprio("wall", env)(obs["proprio"]), info["state"], atol=1e-5)
    maze = make_env("pointmaze", {"image_size": 16})
    obs, info = maze.reset(seed=5)
    np.testing.assert_allclose(op.state_from_proprio("pointmaze", maze)(obs["proprio"]), info["state"], atol=1e-5)
    with pytest.raises(ValueError, match="random_wall"):
        op.state_from_proprio("wall", make_env("wall", {"image_size": 16, "random_wall": True}))
    with pytest.raises(ValueError, match="pusht"):
        op.state_from_proprio("pusht", make_env("pusht", {"image_size": 16}))


def test_pusht_state_features_weigh_the_angle_like_the_success_thresholds():
    from ddpwm.envs.pusht import SUCCESS_ANGLE, SUCCESS_POS

    a = np.array([100.0, 200.0, 250.0, 260.0, 0.01, 3.0, -1.0])
    b = a.copy()
    b[4] = 2 * np.pi - 0.01  # 0.02 rad apart across the wrap
    fa, fb = op.state_features("pusht", a), op.state_features("pusht", b)
    assert fa.shape == (6,)
    np.testing.assert_allclose(fa[:4], a[:4])
    assert np.linalg.norm(fa - fb) == pytest.approx(0.02 * SUCCESS_POS / SUCCESS_ANGLE, rel=1e-3)
    c = a.copy()
    c[4] += SUCCESS_ANGLE  # an angle error at the threshold costs about as much as a position error at its threshold
    assert np.linalg.norm(op.state_features("pusht", c) - fa) == pytest.approx(SUCCESS_POS, rel=0.02)
    with pytest.raises(ValueError, match="rope"):
        op.state_features("rope", a)


@pytest.fixture(scope="module")
def pusht_data(tmp_path_factory):
    return _dataset(tmp_path_factory, "pusht", 3)


def test_mpc_hands_the_true_states_to_the_simulator_model_on_pusht(pusht_data):
    # Push-T's proprio (agent position, velocity) does not fix the T's pose: the evaluator passes the env infos
    # (with the states) to the model's observe hook before each encode
    from ddpwm.data import TrajectoryDataset
    from ddpwm.planning.cem import CEMPlanner
    from ddpwm.planning.config import EvalConfig
    from ddpwm.planning.evaluator import MPCEvaluator
    from ddpwm.planning.instances import sample_instance

    stats = op.dataset_stats(pusht_data)
    seen = []

    class Spy(op.SimulatorWorldModel):
        def encode(self, visual, proprio, state=None):
            z = super().encode(visual, proprio, state)
            seen.append(z["state"].clone())  # the states the model encoded the frames with
            return z

    model = Spy("pusht", {"image_size": 16}, stats, frameskip=5, encoder=None, cost="state")
    with pytest.raises(ValueError, match="pass state="):  # by hand, without states: a clear error
        model.encode(torch.zeros(1, 1, 3, 16, 16, dtype=torch.uint8), torch.zeros(1, 1, 4))
    seen.clear()
    ds = TrajectoryDataset(pusht_data)
    planner = CEMPlanner(horizon=2, num_samples=6, num_elites=2, iterations=1, seed=0)
    settings = EvalConfig.default(episodes=1, seed=3, step_budget=10, n_exec=1, alpha=1.0, max_rollout_batch=None,
                                  record_videos=0, progress=False)
    ev = MPCEvaluator("pusht", planner, stats, 5, settings, env_kwargs={"image_size": 16}, dataset=ds, goal_steps=10)
    res = ev.run(model)
    inst = sample_instance(make_env("pusht", {"image_size": 16}), 0, 3, ds, 10)
    assert all(s is not None and s.shape[-1] == 7 for s in seen)
    np.testing.assert_allclose(seen[0][0, 0].numpy(), inst.goal_state)  # the goal, encoded first
    np.testing.assert_allclose(seen[1][0, 0].numpy(), inst.start_state)  # the first decision sees the start
    assert len(seen) == 1 + 2  # budget 10 env steps, 5 per decision
    assert not np.allclose(seen[2][0, 0].numpy(), inst.start_state)  # the second sees the state after executing
    assert res["metrics"]["episodes"] == 1


def test_oracle_plan_command_runs_on_pusht(pusht_data, tmp_path):
    out = op.main(["--env", "pusht", "--env-kwargs", '{"image_size": 16}', "--cost", "state", "--data", str(pusht_data),
                   "--goal-data", str(pusht_data), "--goal-horizon", "1", "--episodes", "1", "--samples", "6",
                   "--elites", "2", "--iterations", "1", "--step-budget", "5", "--out", str(tmp_path)])
    assert out["env"] == "pusht" and out["rows"][0]["episodes"] == 1


def test_simulator_rollout_matches_stepping_the_env_and_encodes_rendered_frames(wall_data):
    stats = op.dataset_stats(wall_data)  # no stats.json yet: mean/std over all episodes
    assert len(stats["action_std"]) == 2 and min(stats["action_std"]) > 0
    enc = SSLViT(SSLEncoderConfig(image_size=16, patch_size=8, embed_dim=16, depth=1, num_heads=2)).freeze()
    model = op.SimulatorWorldModel("wall", {"image_size": 16}, stats, frameskip=2, encoder=enc)
    env = make_env("wall", {"image_size": 16})
    obs, info = env.reset(seed=3)
    vis = torch.as_tensor(obs["visual"]).permute(2, 0, 1)[None, None]  # (1, 1, 3, 16, 16)
    pro = torch.as_tensor(model.norm.proprio(obs["proprio"][None, None]))
    z0 = model.encode(vis, pro)
    assert z0["visual"].shape == (1, 1, 4, 16)
    torch.testing.assert_close(z0["visual"][0, 0], enc(vis[0]).float()[0])  # tokens of the observed frame
    actions = torch.randn(3, 2, 4, generator=torch.Generator().manual_seed(0))  # (M, H, frameskip * 2)
    z = model.rollout({k: v.repeat(3, *[1] * (v.ndim - 1)) for k, v in z0.items()}, actions)
    assert z["visual"].shape == (3, 2, 4, 16) and z["proprio"].shape == (3, 2, 2)
    env_actions = np.clip(model.norm.env_actions(actions, 2), -1, 1)  # (M, H, 2, 2)
    for m in range(3):  # the same actions stepped by hand reach the same states and frames
        env.reset(seed=3)
        for t in range(2):
            for a in env_actions[m, t]:
                obs, *_ = env.step(a)
            np.testing.assert_allclose(z["state"][m, t, :2].numpy(), obs["proprio"], atol=1e-5)
        frame = torch.as_tensor(obs["visual"]).permute(2, 0, 1)[None]
        torch.testing.assert_close(z["visual"][m, -1], enc(frame).float()[0])


def test_oracle_plan_command_solves_near_goals_with_the_state_cost(wall_data, tmp_path):
    # goals 2 model steps along the data's own trajectories: the true dynamics with the state cost reach them
    out = op.main(["--env", "wall", "--env-kwargs", '{"image_size": 16}', "--cost", "state", "--data", str(wall_data),
                   "--goal-data", str(wall_data), "--goal-horizon", "2", "--episodes", "3", "--samples", "60",
                   "--iterations", "4", "--step-budget", "20", "--out", str(tmp_path)])
    row = out["rows"][0]
    assert row["success_rate"] >= 2 / 3 and row["episodes"] == 3
    assert json.loads((tmp_path / "summary.json").read_text())["rows"][0]["name"] == "state-budget20"
    assert (tmp_path / "state-budget20" / "results.json").is_file()


def test_an_oracle_run_continues_with_more_episodes_at_its_batch_size(wall_data, tmp_path):
    """``--batch-episodes`` is part of the resume key: a run of 2 episodes continued to 3 with the same batch size
    plans only the third, and its first two episodes are the first run's."""
    args = ["--env", "wall", "--env-kwargs", '{"image_size": 16}', "--cost", "state", "--data", str(wall_data),
            "--goal-data", str(wall_data), "--goal-horizon", "2", "--samples", "20", "--iterations", "2",
            "--step-budget", "10", "--batch-episodes", "2", "--out", str(tmp_path)]
    op.main([*args, "--episodes", "2"])
    first = json.loads((tmp_path / "state-budget10" / "results.json").read_text())
    assert first["settings"]["batch_episodes"] == 2
    op.main([*args, "--episodes", "3"])
    more = json.loads((tmp_path / "state-budget10" / "results.json").read_text())
    assert [e["index"] for e in more["episodes"]] == [0, 1, 2]
    assert more["episodes"][:2] == first["episodes"]
    assert len(more["decision_times"]) > len(first["decision_times"])


def test_nothing_and_the_oracle_write_planning_records(wall_data, tmp_path):
    # the floor (no action: each instance scored at its start) and the ceiling (true dynamics, the encoder's
    # cost) go to the planning results with the writer plan.py uses; the state cost as the oracle's variant
    # "state-cost"
    enc = tmp_path / "encoder.pt"
    save_encoder_checkpoint(SSLViT(SSLEncoderConfig(image_size=16, patch_size=8, embed_dim=16, depth=1, num_heads=2)),
                            enc)
    record = tmp_path / "results" / "planning.json"
    out = op.main(["--env", "wall", "--env-kwargs", '{"image_size": 16}', "--cost", "nothing", "encoder", "state",
                   "--encoder", json.dumps({"kind": "ssl", "ckpt": str(enc), "image_size": 16, "patch_size": 8}),
                   "--data", str(wall_data), "--episodes", "2", "--samples", "6", "--elites", "2",
                   "--iterations", "1", "--step-budget", "5", "--out", str(tmp_path / "out"),
                   "--record", str(record), "--record-seed", "4", "--record-setting", "tiny",
                   "--record-variant", "tiny-encoder"])
    assert [r["name"] for r in out["rows"]] == ["nothing", "encoder-budget5", "state-budget5"]
    rows = {r["model"] if r["variant"] != "state-cost" else "state": r for r in json.loads(record.read_text())}
    assert sorted(rows) == ["nothing", "oracle", "state"] and {r["setting"] for r in rows.values()} == {"tiny"}
    assert rows["state"]["model"] == "oracle" and rows["state"]["seed"] is None  # the planner's own ceiling
    assert all(r["episodes"] == 2 and r["k"] is None and r["decision_s"] is None for r in rows.values())
    assert rows["oracle"]["seed"] == 4 and rows["nothing"]["seed"] is None  # the encoder's seed; nothing has none
    assert rows["oracle"]["variant"] == "tiny-encoder" and rows["nothing"]["variant"] is None
    # doing nothing ends where each episode starts: the mean start-to-goal distance of the evaluation's instances
    from ddpwm.planning.config import EvalConfig
    from ddpwm.planning.instances import sample_instance

    env = make_env("wall", {"image_size": 16})
    seed = EvalConfig.default().seed
    starts = [sample_instance(env, i, seed) for i in range(2)]
    dist = [env.eval_state(inst.goal_state, inst.start_state)["state_dist"] for inst in starts]
    assert rows["nothing"]["final_distance"] == pytest.approx(np.mean(dist))
    assert rows["nothing"]["successes"] == sum(env.eval_state(i.goal_state, i.start_state)["success"] for i in starts)
    with pytest.raises(SystemExit):  # one record per task, setting, model and seed: one budget
        op.main(["--env", "wall", "--cost", "nothing", "--step-budget", "5", "10", "--record", str(record),
                 "--record-setting", "tiny"])
    with pytest.raises(SystemExit):  # a record names its protocol
        op.main(["--env", "wall", "--cost", "nothing", "--record", str(record)])


def test_nothing_needs_no_dataset_or_encoder(tmp_path):
    out = op.main(["--env", "wall", "--env-kwargs", '{"image_size": 16}', "--cost", "nothing", "--episodes", "3",
                   "--out", str(tmp_path)])
    assert out["rows"][0]["episodes"] == 3 and out["rows"][0]["step_budget"] == 0
    with pytest.raises(SystemExit):
        op.main(["--env", "wall", "--cost", "state", "--out", str(tmp_path)])  # a model needs the data's scaling


def test_the_oracle_draws_candidates_from_an_action_prior_but_not_from_the_goals(wall_data, tmp_path_factory):
    """--action-prior gives the oracle's CEM the same library plan.py's action_prior= gives a world model's, and the
    goals' own folder is refused as its source (its sequences are the goals' solutions)."""
    prior = _dataset(tmp_path_factory, "wall", 2)
    out = tmp_path_factory.mktemp("prior_oracle")
    args = ["--env", "wall", "--env-kwargs", '{"image_size": 16}', "--cost", "state", "--data", str(wall_data),
            "--goal-data", str(wall_data), "--goal-horizon", "1", "--episodes", "1", "--samples", "8", "--elites", "2",
            "--iterations", "1", "--step-budget", "5", "--prior-fraction", "0.5"]
    summary = op.main([*args, "--action-prior", str(prior), "--out", str(out)])
    assert summary["planner"]["prior_fraction"] == 0.5 and summary["rows"][0]["episodes"] == 1
    saved = json.loads((out / "state-budget5" / "progress.json").read_text())
    assert saved["key"]["settings"]["action_prior"]["sequences"] > 0  # the prior is part of the resume key
    with pytest.raises(ValueError, match="is the goal dataset"):
        op.main([*args, "--action-prior", str(wall_data), "--out", str(out / "b")])
    with pytest.raises(ValueError, match="give their folder"):
        op.main([*args, "--out", str(out / "c")])

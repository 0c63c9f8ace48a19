"""Planning with the true dynamics (ddpwm.analysis.oracle_plan): the ceiling of any world model on an encoder."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ddpwm.analysis import oracle_plan as op
from ddpwm.data.collect import collect
from ddpwm.models.ssl_encoder import SSLEncoderConfig, SSLViT, save_encoder_checkpoint
from ddpwm.planning.mpc import make_env


@pytest.fixture(scope="module")
def wall_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("wall16")
    collect(env="wall", episodes=4, output_dir=out, episode_length=30, env_kwargs={"img_size": 16}, workers=0,
            seed=0, progress=False)
    return out


def test_state_from_proprio_rebuilds_wall_and_pointmaze_states():
    env = make_env("wall", {"img_size": 16})
    obs, info = env.reset(seed=5)
    np.testing.assert_allclose(op.state_from_proprio("wall", env)(obs["proprio"]), info["state"], atol=1e-5)
    maze = make_env("pointmaze", {"img_size": 16})
    obs, info = maze.reset(seed=5)
    np.testing.assert_allclose(op.state_from_proprio("pointmaze", maze)(obs["proprio"]), info["state"], atol=1e-5)
    with pytest.raises(ValueError, match="random_wall"):
        op.state_from_proprio("wall", make_env("wall", {"img_size": 16, "random_wall": True}))
    with pytest.raises(ValueError, match="pusht"):
        op.state_from_proprio("pusht", make_env("pusht", {"img_size": 16}))


def test_simulator_rollout_matches_stepping_the_env_and_encodes_rendered_frames(wall_data):
    stats = op.dataset_stats(wall_data)  # no stats.json yet: mean/std over all episodes
    assert len(stats["action_std"]) == 2 and min(stats["action_std"]) > 0
    enc = SSLViT(SSLEncoderConfig(image_size=16, patch_size=8, embed_dim=16, depth=1, num_heads=2)).freeze()
    model = op.SimulatorWorldModel("wall", {"img_size": 16}, stats, frameskip=2, encoder=enc)
    env = make_env("wall", {"img_size": 16})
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
    out = op.main(["--env", "wall", "--env-kwargs", '{"img_size": 16}', "--cost", "state", "--data", str(wall_data),
                   "--goal-data", str(wall_data), "--goal-horizon", "2", "--episodes", "3", "--samples", "60",
                   "--iterations", "4", "--step-budget", "20", "--out", str(tmp_path)])
    row = out["rows"][0]
    assert row["success_rate"] >= 2 / 3 and row["episodes"] == 3
    assert json.loads((tmp_path / "summary.json").read_text())["rows"][0]["name"] == "state-budget20"
    assert (tmp_path / "state-budget20" / "results.json").is_file()

"""Collection with the real Wall env: the Hydra CLI with spawn workers, round trip, resume after interruption."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ddpwm.data.collect as collect_mod
from ddpwm.data import TrajectoryDataset
from ddpwm.data.collect import collect, episode_seed, make_env, rollout

ROOT = Path(__file__).resolve().parents[2]
KW = {"image_size": 32}


def test_cli_round_trip_equals_env(tmp_path):
    out = tmp_path / "wall"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "ddpwm.data.collect", "env=wall", "episodes=5", f"output_dir={out}",
           "shard_size=2", "workers=2", "episode_length=6", "env.kwargs.image_size=32", "seed=7", "progress=false"]
    subprocess.run(cmd, check=True, cwd=tmp_path, env=env, timeout=120)
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "shard_00000.mcap", "shard_00001.mcap",
                                                     "shard_00002.mcap"]
    assert not (tmp_path / "outputs").exists()
    ds = TrajectoryDataset(out)
    assert ds.meta["env_id"] == "ddpwm/Wall-v0" and ds.meta["seed"] == 7 and ds.meta["image_size"] == 32
    assert ds.meta["frameskip"] == 5 and ds.episode_lengths == [7] * 5
    env_ = make_env("ddpwm/Wall-v0", ds.meta["env_kwargs"])
    for i in range(5):
        want = rollout(env_, i, 7, 6)  # what the env produces for episode i of a run seeded 7
        got = ds.episode(i)
        assert got.seed == want.seed == episode_seed(7, i)
        np.testing.assert_array_equal(got.images, want.images)
        np.testing.assert_array_equal(got.actions, want.actions)
        np.testing.assert_array_equal(got.proprio, want.proprio)
        np.testing.assert_array_equal(got.states, want.states)
    # seeds differ across episodes, so the data do
    assert not np.array_equal(ds.episode(0).actions, ds.episode(1).actions)
    # and the DataModule serves Wall windows (1 + 1 frames, frameskip 5: 5 x 2 = 10 action values per step)
    from ddpwm.datamodules import TrajectoryDataModule

    dm = TrajectoryDataModule(out, num_hist=1, num_pred=1, frameskip=5, batch_size=2, val_fraction=0.2,
                              progress=False)
    dm.setup()
    b = next(iter(dm.train_dataloader()))
    assert b["visual"].shape == (2, 2, 3, 32, 32) and b["action"].shape == (2, 1, 10) and b["state"].shape == (2, 2, 4)


def test_resume_after_interruption(tmp_path, monkeypatch):
    out = tmp_path / "wall"
    calls = []
    real = collect_mod.rollout

    def interrupted(env, index, seed, length):
        if index == 3:
            raise KeyboardInterrupt  # the run dies while writing shard 1 (episodes 2, 3)
        calls.append(index)
        return real(env, index, seed, length)

    monkeypatch.setattr(collect_mod, "rollout", interrupted)
    (tmp_path / "wall").mkdir()
    (out / ".shard_00002.mcap.tmp-99999").write_bytes(b"half a shard from a killed run")
    with pytest.raises(KeyboardInterrupt):
        collect("wall", 6, out, episode_length=4, env_kwargs=KW, shard_size=2, workers=0, progress=False)
    # no half-written shard, temp removed; the manifest lists the finished shard
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "shard_00000.mcap"]
    with pytest.warns(UserWarning, match="2 of the 6 planned episodes"):
        assert len(TrajectoryDataset(out)) == 2

    calls.clear()
    monkeypatch.setattr(collect_mod, "rollout", lambda *a: (calls.append(a[1]), real(*a))[1])
    collect("wall", 6, out, episode_length=4, env_kwargs=KW, shard_size=2, workers=0, progress=False)
    assert calls == [2, 3, 4, 5]  # shard 0 was kept
    fresh = tmp_path / "fresh"
    collect("wall", 6, fresh, episode_length=4, env_kwargs=KW, shard_size=2, workers=0, progress=False)
    a, b = TrajectoryDataset(out), TrajectoryDataset(fresh)
    for i in range(6):
        np.testing.assert_array_equal(a.episode(i).images, b.episode(i).images)
        np.testing.assert_array_equal(a.episode(i).actions, b.episode(i).actions)

    with pytest.raises(ValueError, match="made with other settings"):
        collect("wall", 6, out, episode_length=4, env_kwargs=KW, shard_size=2, workers=0, seed=1, progress=False)
    with pytest.raises(ValueError, match="holds episodes"):
        collect("wall", 6, out, episode_length=4, env_kwargs=KW, shard_size=3, workers=0, progress=False)


def test_in_process_collection_of_two_tasks(tmp_path):
    """The in-process env is made per task: a second task in the same process gets its own env."""
    collect("wall", 1, tmp_path / "a", episode_length=2, env_kwargs=KW, workers=0, progress=False)
    collect("pointmaze", 1, tmp_path / "b", episode_length=2, env_kwargs=KW, workers=0, progress=False)
    ds = TrajectoryDataset(tmp_path / "b")
    assert ds.meta["env_id"] == "ddpwm/PointMaze-v0" and ds.episode(0).proprio.shape == (3, 4)

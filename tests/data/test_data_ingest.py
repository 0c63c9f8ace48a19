"""Ingest of DINO-WM's released layouts, each built tiny in a tmp dir exactly as the loaders read them."""

from __future__ import annotations

import pickle

import cv2
import numpy as np
import pytest
import torch

from ddpwm.data import TrajectoryDataset
from ddpwm.data.ingest import ingest, main
from ddpwm.data.manifest import read_manifest, verify


def _frames(rng, n, T, size=16):
    return rng.integers(0, 256, (n, T, size, size, 3), dtype=np.uint8)


def _pusht_split(d, rng, n=3, T=7, lengths=(7, 5, 6)):
    (d / "obses").mkdir(parents=True)
    states = torch.from_numpy(rng.normal(size=(n, T, 5)).astype(np.float32))
    torch.save(states, d / "states.pth")
    torch.save(torch.from_numpy(rng.normal(size=(n, T, 2)).astype(np.float32) * 20), d / "rel_actions.pth")
    torch.save(torch.from_numpy(rng.normal(size=(n, T, 2)).astype(np.float32)), d / "velocities.pth")
    with open(d / "seq_lengths.pkl", "wb") as f:
        pickle.dump(list(lengths), f)
    # smooth frames: mp4v is lossy, flat colour blocks survive it within a few levels
    videos = []
    for i, L in enumerate(lengths):
        w = cv2.VideoWriter(str(d / "obses" / f"episode_{i:03d}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10, (32, 32))
        frames = np.zeros((L, 32, 32, 3), np.uint8)
        for t in range(L):
            frames[t, :, :16] = (40 * t % 256, 100, 200)
            frames[t, :, 16:] = (10, 30 * i % 256, 120)
            w.write(np.ascontiguousarray(frames[t][..., ::-1]))
        w.release()
        videos.append(frames)
    return videos


def test_pusht_train_val(tmp_path):
    rng = np.random.default_rng(0)
    src = tmp_path / "pusht_noise"
    videos = _pusht_split(src / "train", rng)
    _pusht_split(src / "val", rng, n=2, lengths=(4, 7))
    out = ingest("pusht", src, tmp_path / "out", shard_size=2, progress=False)
    assert [p.name for p in out] == ["train", "val"]
    ds = TrajectoryDataset(tmp_path / "out" / "train")
    assert ds.meta["env_id"] == "ddpwm/PushT-v0" and ds.meta["frameskip"] == 5 and ds.meta["image_size"] == 32
    assert ds.meta["action_dim"] == 2 and ds.meta["proprio_dim"] == 4 and ds.meta["state_dim"] == 7
    assert ds.episode_lengths == [7, 5, 6] and len(TrajectoryDataset(tmp_path / "out" / "val")) == 2
    states = torch.load(src / "train" / "states.pth").numpy()
    vel = torch.load(src / "train" / "velocities.pth").numpy()
    acts = torch.load(src / "train" / "rel_actions.pth").numpy()
    ep = ds.episode(1)
    np.testing.assert_allclose(ep.actions, acts[1, :4] / 100.0, rtol=1e-6)  # T-1 actions, DINO-WM action_scale
    np.testing.assert_allclose(ep.states, np.concatenate([states[1, :5], vel[1, :5]], -1))
    np.testing.assert_allclose(ep.proprio, np.concatenate([states[1, :5, :2], vel[1, :5]], -1))
    assert np.abs(ep.images.astype(int) - videos[1].astype(int)).mean() < 4


def test_pointmaze_and_wall(tmp_path):
    rng = np.random.default_rng(1)
    maze = tmp_path / "point_maze"
    (maze / "obses").mkdir(parents=True)
    obs = _frames(rng, 3, 6)
    states = rng.normal(size=(3, 6, 4)).astype(np.float32)
    actions = rng.normal(size=(3, 6, 2)).astype(np.float32)
    torch.save(torch.from_numpy(states), maze / "states.pth")
    torch.save(torch.from_numpy(actions), maze / "actions.pth")
    torch.save(torch.tensor([6, 4, 5]), maze / "seq_lengths.pth")
    for i in range(3):
        torch.save(torch.from_numpy(obs[i]), maze / "obses" / f"episode_{i:03d}.pth")
    main(["--format", "pointmaze", "--no-progress", "--image-size", "8", str(maze), str(tmp_path / "maze")])
    ds = TrajectoryDataset(tmp_path / "maze")
    assert ds.episode_lengths == [6, 4, 5] and ds.meta["image_size"] == 8
    ep = ds.episode(2)
    np.testing.assert_array_equal(ep.states, states[2, :5])
    np.testing.assert_array_equal(ep.proprio, states[2, :5])
    np.testing.assert_array_equal(ep.actions, actions[2, :4])
    np.testing.assert_array_equal(ep.images[0], cv2.resize(obs[2, 0], (8, 8), interpolation=cv2.INTER_AREA))

    wall = tmp_path / "wall_single"
    (wall / "obses").mkdir(parents=True)
    pos = rng.uniform(5, 60, (2, 5, 2)).astype(np.float32)
    torch.save(torch.from_numpy(pos), wall / "states.pth")
    torch.save(torch.from_numpy(rng.uniform(-1, 1, (2, 5, 2)).astype(np.float32)), wall / "actions.pth")
    torch.save(torch.full((2, 5, 1), 32.0), wall / "wall_locations.pth")
    torch.save(torch.full((2, 5, 1), 30.0), wall / "door_locations.pth")
    obs = _frames(rng, 2, 5).astype(np.float32) / 255.0  # float frames in [0, 1] are accepted
    for i in range(2):
        torch.save(torch.from_numpy(obs[i]), wall / "obses" / f"episode_{i:03d}.pth")
    ingest("wall", wall, tmp_path / "wall", progress=False)
    ds = TrajectoryDataset(tmp_path / "wall")
    assert ds.episode_lengths == [5, 5] and ds.meta["state_dim"] == 4 and ds.meta["proprio_dim"] == 2
    ep = ds.episode(1)
    np.testing.assert_array_equal(ep.states[:, 2:], [[32.0, 30.0]] * 5)
    np.testing.assert_array_equal(ep.proprio, pos[1])
    np.testing.assert_array_equal(ep.images, np.rint(obs[1] * 255).astype(np.uint8))
    # rerun: the converted shards are kept (resume), nothing rewritten
    before = (tmp_path / "wall" / "shard_00000.mcap").stat().st_mtime_ns
    ingest("wall", wall, tmp_path / "wall", progress=False)
    assert (tmp_path / "wall" / "shard_00000.mcap").stat().st_mtime_ns == before
    # both datasets carry a manifest that matches every shard
    for d in (tmp_path / "maze", tmp_path / "wall"):
        ok, report = verify(d, full=True)
        assert ok, report
    assert read_manifest(tmp_path / "maze")["episodes"] == 3


def test_deformable(tmp_path):
    rng = np.random.default_rng(2)
    rope = tmp_path / "deformable" / "rope"
    rope.mkdir(parents=True)
    parts = rng.normal(size=(2, 4, 10, 4)).astype(np.float32)
    acts = rng.uniform(-2, 2, (2, 4, 4)).astype(np.float32)
    torch.save(torch.from_numpy(parts), rope / "states.pth")
    torch.save(torch.from_numpy(acts), rope / "actions.pth")
    obs = _frames(rng, 2, 4)
    for i in range(2):
        (rope / f"{i:06d}").mkdir()
        torch.save(torch.from_numpy(obs[i]), rope / f"{i:06d}" / "obses.pth")
    ingest("deformable", rope, tmp_path / "rope_ds", progress=False)
    ds = TrajectoryDataset(tmp_path / "rope_ds")
    assert ds.meta["env_id"] == "ddpwm/Rope-v0" and ds.meta["frameskip"] == 1 and ds.meta["state_dim"] == 40
    ep = ds.episode(1)
    np.testing.assert_array_equal(ep.states, parts[1].reshape(4, 40))
    np.testing.assert_array_equal(ep.actions, acts[1, :3])
    np.testing.assert_array_equal(ep.proprio, np.concatenate([[[0, 0]], acts[1, :3, 2:]]))
    np.testing.assert_array_equal(ep.images, obs[1])


def test_bad_sources(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ingest("wall", tmp_path / "nope", tmp_path / "o")
    (tmp_path / "w").mkdir()
    with pytest.raises(FileNotFoundError, match="missing .*states.pth"):
        ingest("wall", tmp_path / "w", tmp_path / "o")
    maze = tmp_path / "m"
    (maze / "obses").mkdir(parents=True)
    torch.save(torch.zeros(2, 3, 4), maze / "states.pth")
    torch.save(torch.zeros(2, 3, 2), maze / "actions.pth")
    torch.save(torch.tensor([3]), maze / "seq_lengths.pth")
    with pytest.raises(ValueError, match="1 lengths for 2 episodes"):
        ingest("pointmaze", maze, tmp_path / "o")
    torch.save(torch.tensor([3, 3]), maze / "seq_lengths.pth")
    a = torch.zeros(2, 3, 2)
    a[0, 1, 0] = float("nan")
    torch.save(a, maze / "actions.pth")
    torch.save(torch.zeros(3, 8, 8, 3, dtype=torch.uint8), maze / "obses" / "episode_000.pth")
    with pytest.raises(ValueError, match="episode 0: NaN or inf in actions"):
        ingest("pointmaze", maze, tmp_path / "o", progress=False)
    assert not list((tmp_path / "o").glob("*.mcap"))
    with open(tmp_path / "evil.pkl", "wb") as f:
        pickle.dump(print, f)
    from ddpwm.data.ingest import _load_lengths

    with pytest.raises(pickle.UnpicklingError, match="refusing"):
        _load_lengths(tmp_path / "evil.pkl", 1, None)

"""TrajectoryDataModule arithmetic on hand-made episodes: windows, frameskip concatenation, split, z-scoring."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ddpwm.data import Episode, write_shard
from ddpwm.data.manifest import build_manifest, write_manifest
from ddpwm.data.split import split_episodes
from ddpwm.data.windows import window_index
from ddpwm.datamodules import TrajectoryDataModule


def _ramp_dataset(tmp_path, meta, lengths=(12, 9, 15, 11), size=8):
    """Episodes whose values encode (episode, step): action[t] = (100 e + t, -t), proprio/state[t] = 100 e + t."""
    d = tmp_path / "ramp"
    d.mkdir()
    eps = []
    for e, T in enumerate(lengths):
        t = np.arange(T, dtype=np.float32)
        img = np.zeros((T, size, size, 3), np.uint8)
        img[:, 0, 0, 0] = (10 * e + np.arange(T)).astype(np.uint8)  # frame id in the top-left pixel
        eps.append(Episode(e, img, np.stack([100 * e + t[:-1], -t[:-1]], 1), np.stack([100 * e + t, t], 1),
                           np.stack([100 * e + t, t, t], 1), None))
    write_shard(d / "shard_00000.mcap", meta(size=size), eps)
    write_manifest(d, build_manifest(d))
    return d, eps


def test_window_index_arithmetic():
    offsets = np.array([0, 10, 17])
    lengths = np.array([10, 7])
    frames, actions = window_index(offsets, lengths, np.array([0, 1]), num_frames=3, frameskip=3)
    # span (3-1)*3+1 = 7: episode 0 gives starts 0..3, episode 1 (7 frames) gives start 0
    assert frames.tolist() == [[0, 3, 6], [1, 4, 7], [2, 5, 8], [3, 6, 9], [10, 13, 16]]
    assert actions[0].tolist() == [[0, 1, 2], [3, 4, 5]]
    assert actions[-1].tolist() == [[10, 11, 12], [13, 14, 15]]
    frames2, _ = window_index(offsets, lengths, np.array([0]), num_frames=2, frameskip=1, stride=4)
    assert frames2.tolist() == [[0, 1], [4, 5], [8, 9]]


def test_split_is_seeded_and_disjoint():
    tr, va = split_episodes(10, 0.2, seed=42)
    tr2, va2 = split_episodes(10, 0.2, seed=42)
    assert tr.tolist() == tr2.tolist() and va.tolist() == va2.tolist()
    assert len(va) == 2 and set(tr) | set(va) == set(range(10)) and not set(tr) & set(va)
    assert len(split_episodes(3, 0.01, 0)[1]) == 1 and len(split_episodes(2, 0.9, 0)[0]) == 1
    with pytest.raises(ValueError, match="val_fraction"):
        split_episodes(4, 1.0, 0)


def test_windows_frameskip_and_normalisation(tmp_path, meta):
    d, eps = _ramp_dataset(tmp_path, meta)
    dm = TrajectoryDataModule(d, num_hist=2, num_pred=1, frameskip=2, batch_size=4, val_fraction=0.25,
                              split_seed=3, progress=False)
    dm.setup()
    train, val = dm.train_episodes.tolist(), dm.val_episodes.tolist()
    assert len(val) == 1 and sorted(train + val) == [0, 1, 2, 3]
    # statistics from the training episodes only
    acts = np.concatenate([eps[e].actions for e in train]).astype(np.float64)
    prop = np.concatenate([eps[e].proprio for e in train]).astype(np.float64)
    np.testing.assert_allclose(dm.stats["action_mean"], acts.mean(0), rtol=1e-6)
    np.testing.assert_allclose(dm.stats["action_std"], acts.std(0, ddof=1) + 1e-6, rtol=1e-6)
    np.testing.assert_allclose(dm.stats["proprio_mean"], prop.mean(0), rtol=1e-6)
    # the analyses' fallback without stats.json (ddpwm.analysis.oracle_plan) gives the same statistics
    from ddpwm.data.split import dataset_stats

    stored_file = d / "stats.json"
    saved = stored_file.read_text()
    stored_file.unlink()
    fallback = dataset_stats(d, val_fraction=0.25, split_seed=3)
    stored_file.write_text(saved)
    for k in ("action_mean", "action_std", "proprio_mean", "proprio_std"):
        np.testing.assert_allclose(fallback[k], dm.stats[k], rtol=1e-9)
    stored = json.loads((d / "stats.json").read_text())
    (entry,) = stored.values()
    assert entry["action_mean"] == dm.stats["action_mean"] and entry["train_episodes"] == train
    assert dm.action_dim == 4
    # windows: 3 frames every 2 steps -> span 5; count = sum(L - 4) over the training episodes
    assert len(dm.train_set) == sum(len(eps[e]) - 4 for e in train)
    batch = dm.train_set[list(range(len(dm.train_set)))]
    assert batch["visual"].shape == (len(dm.train_set), 3, 3, 8, 8) and batch["visual"].dtype == torch.uint8
    assert batch["action"].shape == (len(dm.train_set), 2, 4) and batch["action"].dtype == torch.float32
    a_mean, a_std = np.array(dm.stats["action_mean"]), np.array(dm.stats["action_std"])
    p_mean, p_std = np.array(dm.stats["proprio_mean"]), np.array(dm.stats["proprio_std"])
    raw_a = batch["action"].numpy().reshape(-1, 2, 2, 2) * a_std + a_mean  # (W, T-1, fs, A)
    raw_p = batch["proprio"].numpy() * p_std + p_mean
    state = batch["state"].numpy()
    for w in range(len(dm.train_set)):
        e, t0 = divmod(int(round(state[w, 0, 0])), 100)
        assert e in train
        np.testing.assert_array_equal(state[w, :, 1], [t0, t0 + 2, t0 + 4])
        np.testing.assert_allclose(raw_p[w, :, 0], 100 * e + np.array([t0, t0 + 2, t0 + 4]), atol=1e-3)
        # model step k concatenates env actions t0+2k and t0+2k+1
        np.testing.assert_allclose(raw_a[w, :, :, 0], 100 * e + t0 + np.array([[0, 1], [2, 3]]), atol=1e-3)
        np.testing.assert_allclose(raw_a[w, :, :, 1], -(t0 + np.array([[0, 1], [2, 3]])), atol=1e-3)
        assert batch["visual"][w, :, 0, 0, 0].tolist() == [10 * e + t0, 10 * e + t0 + 2, 10 * e + t0 + 4]
    single = dm.train_set[0]
    assert single["action"].shape == (2, 4)


def test_loaders_with_workers_and_mcap_images(tmp_path, meta):
    d, _ = _ramp_dataset(tmp_path, meta)
    dm = TrajectoryDataModule(d, num_hist=1, num_pred=1, frameskip=3, batch_size=5, num_workers=2,
                              image_cache=False, image_size=4, progress=False)
    dm.setup()
    loader = dm.train_dataloader()
    batches = list(loader)
    assert len(batches) == len(dm.train_set) // 5
    assert batches[0]["visual"].shape == (5, 2, 3, 4, 4)
    ids = sorted(int(v) for b in batches for v in (b["state"][:, 0, 0] * 1000 + b["state"][:, 0, 1]))
    assert len(set(ids)) == len(ids)  # no window twice in an epoch
    again = list(loader)  # the seeded sampler continues: a new epoch, another order
    order = [b["state"][:, 0, :2].tolist() for b in batches]
    assert [b["state"][:, 0, :2].tolist() for b in again] != order
    assert [b["state"].tolist() for b in dm.train_dataloader()] == [b["state"].tolist() for b in batches]
    val = list(dm.val_dataloader())
    assert sum(len(b["state"]) for b in val) == len(dm.val_set)


def test_bad_arguments(tmp_path, meta):
    d, _ = _ramp_dataset(tmp_path, meta)
    with pytest.raises(ValueError, match="use_cache=True needs an encoder"):
        TrajectoryDataModule(d, num_hist=1, use_cache=True)
    dm = TrajectoryDataModule(d, num_hist=10, num_pred=1, frameskip=5, progress=False)
    with pytest.raises(ValueError, match="no training windows"), pytest.warns(UserWarning, match="shorter than"):
        dm.setup()


def test_lightning_fit_consumes_batches(tmp_path, meta):
    import lightning as L

    d, _ = _ramp_dataset(tmp_path, meta)
    dm = TrajectoryDataModule(d, num_hist=2, num_pred=1, frameskip=2, batch_size=4, progress=False)

    class Probe(L.LightningModule):
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(4, 2)
            self.shapes = []

        def training_step(self, batch, _):
            self.shapes.append(tuple(batch["visual"].shape))
            return self.lin(batch["action"]).pow(2).mean()

        def validation_step(self, batch, _):
            self.log("val", self.lin(batch["action"]).pow(2).mean())

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.1)

    probe = Probe()
    trainer = L.Trainer(max_epochs=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, accelerator="cpu", default_root_dir=tmp_path)
    trainer.fit(probe, datamodule=dm)
    assert probe.shapes and all(s == (4, 3, 3, 8, 8) for s in probe.shapes)
    assert len(probe.shapes) == len(dm.train_set) // 4 and "val" in trainer.callback_metrics

"""Feature cache: tokens equal the encoder's, served through the DataModule, rebuilt when stale or partial."""

from __future__ import annotations

import shutil

import numpy as np
import torch

from ddpwm.datamodules import TrajectoryDataModule
from ddpwm.data import TrajectoryDataset, write_shard
from ddpwm.data.cache import MemmapCache, cache_root, feature_cache, image_cache
from ddpwm.data.manifest import build_manifest, write_manifest


def _entries(kind):
    root = cache_root() / kind
    return sorted(p for p in root.iterdir() if not p.name.startswith(".")) if root.exists() else []


def test_tokens_match_encoder_and_are_served(hand_dataset, tiny_encoder):
    d, eps, _ = hand_dataset
    enc = tiny_encoder(image_size=16, patch_size=4, embed_dim=8)
    dm = TrajectoryDataModule(d, num_hist=2, num_pred=1, frameskip=1, batch_size=4, encoder=enc, use_cache=True,
                              return_visual=True, val_fraction=0.2, cache_batch_size=7, progress=False)
    dm.setup()
    batch = next(iter(dm.train_dataloader()))
    assert batch["tokens"].shape == (4, 3, 16, 8) and batch["tokens"].dtype == torch.float16
    # the cached tokens are the encoder's on the served images (float16 storage)
    with torch.no_grad():
        direct = enc(batch["visual"].flatten(0, 1)).reshape(4, 3, 16, 8)
    torch.testing.assert_close(batch["tokens"].float(), direct, atol=2e-3, rtol=1e-2)
    assert (cache_root() / "features").exists()
    # a second datamodule reuses the cache: the encoder is not called again
    calls = enc.calls
    dm2 = TrajectoryDataModule(d, num_hist=2, encoder=enc, use_cache=True, token_dtype="float32", progress=False)
    dm2.setup()
    assert enc.calls == calls
    b2 = dm2.train_set[[0, 1]]
    assert "visual" not in b2 and b2["tokens"].dtype == torch.float32
    # loader workers open the memmaps themselves and serve the same batches
    dm3 = TrajectoryDataModule(d, num_hist=2, encoder=enc, use_cache=True, num_workers=2, batch_size=4,
                               val_fraction=0.2, progress=False)
    dm3.prepare_data()
    dm3.setup()
    assert enc.calls == calls
    for b, b_ref in zip(dm3.train_dataloader(), dm.train_dataloader()):
        assert torch.equal(b["tokens"], b_ref["tokens"]) and torch.equal(b["action"], b_ref["action"])
    # batch buffers are recycled only when free: batches kept by the caller are never overwritten
    kept = list(dm.train_dataloader())
    assert len(kept) > 4  # more batches than the pool holds
    assert len({b["tokens"].data_ptr() for b in kept}) == len({b["visual"].data_ptr() for b in kept}) == len(kept)
    one_at_a_time = [{k: v.clone() for k, v in b.items()} for b in dm.train_dataloader()]
    for b, c in zip(kept, one_at_a_time):
        assert torch.equal(b["tokens"], c["tokens"]) and torch.equal(b["visual"], c["visual"])


def test_invalidation(tmp_path, hand_dataset, tiny_encoder, episodes, meta):
    d, eps, m = hand_dataset
    ds = TrajectoryDataset(d)
    enc = tiny_encoder()
    first = np.array(feature_cache(ds, enc, 16, progress=False))
    calls = enc.calls
    feature_cache(ds, enc, 16, progress=False)
    assert enc.calls == calls  # cache hit
    # another encoder key -> another entry, rebuilt
    other = tiny_encoder(seed=1, tag="v2")
    feature_cache(ds, other, 16, progress=False)
    assert other.calls > 0 and len(_entries("features")) == 2
    # changed dataset content -> rebuilt
    write_shard(d / "shard_00001.mcap", m, episodes(2, seed=9, start_index=3))
    write_manifest(d, build_manifest(d))  # a deliberate change: the dataset's manifest is rebuilt
    ds2 = TrajectoryDataset(d)
    enc.calls = 0
    changed = np.array(feature_cache(ds2, enc, 16, progress=False))
    assert enc.calls > 0 and not np.array_equal(changed[-5:], first[-5:])
    np.testing.assert_array_equal(changed[:27], first[:27])  # shard 0 unchanged (8 + 9 + 10 frames)
    # partial cache (truncated data file) -> detected and rebuilt, never used
    live = [p for p in _entries("features") if (p / "data.bin").stat().st_size == changed.nbytes]
    for p in live:
        with open(p / "data.bin", "r+b") as f:
            f.truncate(changed.nbytes // 2)
    enc.calls = 0
    again = np.array(feature_cache(ds2, enc, 16, progress=False))
    assert enc.calls > 0
    np.testing.assert_array_equal(again, changed)
    # missing manifest (a copy interrupted) -> rebuilt
    for p in live:
        (p / "manifest.json").unlink()
    enc.calls = 0
    feature_cache(ds2, enc, 16, progress=False)
    assert enc.calls > 0
    # key fields in the manifest that do not match -> rebuilt
    key_entry = MemmapCache("features", {"x": 1}, (2, 2), "float16")
    key_entry.open_or_build(lambda out: out.fill(1))
    manifest = key_entry.dir / "manifest.json"
    manifest.write_text(manifest.read_text().replace('"x": 1', '"x": 2'))
    assert key_entry.status().startswith("stale")
    assert np.array(key_entry.open_or_build(lambda out: out.fill(3))).tolist() == [[3, 3], [3, 3]]


def test_image_cache_resizes_with_inter_area(hand_dataset):
    import cv2

    d, eps, _ = hand_dataset
    ds = TrajectoryDataset(d)
    frames = image_cache(ds, 8, progress=False)
    assert frames.shape == (sum(len(e) for e in eps), 3, 8, 8) and frames.dtype == np.uint8
    want = cv2.resize(eps[1].images[2], (8, 8), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)
    np.testing.assert_array_equal(frames[len(eps[0]) + 2], want)


def test_features_need_no_frame_cache_and_match_one(hand_dataset, tiny_encoder):
    """Encoding streams the episodes when no frame cache is built (writing none), in batches that cross episode
    boundaries, and gives the tokens the frame cache's path gives."""
    d, eps, _ = hand_dataset
    ds = TrajectoryDataset(d)
    enc = tiny_encoder()
    streamed = np.array(feature_cache(ds, enc, 16, batch_size=7, progress=False))
    assert _entries("frames") == [] and streamed.shape[0] == sum(len(e) for e in eps)
    for p in _entries("features"):
        shutil.rmtree(p)
    image_cache(ds, 16, progress=False)
    from_frames = np.array(feature_cache(ds, enc, 16, batch_size=7, progress=False))
    np.testing.assert_array_equal(streamed, from_frames)
    with torch.no_grad():  # the last frame of the third episode: its row, encoded alone
        row = int(sum(len(e) for e in eps[:3])) - 1
        alone = enc(torch.from_numpy(np.array(image_cache(ds, 16, progress=False)[row:row + 1])))
    np.testing.assert_allclose(streamed[row], alone[0].numpy(), atol=2e-3, rtol=1e-2)

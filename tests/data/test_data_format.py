"""The MCAP layout: round trip, plain-mcap readability, seeking by index, and clear errors on damaged input."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from ddpwm.data import DatasetFormatError, TrajectoryDataset, write_shard
from ddpwm.data import format as fmt

pytestmark = pytest.mark.filterwarnings("ignore:.*has no manifest.json:UserWarning")  # layout tests: forged shards


def _digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def test_round_trip(hand_dataset):
    d, eps, m = hand_dataset
    ds = TrajectoryDataset(d)
    assert len(ds) == 5 and ds.episode_lengths == [len(e) for e in eps]
    assert ds.meta == m
    for i, e in enumerate(eps):
        r = ds.episode(i)
        assert r.index == e.index and r.seed == e.seed
        np.testing.assert_array_equal(r.images, e.images)
        np.testing.assert_array_equal(r.actions, e.actions)
        np.testing.assert_array_equal(r.proprio, e.proprio)
        np.testing.assert_array_equal(r.states, e.states)
    lowdim = ds.episode(2, images=False)
    np.testing.assert_array_equal(lowdim.actions, eps[2].actions)


def test_plain_mcap_reader_and_foxglove_schemas(hand_dataset):
    d, eps, _ = hand_dataset
    with open(d / "shard_00000.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert {c.topic for c in summary.channels.values()} == set(fmt.TOPICS)
        assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
        names = {s.name for s in summary.schemas.values()}
        assert names == {"foxglove.CompressedImage", "ddpwm.Float32Array"}
        frames, actions = [], []
        for _, channel, message, decoded in reader.iter_decoded_messages(topics=["/camera", "/action"]):
            if channel.topic == "/camera":
                assert decoded.format == "png" and decoded.frame_id == "camera"
                assert decoded.timestamp.ToNanoseconds() == message.log_time
                frames.append(fmt.decode_png(decoded.data))
            else:
                actions.append(list(decoded.data))
        meta = {m.name for m in reader.iter_metadata()}
    assert meta == {fmt.DATASET_RECORD, fmt.EPISODE_RECORD}
    n = sum(len(e) for e in eps[:3])
    assert len(frames) == n
    np.testing.assert_array_equal(frames[0], eps[0].images[0])
    np.testing.assert_allclose(actions[0], eps[0].actions[0])


def test_seek_reads_only_the_episodes_chunks(hand_dataset, monkeypatch):
    import mcap.reader as mr

    d, eps, _ = hand_dataset
    ds = TrajectoryDataset(d)
    ref = ds.refs[1]
    with open(ref.shard, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    own = {c.chunk_start_offset for c in chunks if c.message_start_time >= ref.start_time
           and c.message_end_time <= ref.end_time}
    assert own and len(own) < len(chunks)
    read_at = []
    real_read = mr.Chunk.read

    def counting_read(stream):
        read_at.append(stream._stream.tell() - 9)  # the reader seeks past the opcode and length
        return real_read(stream)

    monkeypatch.setattr(mr.Chunk, "read", staticmethod(counting_read))
    ep = ds.episode(1)
    np.testing.assert_array_equal(ep.images, eps[1].images)
    assert set(read_at) == own


def test_writer_is_atomic(tmp_path, episodes, meta):
    from ddpwm.data import ShardWriter

    path = tmp_path / "shard_00000.mcap"
    eps = episodes(2)
    with pytest.raises(RuntimeError):
        with ShardWriter(path, meta()) as w:
            w.add_episode(eps[0])
            raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []
    bad = eps[1]
    bad.actions[0, 0] = np.nan
    with pytest.raises(ValueError, match="actions contain NaN"):
        write_shard(path, meta(), [bad])
    assert list(tmp_path.iterdir()) == []


def _bad_dataset(tmp_path, forge, episodes, meta, record=None, **kw):
    d = tmp_path / "bad"
    d.mkdir()
    eps = episodes(3)
    forge(d / "shard_00000.mcap", record or meta(), eps, **kw)
    return d


def test_nan_action_named(tmp_path, forge, episodes, meta):
    def nan_action(topic, ep, step, v):
        if topic == fmt.ACTION_TOPIC and ep == 1 and step == 2:
            v[0] = np.nan
        return v

    d = _bad_dataset(tmp_path, forge, episodes, meta, mutate=nan_action)
    before = _digest(d)
    ds = TrajectoryDataset(d)
    ds.episode(0)
    with pytest.raises(DatasetFormatError, match=r"shard_00000.mcap: episode 1: field action, step 2: NaN"):
        ds.episode(1)
    with pytest.warns(UserWarning, match="episode 1"):
        lenient = TrajectoryDataset(d, strict=False)
    assert [r.index for r in lenient.refs] == [0, 2]
    assert _digest(d) == before


def test_wrong_size_message_named(tmp_path, forge, episodes, meta):
    def long_state(topic, ep, step, v):
        return np.concatenate([v, [1.0]]) if topic == fmt.STATE_TOPIC and ep == 2 and step == 0 else v

    ds = TrajectoryDataset(_bad_dataset(tmp_path, forge, episodes, meta, mutate=long_state))
    with pytest.raises(DatasetFormatError, match=r"episode 2: field state, step 0: message has 4 values, expected 3"):
        ds.episode(2)


def test_missing_channel_named(tmp_path, forge, episodes, meta):
    d = _bad_dataset(tmp_path, forge, episodes, meta, skip_topics=(fmt.PROPRIO_TOPIC,))
    with pytest.raises(DatasetFormatError, match=r"shard_00000.mcap: missing channel '/proprio'"):
        TrajectoryDataset(d)


def test_unknown_format_version(tmp_path, forge, episodes, meta):
    m = meta()
    m["format_version"] = 99
    d = _bad_dataset(tmp_path, forge, episodes, meta, record=m)
    with pytest.raises(DatasetFormatError, match=r"shard_00000.mcap: unknown format_version 99"):
        TrajectoryDataset(d)


def test_truncated_and_corrupt_shards(hand_dataset):
    d, eps, _ = hand_dataset
    # the reader's own checks, as on a dataset without a manifest (with one, the manifest names the shard first:
    # test_data_manifest.py)
    (d / "manifest.json").unlink()
    before1 = (d / "shard_00001.mcap").read_bytes()
    # truncated: the summary is gone
    (d / "shard_00001.mcap").write_bytes(before1[: len(before1) // 2])
    with pytest.raises(DatasetFormatError, match=r"shard_00001.mcap: not a readable MCAP file"):
        TrajectoryDataset(d)
    with pytest.warns(UserWarning, match=r"shard_00001.mcap \(whole shard\)"):
        lenient = TrajectoryDataset(d, strict=False)
    assert [r.index for r in lenient.refs] == [0, 1, 2]
    # corrupt: flip bytes inside the second episode's chunk; the summary still reads
    data = bytearray(before1)
    (d / "shard_00001.mcap").write_bytes(before1)
    ds = TrajectoryDataset(d)
    ref = ds.refs[4]
    with open(ref.shard, "rb") as f:
        chunk = [c for c in make_reader(f).get_summary().chunk_indexes if c.message_start_time >= ref.start_time][0]
    mid = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[mid: mid + 16] = bytes(16)
    (d / "shard_00001.mcap").write_bytes(bytes(data))
    ds = TrajectoryDataset(d)
    ds.episode(3)
    with pytest.raises(DatasetFormatError, match=r"shard_00001.mcap: episode 4: corrupt data"):
        ds.episode(4)
    with pytest.warns(UserWarning, match=r"episode 4"):
        assert len(TrajectoryDataset(d, strict=False)) == 4


def test_empty_or_missing_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        TrajectoryDataset(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="no \\*.mcap shards"):
        TrajectoryDataset(tmp_path)


def test_message_count_mismatch_found_from_the_summary(tmp_path, forge, episodes, meta):
    d = _bad_dataset(tmp_path, forge, episodes, meta, drop=[(fmt.CAMERA_TOPIC, 2, 3)])
    with pytest.raises(DatasetFormatError, match=r"shard_00000.mcap: field camera: 26 messages in the file, its "
                                                  r"episode records need 27"):
        TrajectoryDataset(d)
    with pytest.warns(UserWarning, match="episode 2: field camera: 9 messages, expected 10"):
        lenient = TrajectoryDataset(d, strict=False)
    assert [r.index for r in lenient.refs] == [0, 1]

"""Checksums of the shards' metadata records (format version 2): an edited field is named with the shard and the
record; version 1 records (no checksum) still read; version 2 records without one do not."""

from __future__ import annotations

import pytest

from ddpwm.data import DatasetFormatError, TrajectoryDataset, write_shard
from ddpwm.data import format as fmt

MANIFEST_NAME = "manifest.json"


def _edit(path, key: bytes, old: bytes, new: bytes):
    """Replace the value of metadata field ``key`` in place (MCAP strings: uint32 length + bytes)."""
    data = path.read_bytes()
    pat = len(key).to_bytes(4, "little") + key + len(old).to_bytes(4, "little") + old
    assert data.count(pat) == 1
    path.write_bytes(data.replace(pat, pat[: -len(old)] + new))


@pytest.mark.filterwarnings("ignore:.*has no manifest.json:UserWarning")
def test_edited_dataset_record_named(tmp_path, episodes, meta):
    d = tmp_path / "ds"
    d.mkdir()
    write_shard(d / "shard_00000.mcap", meta(frameskip=5), episodes(2))
    _edit(d / "shard_00000.mcap", b"frameskip", b"5", b"3")  # one byte: MCAP has no CRC over metadata
    with pytest.raises(DatasetFormatError) as e:
        TrajectoryDataset(d)
    msg = str(e.value)
    assert "shard_00000.mcap" in msg and "'ddpwm.dataset' fails its checksum" in msg and '"frameskip":3' in msg
    # lenient: the shard is skipped, named; with another shard the rest is served
    write_shard(d / "shard_00001.mcap", meta(frameskip=5), episodes(2, start_index=2))
    with pytest.warns(UserWarning, match=r"shard_00000.mcap \(whole shard\).*fails its checksum"):
        lenient = TrajectoryDataset(d, strict=False)
    assert [r.index for r in lenient.refs] == [2, 3] and lenient.meta["frameskip"] == 5


def test_edited_episode_record_named(hand_dataset):
    d, eps, _ = hand_dataset
    (d / MANIFEST_NAME).unlink(missing_ok=True)
    _edit(d / "shard_00000.mcap", b"seed", str(eps[1].seed).encode(), b"1999")
    with pytest.warns(UserWarning, match="no manifest.json"):
        with pytest.raises(DatasetFormatError, match=r"shard_00000.mcap episode 1: metadata record 'ddpwm.episode' "
                                                     r"fails its checksum: it holds .*\"seed\":1999"):
            TrajectoryDataset(d)


def test_edited_record_with_a_manifest_named(hand_dataset):
    d, _, _ = hand_dataset
    _edit(d / "shard_00000.mcap", b"frameskip", b"1", b"3")
    with pytest.raises(DatasetFormatError, match=r"shard_00000.mcap does not match its sha256"):
        TrajectoryDataset(d)


def test_format_versions(tmp_path, forge, episodes, meta):
    # version 1 (no checksums) still reads; version 2 records without their checksum do not
    old = meta()
    old["format_version"] = 1
    forge(tmp_path / "v1.mcap", old, episodes(2), seal=False)
    (tmp_path / "v1").mkdir()
    (tmp_path / "v1.mcap").rename(tmp_path / "v1" / "shard_00000.mcap")
    with pytest.warns(UserWarning, match="no manifest.json"):
        ds = TrajectoryDataset(tmp_path / "v1")
    assert ds.meta["format_version"] == 1 and len(ds) == 2
    (tmp_path / "v2").mkdir()
    forge(tmp_path / "v2" / "shard_00000.mcap", meta(), episodes(2), seal=False)
    with pytest.warns(UserWarning, match="no manifest.json"):
        with pytest.raises(DatasetFormatError, match=r"'ddpwm.dataset' has no 'checksum' field, which "
                                                     r"format_version >= 2 requires"):
            TrajectoryDataset(tmp_path / "v2")
    assert fmt.FORMAT_VERSION == 2 and fmt.SUPPORTED_VERSIONS == (1, 2)

"""manifest.json: written by collect and ingest, checked by the reader (a missing, truncated, altered or unlisted
shard named, strict and lenient), each unchanged shard hashed once, the verification records kept outside the
dataset folder; ``python -m ddpwm.data.manifest``.

The modules new with the manifest are imported inside the tests, so this file also runs (and fails, by
behaviour) against a ddpwm without them."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import warnings

import numpy as np
import pytest
from mcap.reader import make_reader

from ddpwm.data import DatasetFormatError, TrajectoryDataset, write_shard
from ddpwm.data.collect import collect

KW = {"image_size": 16}
MANIFEST_NAME = "manifest.json"


def _no_warnings(fn, *a, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return fn(*a, **kw)


def _damage_chunk(path, episode_start_time):
    """Zero 16 bytes inside the first chunk of the episode starting at ``episode_start_time`` (same size)."""
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        chunk = [c for c in make_reader(f).get_summary().chunk_indexes
                 if c.message_start_time >= episode_start_time][0]
    mid = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[mid: mid + 16] = bytes(16)
    path.write_bytes(bytes(data))


def test_collect_writes_the_manifest(tmp_path):
    out = tmp_path / "wall"
    collect("wall", 5, out, episode_length=3, env_kwargs=KW, shard_size=2, workers=0, progress=False)
    m = json.loads((out / MANIFEST_NAME).read_text())
    ds = _no_warnings(TrajectoryDataset, out)
    assert m["manifest_version"] == 1 and m["episodes"] == 5 and m["planned_episodes"] == 5
    assert m["dataset"] == ds.meta and m["frames"] == sum(ds.episode_lengths) == 20
    assert [s["name"] for s in m["shards"]] == ["shard_00000.mcap", "shard_00001.mcap", "shard_00002.mcap"]
    assert [s["episodes"] for s in m["shards"]] == [[0, 1], [2, 3], [4]]
    assert [s["frames"] for s in m["shards"]] == [8, 8, 4]
    for s in m["shards"]:
        data = (out / s["name"]).read_bytes()
        assert s["size"] == len(data) and s["sha256"] == hashlib.sha256(data).hexdigest()
    assert (out / MANIFEST_NAME).stat().st_mode & 0o044 == 0o044 & ~_umask()  # readable like the shards
    # the command line agrees
    from ddpwm.data.manifest import verify

    ok, lines = verify(out, full=True)
    assert ok and lines[-1] == "ok" and "episodes 0-1" in lines[1]


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_deleted_shard_named(hand_dataset):
    d, eps, _ = hand_dataset
    (d / "shard_00001.mcap").unlink()  # episodes 3, 4
    msg = r"shard_00001.mcap is listed in manifest.json but missing: the dataset has lost episodes 3-4"
    with pytest.raises(DatasetFormatError, match=msg) as e:
        TrajectoryDataset(d)
    assert "data.strict=false" in str(e.value) and "re-run the command that made the dataset" in str(e.value)
    with pytest.warns(UserWarning, match=msg):
        lenient = TrajectoryDataset(d, strict=False)
    assert [r.index for r in lenient.refs] == [0, 1, 2]
    np.testing.assert_array_equal(lenient.episode(2).actions, eps[2].actions)


def test_truncated_shard_named(hand_dataset):
    d, _, _ = hand_dataset
    path = d / "shard_00000.mcap"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 100])
    msg = rf"shard_00000.mcap has {len(data) - 100} bytes but manifest.json lists {len(data)} \(truncated"
    with pytest.raises(DatasetFormatError, match=msg):
        TrajectoryDataset(d)
    with pytest.warns(UserWarning, match=msg):
        assert [r.index for r in TrajectoryDataset(d, strict=False).refs] == [3, 4]


def test_altered_shard_named(hand_dataset):
    d, _, _ = hand_dataset
    path = d / "shard_00001.mcap"
    _damage_chunk(path, TrajectoryDataset(d).refs[4].start_time)  # same size, other bytes
    msg = r"shard_00001.mcap does not match its sha256 in manifest.json .*episodes 3-4 cannot be trusted"
    with pytest.raises(DatasetFormatError, match=msg):
        TrajectoryDataset(d)
    with pytest.warns(UserWarning, match=msg):
        assert [r.index for r in TrajectoryDataset(d, strict=False).refs] == [0, 1, 2]
    # every problem at once, each by name
    (d / "shard_00000.mcap").unlink()
    with pytest.raises(DatasetFormatError, match=r"2 shard\(s\) do not match manifest.json") as e:
        TrajectoryDataset(d)
    assert "shard_00000.mcap is listed" in str(e.value) and "shard_00001.mcap does not match" in str(e.value)


def test_unlisted_shard_named(hand_dataset, episodes, meta):
    d, _, _ = hand_dataset
    write_shard(d / "shard_00002.mcap", meta(), episodes(1, start_index=5))
    with pytest.raises(DatasetFormatError, match=r"shard_00002.mcap is not listed in manifest.json"):
        TrajectoryDataset(d)
    with pytest.warns(UserWarning, match=r"shard_00002.mcap is not listed"):
        assert len(TrajectoryDataset(d, strict=False)) == 5
    # files that are not shards are not the manifest's business
    (d / "shard_00002.mcap").rename(d / "shard_00002.mcap.corrupt")
    (d / ".shard_00003.mcap.tmp-1-x").write_bytes(b"half")
    assert len(_no_warnings(TrajectoryDataset, d)) == 5


def test_unchanged_shards_are_hashed_once_outside_the_folder(hand_dataset, monkeypatch):
    import ddpwm.data.files as files

    d, _, _ = hand_dataset
    shutil.rmtree(files.cache_root() / "digests", ignore_errors=True)
    hashed = []
    real = files._hash_file
    monkeypatch.setattr(files, "_hash_file", lambda path: (hashed.append(path.name), real(path))[1])
    before = sorted(p.name for p in d.iterdir())
    TrajectoryDataset(d)
    assert len(hashed) == 2  # both shards, once
    TrajectoryDataset(d)
    assert len(hashed) == 2  # the verification records say they are unchanged
    assert sorted(p.name for p in d.iterdir()) == before  # nothing written into the dataset folder
    assert len(list((files.cache_root() / "digests").iterdir())) == 2
    # a rewritten file (new mtime) is hashed again, and a change of content is found
    path = d / "shard_00000.mcap"
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    TrajectoryDataset(d)
    assert len(hashed) == 3


def test_verification_record_that_cannot_be_written_is_not_an_error(hand_dataset, monkeypatch):
    import ddpwm.data.files as files

    d, _, _ = hand_dataset

    def refuse(*a, **kw):
        raise OSError(30, "Read-only file system")

    monkeypatch.setattr(files, "write_json_atomic", refuse)
    assert len(_no_warnings(TrajectoryDataset, d)) == 5


def test_old_dataset_warns_once_and_gets_a_manifest(hand_dataset, capsys):
    from ddpwm.data.manifest import main, read_manifest

    d, _, _ = hand_dataset
    (d / MANIFEST_NAME).unlink()  # as written before manifests existed
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ds = TrajectoryDataset(d)
    assert len(ds) == 5
    assert len(caught) == 1
    text = str(caught[0].message)
    assert str(d) in text and f"python -m ddpwm.data.manifest {d} --write" in text
    assert main([str(d)]) == 1 and "no manifest.json" in capsys.readouterr().out
    assert main([str(d), "--write"]) == 0
    assert "every message checked" in capsys.readouterr().out
    assert len(_no_warnings(TrajectoryDataset, d)) == 5
    assert main([str(d), "--full"]) == 0 and capsys.readouterr().out.rstrip().endswith("ok")
    # --write on a folder whose manifest matches: nothing to do; on one that does not: refused without --force
    assert main([str(d), "--write"]) == 0 and "nothing to write" in capsys.readouterr().out
    (d / "shard_00001.mcap").unlink()
    assert main([str(d)]) == 1 and "shard_00001.mcap is listed in manifest.json but missing" in \
        capsys.readouterr().out
    assert main([str(d), "--write"]) == 1 and "add --force" in capsys.readouterr().out
    assert main([str(d), "--write", "--force"]) == 0
    assert [s["name"] for s in read_manifest(d)["shards"]] == ["shard_00000.mcap"]


def test_write_refuses_a_damaged_shard(hand_dataset, capsys):
    from ddpwm.data.manifest import main

    d, _, _ = hand_dataset
    start = TrajectoryDataset(d).refs[4].start_time
    (d / MANIFEST_NAME).unlink()
    _damage_chunk(d / "shard_00001.mcap", start)  # the summary still reads: only a full read finds it
    assert main([str(d), "--write"]) == 1
    err = capsys.readouterr().err
    assert "not writing manifest.json" in err and "shard_00001.mcap: episode 4: corrupt data" in err
    assert not (d / MANIFEST_NAME).exists()


def test_bad_manifest_named(hand_dataset):
    d, _, _ = hand_dataset
    m = json.loads((d / MANIFEST_NAME).read_text())
    m["shards"][1]["sha256"] = "xyz"
    (d / MANIFEST_NAME).write_text(json.dumps(m))
    with pytest.raises(DatasetFormatError, match=r"manifest.json: field shards\[1\].sha256 is 'xyz', expected 64"):
        TrajectoryDataset(d)
    (d / MANIFEST_NAME).write_text("{not json")
    with pytest.raises(DatasetFormatError, match=r"manifest.json: not a readable JSON file"):
        TrajectoryDataset(d)
    with pytest.warns(UserWarning, match="not a readable JSON file"):
        assert len(TrajectoryDataset(d, strict=False)) == 5


def test_format_indices():
    from ddpwm.data.manifest import format_indices

    assert format_indices([5, 4, 7, 9, 8]) == "episodes 4-5, 7-9"
    assert format_indices([3]) == "episode 3"

"""Resuming collection: existing shards verified in full, a damaged one moved aside and collected again, temp files
of killed runs removed, the manifest rewritten; impossible settings refused before any env is made."""

from __future__ import annotations

import json
import logging
import warnings

import numpy as np
import pytest
from mcap.reader import make_reader

import ddpwm.data.collect as collect_mod
from ddpwm.data import TrajectoryDataset
from ddpwm.data.collect import collect

KW = {"image_size": 16}
MANIFEST_NAME = "manifest.json"
RUN = dict(episode_length=3, env_kwargs=KW, shard_size=2, workers=0, progress=False)


def _run(out, episodes=6, **kw):
    return collect("wall", episodes, out, **{**RUN, **kw})


def _no_warnings(folder):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return TrajectoryDataset(folder)


def _counting(monkeypatch):
    calls = []
    real = collect_mod.rollout
    monkeypatch.setattr(collect_mod, "rollout", lambda *a: (calls.append(a[1]), real(*a))[1])
    return calls


def _damage_second_episode(path):
    """Zero bytes inside the chunk of the shard's second episode: same size, the summary still reads."""
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    starts = sorted({c.message_start_time for c in summary.chunk_indexes})
    chunk = [c for c in summary.chunk_indexes if c.message_start_time == starts[-1]][0]
    mid = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[mid: mid + 16] = bytes(16)
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("with_manifest", [True, False], ids=["manifest", "no-manifest"])
def test_damaged_shard_moved_aside_and_collected_again(tmp_path, monkeypatch, caplog, with_manifest):
    out, fresh = tmp_path / "wall", tmp_path / "fresh"
    _run(out)
    _run(fresh)
    good = (out / "shard_00001.mcap").read_bytes()
    _damage_second_episode(out / "shard_00001.mcap")
    damaged = (out / "shard_00001.mcap").read_bytes()
    if not with_manifest:  # a dataset of before manifests: only reading every message finds the damage
        (out / MANIFEST_NAME).unlink()
    calls = _counting(monkeypatch)
    with caplog.at_level(logging.WARNING, logger="ddpwm.data.resume"):
        _run(out)
    assert calls == [2, 3]  # only the damaged shard's episodes
    assert "shard_00001.mcap is damaged" in caplog.text and "shard_00001.mcap.corrupt" in caplog.text
    assert (out / "shard_00001.mcap.corrupt").read_bytes() == damaged  # kept, not deleted
    assert (out / "shard_00001.mcap").read_bytes() == good == (fresh / "shard_00001.mcap").read_bytes()
    ds = _no_warnings(out)  # the moved-aside file is not a shard, the manifest lists the new one
    assert [r.index for r in ds.refs] == list(range(6))
    np.testing.assert_array_equal(ds.episode(3).images, TrajectoryDataset(fresh).episode(3).images)
    # a second damaged copy does not overwrite the first one set aside
    _damage_second_episode(out / "shard_00001.mcap")
    _run(out)
    assert (out / "shard_00001.mcap.corrupt.2").exists() and (out / "shard_00001.mcap.corrupt").exists()


def test_stale_temp_files_removed_and_manifest_rewritten_when_all_shards_exist(tmp_path, monkeypatch):
    out = tmp_path / "wall"
    _run(out)
    (out / MANIFEST_NAME).unlink()
    (out / ".shard_00002.mcap.tmp-4242").write_bytes(b"half a shard (older naming)")
    (out / ".shard_00001.mcap.tmp-4242-abcd1234").write_bytes(b"half a shard")
    (out / ".manifest.json.tmp-4242-abcd1234").write_text("{")
    (out / "notes.txt").write_text("mine")
    calls = _counting(monkeypatch)
    _run(out)
    assert calls == []  # every shard checked out in full: nothing collected
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "notes.txt", "shard_00000.mcap",
                                                     "shard_00001.mcap", "shard_00002.mcap"]
    assert json.loads((out / MANIFEST_NAME).read_text())["episodes"] == 6 and len(_no_warnings(out)) == 6


def test_shard_of_other_settings_is_an_error_not_damage(tmp_path):
    out = tmp_path / "wall"
    _run(out)
    before = (out / "shard_00000.mcap").read_bytes()
    with pytest.raises(ValueError, match="shard_00000.mcap: made with other settings"):
        _run(out, seed=3)
    assert (out / "shard_00000.mcap").read_bytes() == before and not list(out.glob("*.corrupt"))


@pytest.mark.parametrize("setting, value, message", [
    ("episode_length", 0, r"episode_length=0: must be an integer >= 1 \(env steps per episode"),
    ("episode_length", -2, r"episode_length=-2: must be an integer >= 1"),
    ("episodes", 0, r"episodes=0: must be an integer >= 1"),
    ("shard_size", 0, r"shard_size=0: must be an integer >= 1"),
    ("workers", -1, r"workers=-1: must be an integer >= 0"),
])
def test_impossible_settings_refused_before_any_env(tmp_path, monkeypatch, setting, value, message):
    def no_env(*a, **kw):
        raise AssertionError("an env was made")

    monkeypatch.setattr(collect_mod, "make_env", no_env)
    kw = {"episodes": 2, **RUN, setting: value}
    with pytest.raises(ValueError, match=message):
        collect("wall", output_dir=tmp_path / "x", **kw)
    assert not (tmp_path / "x").exists()

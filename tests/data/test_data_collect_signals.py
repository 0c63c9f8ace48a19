"""Stopping ``python -m ddpwm.data.collect ... workers=2`` with real signals: SIGTERM/SIGINT to the parent stop the
workers within seconds and keep only whole shards; a SIGKILLed parent's workers exit on their own; a rerun
completes the dataset."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

from ddpwm.data import TrajectoryDataset

ROOT = Path(__file__).resolve().parents[2]
#: long single-episode shards: writing one takes seconds, so a worker that finishes its shard instead of
#: stopping is seen, and so is a parent that waits for every queued shard
SHARDS, STEPS = 8, 10000
#: seconds the workers get to be gone after the signal (they take well under one)
STOP_WITHIN_S = 5.0


def _cmd(out: Path) -> list[str]:
    return [sys.executable, "-m", "ddpwm.data.collect", "env=wall", f"episodes={SHARDS}", f"output_dir={out}",
            "shard_size=1", "workers=2", f"episode_length={STEPS}", "env.kwargs.image_size=16", "progress=false"]


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}


def _children(pid: int) -> list[int]:
    """Processes whose parent is ``pid`` (from /proc: psutil is not a dependency)."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            if int(stat[stat.rindex(")") + 2:].split()[1]) == pid:
                out.append(int(d))
    return out


def _alive(pid: int) -> bool:
    """Running (a zombie, exited but not yet reaped by its new parent, counts as gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2:].split()[0] != "Z"


_STARTED: list[int] = []  # process groups of the collections this module started


@pytest.fixture(autouse=True)
def _no_strays():
    """Whatever a test asserts, kill what is left of the collections it started (their own process group)."""
    yield
    while _STARTED:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(_STARTED.pop(), signal.SIGKILL)


def _start(out: Path, cwd: Path) -> subprocess.Popen:
    proc = subprocess.Popen(_cmd(out), cwd=cwd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)  # a process group of its own, for _no_strays
    _STARTED.append(proc.pid)
    return proc


def _wait_for(cond, what: str, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while not cond():
        if proc.poll() is not None:
            pytest.fail(f"collect exited ({proc.returncode}) before {what}:\n{proc.stdout.read().decode()}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.05)


def _shards(out: Path) -> list[str]:
    return sorted(p.name for p in out.glob("shard_*.mcap")) if out.exists() else []


def _writing(out: Path) -> bool:
    """Both workers are writing a shard (their temp files exist)."""
    return out.exists() and len(list(out.glob(".shard_*.mcap.tmp-*"))) >= 2


def _interrupt(tmp_path: Path, sig: int) -> tuple[Path, subprocess.Popen, list[int], float, str]:
    """Start a collection, send ``sig`` to the parent once a shard is finished and both workers are writing the
    next ones; returns (folder, process, worker pids, seconds until the parent exited, its output)."""
    out = tmp_path / "wall"
    proc = _start(out, tmp_path)
    _wait_for(lambda: _shards(out) and _writing(out), "a finished shard and two shards being written", proc)
    workers = _children(proc.pid)
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        output, _ = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail(f"collect did not exit within 60 s of {signal.Signals(sig).name}")
    return out, proc, workers, time.monotonic() - t0, output.decode()


def _assert_stopped(workers: list[int], since: float) -> None:
    deadline = since + STOP_WITHIN_S
    while any(_alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [p for p in workers if _alive(p)], "worker processes survived the stop"


def _assert_whole_shards(out: Path) -> None:
    names = sorted(p.name for p in out.iterdir())
    assert names == ["manifest.json", *_shards(out)], names  # no temp file of a shard or of the manifest
    listed = [s["name"] for s in json.loads((out / "manifest.json").read_text())["shards"]]
    assert listed == _shards(out)  # every whole shard is in the manifest, nothing else
    with pytest.warns(UserWarning, match="planned episodes are there"):
        ds = TrajectoryDataset(out)  # strict: every shard matches its size and sha256 and reads
    for i in range(len(ds)):
        ds.episode(i, images=False)


def _rerun_completes(out: Path, cwd: Path) -> None:
    subprocess.run(_cmd(out), cwd=cwd, env=_env(), check=True, timeout=300, capture_output=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # complete, with a manifest that matches: no warning at all
        ds = TrajectoryDataset(out)
    assert [r.index for r in ds.refs] == list(range(SHARDS))


def test_sigterm_stops_workers_and_keeps_whole_shards(tmp_path):
    out, proc, workers, took, output = _interrupt(tmp_path, signal.SIGTERM)
    assert proc.returncode == 128 + signal.SIGTERM, output
    assert "stopped by SIGTERM" in output and "run the same command again to resume" in output, output
    assert "python -m ddpwm.data.collect env=wall" in output
    assert took < STOP_WITHIN_S, f"the parent took {took:.1f} s to stop"
    _assert_stopped(workers, time.monotonic())
    assert len(_shards(out)) < SHARDS  # the queued shards were not collected first
    _assert_whole_shards(out)


@pytest.mark.slow
def test_sigint_stops_workers_and_a_rerun_completes(tmp_path):
    out, proc, workers, took, output = _interrupt(tmp_path, signal.SIGINT)
    assert proc.returncode == 128 + signal.SIGINT, output
    assert "stopped by SIGINT" in output and "run the same command again to resume" in output, output
    assert took < STOP_WITHIN_S, f"the parent took {took:.1f} s to stop"
    _assert_stopped(workers, time.monotonic())
    assert len(_shards(out)) < SHARDS
    _assert_whole_shards(out)
    _rerun_completes(out, tmp_path)


@pytest.mark.slow
def test_workers_of_a_killed_parent_exit_and_a_rerun_completes(tmp_path):
    out = tmp_path / "wall"
    proc = _start(out, tmp_path)
    _wait_for(lambda: _writing(out), "two shards being written", proc)
    workers = _children(proc.pid)
    before = _shards(out)
    proc.kill()  # SIGKILL: nothing runs in the parent any more
    proc.wait()
    t0 = time.monotonic()
    _assert_stopped(workers, t0)
    # the workers stopped mid-shard: their temp files are gone and no shard was finished after the kill
    assert not list(out.glob(".shard_*.tmp-*")) and _shards(out) == before
    _rerun_completes(out, tmp_path)

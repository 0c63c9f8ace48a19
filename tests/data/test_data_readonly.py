"""A read-only dataset folder opens and trains: nothing is written into it (digest records live under the cache
root) and the normalisation statistics stay in memory when ``stats.json`` cannot be written."""

from __future__ import annotations

import builtins
import errno
import io
import os
import shutil
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import pytest

from ddpwm.datamodules import TrajectoryDataModule
from ddpwm.data.collect import collect

ROOT = Path(__file__).resolve().parents[2]


def _dataset(tmp_path) -> Path:
    out = tmp_path / "wall"
    collect("wall", 4, out, episode_length=6, env_kwargs={"image_size": 16}, shard_size=2, workers=0, progress=False)
    return out


def _inside(path, folder: Path) -> bool:
    try:
        return Path(os.fspath(path)).resolve().is_relative_to(folder.resolve())
    except (TypeError, ValueError):
        return False


def _read_only(monkeypatch, folder: Path) -> list[str]:
    """Make every write into ``folder`` fail as on a read-only mount (EROFS), at the calls a write goes through
    (creating, opening for writing, renaming onto, deleting, changing the mode); returns the refused calls."""
    refused = []

    def refuse(what, path):
        if what == "os.mkdir" and os.path.lexists(path):  # the kernel answers EEXIST first
            raise FileExistsError(errno.EEXIST, "File exists", str(path))
        refused.append(f"{what} {path}")
        raise OSError(errno.EROFS, "Read-only file system", str(path))

    real_open, real_os_open = builtins.open, os.open
    writes = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_TRUNC | os.O_APPEND

    def open_(file, mode="r", *a, **kw):
        if _inside(file, folder) and any(c in mode for c in "wax+"):
            refuse("open", file)
        return real_open(file, mode, *a, **kw)

    def os_open(path, flags, *a, **kw):
        if _inside(path, folder) and flags & writes:
            refuse("os.open", path)
        return real_os_open(path, flags, *a, **kw)

    def guard(name, *arg_positions):
        real = getattr(os, name)

        def wrapped(*a, **kw):
            for i in arg_positions:
                if i < len(a) and _inside(a[i], folder):
                    refuse(f"os.{name}", a[i])
            return real(*a, **kw)

        monkeypatch.setattr(os, name, wrapped)

    monkeypatch.setattr(builtins, "open", open_)
    monkeypatch.setattr(io, "open", open_)
    monkeypatch.setattr(os, "open", os_open)
    for name in ("replace", "rename"):
        guard(name, 0, 1)
    for name in ("unlink", "remove", "mkdir", "chmod", "utime"):
        guard(name, 0)
    return refused


def test_read_only_dataset_trains(tmp_path, monkeypatch):
    d = _dataset(tmp_path)
    before = {p.name: p.stat().st_mtime_ns for p in d.iterdir()}
    refused = _read_only(monkeypatch, d)
    with pytest.raises(OSError, match="Read-only"):  # the simulation refuses writes into the folder
        (d / "probe").write_text("x")
    refused.clear()
    dm = TrajectoryDataModule(d, num_hist=1, num_pred=1, frameskip=1, batch_size=2, val_fraction=0.25,
                              progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # no warning either: a read-only dataset is normal
        dm.prepare_data()
        dm.setup()
        batch = next(iter(dm.train_dataloader()))
    assert batch["visual"].shape == (2, 2, 3, 16, 16) and batch["action"].shape == (2, 1, 2)
    assert set(dm.stats) >= {"action_mean", "action_std", "proprio_mean", "proprio_std"}
    assert refused and all("stats.json" in r for r in refused)  # it tried stats.json, nothing else
    assert {p.name: p.stat().st_mtime_ns for p in d.iterdir()} == before


def test_read_only_mount_trains(tmp_path):
    """The same on a real read-only bind mount (needs a private mount namespace: skipped where there is none)."""
    if not shutil.which("unshare") or not shutil.which("mount"):
        pytest.skip("unshare/mount not available")
    probe = subprocess.run(["unshare", "-m", "--propagation", "private", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"no private mount namespace here: {probe.stderr.decode().strip()}")
    d = _dataset(tmp_path)
    script = textwrap.dedent(f"""
        import warnings
        warnings.simplefilter("error", UserWarning)
        from pathlib import Path
        from ddpwm.datamodules import TrajectoryDataModule
        try:
            Path({str(d)!r}, "probe").write_text("x")
            raise SystemExit("the mount is writable")
        except OSError:
            pass
        dm = TrajectoryDataModule({str(d)!r}, num_hist=1, num_pred=1, frameskip=1, batch_size=2,
                                  val_fraction=0.25, progress=False)
        dm.setup()
        batch = next(iter(dm.train_dataloader()))
        assert batch["visual"].shape == (2, 2, 3, 16, 16)
        print("trained", sorted(dm.stats))
    """)
    shell = (f"mount --bind {d} {d} && mount -o remount,bind,ro {d} && "
             f"{sys.executable} -c \"$SCRIPT\"")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "SCRIPT": script}
    res = subprocess.run(["unshare", "-m", "--propagation", "private", "sh", "-c", shell], env=env,
                         capture_output=True, text=True, timeout=300)
    if res.returncode != 0 and "mount:" in res.stderr and "trained" not in res.stdout:
        pytest.skip(f"cannot make a read-only bind mount here: {res.stderr.strip()}")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "trained" in res.stdout
    assert not (d / "stats.json").exists() and not (d / "probe").exists()

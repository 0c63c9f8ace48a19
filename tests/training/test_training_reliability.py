"""Training never loses work: last.ckpt is the newest state, interrupted runs resume without duplicate log rows,
checkpoint writes are atomic, and a checkpoint of the wrong stage or an unsafe file is refused by name."""

import csv
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from ddpwm.checkpoints import CheckpointError
from ddpwm.utils.loggers import keep_row, rewind_csv

#: top-k by the epoch number, lowest first: epoch 0 stays the best, so Lightning alone never rewrites last.ckpt
FIRST_EPOCH_IS_BEST = ["callbacks.model_checkpoint.monitor=epoch", "callbacks.model_checkpoint.mode=min",
                       "callbacks.model_checkpoint.save_top_k=1"]


def _rows(stage_dir: Path) -> list[dict]:
    with open(stage_dir / "csv" / "metrics.csv") as f:
        return list(csv.DictReader(f))


def _assert_one_continuous_log(stage_dir: Path, epochs: int, steps_per_epoch: int = 4) -> None:
    """metrics.csv holds every epoch's validation once and every training step once, in order."""
    rows = _rows(stage_dir)
    assert [int(r["epoch"]) for r in rows if r.get("val/loss")] == list(range(epochs))
    steps = [int(r["step"]) for r in rows if r.get("train/loss_step")]
    assert steps == list(range(epochs * steps_per_epoch))
    lr_steps = [int(r["step"]) for r in rows if r.get("lr-AdamW")]
    assert lr_steps == sorted(set(lr_steps))


def _last(stage_dir: Path) -> dict:
    return torch.load(stage_dir / "checkpoints" / "last.ckpt", weights_only=True)


def test_last_ckpt_is_the_final_epoch_when_no_top_k_checkpoint_is_saved(cfg_train, train_script, tmp_path):
    cfg, _ = cfg_train("stage=localizer", "trainer.max_epochs=4", *FIRST_EPOCH_IS_BEST)
    train_script.train(cfg)
    stage_dir = tmp_path / "smoke" / "localizer"
    last = _last(stage_dir)
    assert last["epoch"] == 3 and last["global_step"] == 16
    assert last["ddpwm_progress"] == {"epoch": 3, "global_step": 16, "epoch_complete": True}
    assert sorted(p.name for p in (stage_dir / "checkpoints").iterdir()) == ["epoch000-step000004.ckpt",
                                                                               "last.ckpt"]
    assert (stage_dir / "finished.json").is_file()


def test_a_checkpoint_of_another_stage_is_refused_by_name(cfg_train, train_script, tmp_path):
    cfg, _ = cfg_train("stage=localizer", "trainer.max_epochs=1")
    train_script.train(cfg)
    loc = tmp_path / "smoke" / "localizer" / "checkpoints" / "last.ckpt"
    cfg, _ = cfg_train("stage=primary", f"init_from={loc}", f"ckpt_path={loc}")
    with pytest.raises(CheckpointError, match=r"stage 'localizer'.*trains stage 'primary'.*init_from") as e:
        train_script.train(cfg)
    assert str(loc) in str(e.value)


class _Hostile:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


@pytest.mark.parametrize("kind", ["hostile", "truncated", "missing"])
def test_a_bad_ckpt_path_names_the_file_and_runs_nothing(cfg_train, train_script, tmp_path, kind):
    bad = tmp_path / "bad.ckpt"
    marker = tmp_path / "pwned"
    if kind == "hostile":
        torch.save({"state_dict": {}, "hyper_parameters": {"stage": "localizer"}, "x": _Hostile(marker)}, bad)
    elif kind == "truncated":
        torch.save({"state_dict": {"w": torch.zeros(1000)}, "hyper_parameters": {"stage": "localizer"}}, bad)
        bad.write_bytes(bad.read_bytes()[:300])
    cfg, _ = cfg_train("stage=localizer", f"ckpt_path={bad}")
    with pytest.raises(CheckpointError) as e:
        train_script.train(cfg)
    msg = str(e.value)
    assert str(bad) in msg and "ckpt_path=" in msg
    assert "Re-running `torch.load` with `weights_only` set to `False`" not in msg
    assert not marker.exists()


def test_a_failed_checkpoint_write_leaves_no_truncated_file(cfg_train, train_script, tmp_path):
    """A file-size limit makes every checkpoint write fail part-way, as a full disk does."""
    cfg, _ = cfg_train("stage=localizer", "trainer.max_epochs=2", "callbacks.model_checkpoint.save_top_k=-1")
    train_script.train(cfg)
    ckpt_dir = tmp_path / "smoke" / "localizer" / "checkpoints"
    before = {p.name: p.read_bytes() for p in ckpt_dir.iterdir()}
    size = min(len(b) for b in before.values())

    cfg, _ = cfg_train("stage=localizer", "trainer.max_epochs=4", "callbacks.model_checkpoint.save_top_k=-1",
                       "ckpt_path=last")
    old_limit = resource.getrlimit(resource.RLIMIT_FSIZE)
    old_handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write fails with EFBIG instead
    resource.setrlimit(resource.RLIMIT_FSIZE, (size // 2, old_limit[1]))
    try:
        with pytest.raises((OSError, RuntimeError)):
            train_script.train(cfg)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, old_limit)
        signal.signal(signal.SIGXFSZ, old_handler)
    after = {p.name: p.read_bytes() for p in ckpt_dir.iterdir()}
    assert after == before  # nothing new, nothing truncated, no temp file left
    assert _last(tmp_path / "smoke" / "localizer")["epoch"] == 1


@pytest.fixture
def small_disk(tmp_path):
    """A small tmpfs to fill up."""
    mnt = tmp_path / "small_disk"
    mnt.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mnt)], capture_output=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({res.stderr.decode().strip()}); "
                    "test_a_failed_checkpoint_write_leaves_no_truncated_file covers the same write path")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_a_full_disk_leaves_no_truncated_checkpoint(cfg_train, train_script, small_disk):
    topk_all = "callbacks.model_checkpoint.save_top_k=-1"
    cfg, _ = cfg_train("stage=localizer", "trainer.max_epochs=2", topk_all, output_root=small_disk)
    train_script.train(cfg)
    ckpt_dir = small_disk / "smoke" / "localizer" / "checkpoints"
    before = {p.name: p.read_bytes() for p in ckpt_dir.iterdir()}
    free = os.statvfs(small_disk).f_bavail * os.statvfs(small_disk).f_frsize
    (small_disk / "filler").write_bytes(b"\0" * (free - 100_000))  # 100 kB left: a checkpoint needs 400 kB
    cfg, _ = cfg_train("stage=localizer", "trainer.max_epochs=6", topk_all, "ckpt_path=last", output_root=small_disk)
    with pytest.raises((OSError, RuntimeError)):  # ENOSPC while writing an epoch-2 checkpoint
        train_script.train(cfg)
    after = {p.name: p.read_bytes() for p in ckpt_dir.iterdir()}
    assert set(after) == set(before) and all(after[k] == before[k] for k in before)
    assert torch.load(ckpt_dir / "last.ckpt", weights_only=True)["epoch"] == 1


def test_a_chain_resume_skips_finished_stages_and_resumes_the_others(cfg_train, train_script, tmp_path):
    cfg, _ = cfg_train("stage=localizer", "trainer.max_epochs=2")
    train_script.train(cfg)
    cfg, _ = cfg_train("stage=primary", "trainer.max_epochs=1")  # finished under other limits: resumed
    train_script.train(cfg)
    loc = tmp_path / "smoke" / "localizer"
    stamps = {p: p.stat().st_mtime_ns for p in loc.rglob("*") if p.is_file()}

    cfg, overrides = cfg_train("stage=all", "trainer.max_epochs=2", "ckpt_path=last")
    train_script.run(cfg, overrides)
    assert {p: p.stat().st_mtime_ns for p in loc.rglob("*") if p.is_file()} == stamps
    primary = tmp_path / "smoke" / "primary"
    assert _last(primary)["epoch"] == 1
    _assert_one_continuous_log(primary, epochs=2)
    assert _last(tmp_path / "smoke" / "lrm")["epoch"] == 1

    cfg, overrides = cfg_train("stage=all", "trainer.max_epochs=2", "ckpt_path=last")
    stamps = {p: p.stat().st_mtime_ns for p in (tmp_path / "smoke").rglob("*.ckpt")}
    train_script.run(cfg, overrides)  # everything finished: nothing is trained or rewritten
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "smoke").rglob("*.ckpt")} == stamps


@pytest.mark.parametrize("complete", [True, False])
def test_rewind_csv_drops_the_rows_past_the_checkpoint(tmp_path, complete):
    path = tmp_path / "metrics.csv"
    rows = [("", "0.1", 0), ("0", "", 0), ("0", "", 1), ("0", "", 1), ("", "0.1", 2), ("1", "", 2), ("1", "", 3),
            ("1", "", 3), ("", "0.1", 4), ("2", "", 4)]  # epoch, lr, step: two epochs of two steps, then one step
    path.write_text("epoch,lr,step\n" + "".join(f"{e},{lr},{s}\n" for e, lr, s in rows))
    progress = {"epoch": 1, "global_step": 4 if complete else 3, "epoch_complete": complete}
    dropped = rewind_csv(path, progress)
    kept = path.read_text().splitlines()[1:]
    if complete:  # epochs 0-1 whole; the next epoch's lr and step rows go
        assert dropped == 2 and kept == [f"{e},{lr},{s}" for e, lr, s in rows[:8]]
    else:  # mid-epoch at step 3: the rows logged at step 3 and later go
        assert dropped == 4 and kept == [f"{e},{lr},{s}" for e, lr, s in rows[:6]]
    assert keep_row(None, None, progress)


# ---- real processes: kill -9, SIGTERM, Ctrl-C -----------------------------------------------------------------
def _start(repo_root, smoke_overrides, tmp_path, smoke_data_root, *extra):
    cmd = [sys.executable, str(repo_root / "train.py"), "stage=localizer",
           *smoke_overrides(tmp_path, smoke_data_root, *extra)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "1"}
    return subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_for_epoch(proc, last: Path, epoch: int, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stdout.read()
        if last.is_file():
            try:
                if torch.load(last, weights_only=True)["epoch"] >= epoch:
                    return
            except (RuntimeError, EOFError, OSError):  # pragma: no cover - atomic writes: never half a file
                raise AssertionError(f"{last} was read half-written")
        time.sleep(0.05)
    proc.kill()
    raise AssertionError(f"no last.ckpt of epoch {epoch} within {timeout} s")


@pytest.mark.parametrize("loggers", ["[csv,tensorboard]", pytest.param("many", marks=pytest.mark.slow)])
def test_kill_9_loses_at_most_the_epoch_in_progress(repo_root, smoke_overrides, tmp_path, smoke_data_root,
                                                    loggers):
    stage_dir = tmp_path / "smoke" / "localizer"
    last = stage_dir / "checkpoints" / "last.ckpt"
    long_run = ["trainer.max_epochs=500", f"logger={loggers}", *FIRST_EPOCH_IS_BEST]
    proc = _start(repo_root, smoke_overrides, tmp_path, smoke_data_root, *long_run)
    _wait_for_epoch(proc, last, 3)
    time.sleep(0.3)  # into a later epoch
    proc.kill()
    proc.wait(timeout=30)
    rows = _rows(stage_dir)
    logged = max(int(r["epoch"]) for r in rows if r.get("epoch"))
    saved = _last(stage_dir)["epoch"]
    assert saved >= logged - 1  # at most the epoch in progress is lost

    resume = ["trainer.max_epochs=" + str(saved + 3), f"logger={loggers}", *FIRST_EPOCH_IS_BEST, "ckpt_path=last"]
    proc = _start(repo_root, smoke_overrides, tmp_path, smoke_data_root, *resume)
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, out
    assert _last(stage_dir)["epoch"] == saved + 2
    _assert_one_continuous_log(stage_dir, epochs=saved + 3)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(stage_dir / "tensorboard")).Reload()
    steps = [e.step for e in events.Scalars("train/loss_step")]
    assert steps == list(range(4 * (saved + 3)))
    if loggers == "many":
        import mlflow

        run_id = (stage_dir / "mlflow_run_id").read_text()
        client = mlflow.tracking.MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
        history = [m.step for m in client.get_metric_history(run_id, "train/loss_step")]
        assert sorted(history) == list(range(4 * (saved + 3)))


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_saves_the_current_state_and_exits(repo_root, smoke_overrides, tmp_path, smoke_data_root, signum):
    stage_dir = tmp_path / "smoke" / "localizer"
    last = stage_dir / "checkpoints" / "last.ckpt"
    proc = _start(repo_root, smoke_overrides, tmp_path, smoke_data_root, "trainer.max_epochs=500",
                  *FIRST_EPOCH_IS_BEST)
    _wait_for_epoch(proc, last, 2)
    proc.send_signal(signum)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 128 + signum, out
    assert "resume with ckpt_path=last" in out
    saved = _last(stage_dir)
    progress = saved["ddpwm_progress"]
    rows = _rows(stage_dir)
    assert max(int(r["step"]) for r in rows if r.get("train/loss_step")) == progress["global_step"] - 1
    assert not (stage_dir / "finished.json").exists()

    epochs = progress["epoch"] + 2
    proc = _start(repo_root, smoke_overrides, tmp_path, smoke_data_root, f"trainer.max_epochs={epochs}",
                  *FIRST_EPOCH_IS_BEST, "ckpt_path=last")
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, out
    assert _last(stage_dir)["epoch"] == epochs - 1
    _assert_one_continuous_log(stage_dir, epochs=epochs)

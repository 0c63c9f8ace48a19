"""The scheduled MPC evaluation callback in a short fit: it logs a success rate and a video."""

import csv
from pathlib import Path

import numpy as np
import pytest

from ddpwm.callbacks.mpc_eval import MPCEvalCallback, _frame_grid
from ddpwm.planning.cem import CEMPlanner
from ddpwm.planning.config import EvalConfig


def callback(**eval_settings) -> MPCEvalCallback:
    """The callback with conf/eval/default.yaml's settings, as the training config sets them, and ``eval_settings``."""
    settings = {"episodes": 5, "step_budget": 50, "alpha": 1.0, **eval_settings}
    every = settings.pop("every_n_epochs", 10)
    return MPCEvalCallback(eval=EvalConfig.default(**settings), planner=CEMPlanner(), every_n_epochs=every)


def test_callback_logs_success_rate_and_video(smoke_dense_run):
    cfg, metrics = smoke_dense_run
    out = Path(cfg.paths.output_dir)
    rows = []
    for f in out.rglob("metrics.csv"):
        with f.open() as fh:
            rows += list(csv.DictReader(fh))
    logged = [float(r["mpc/success_rate"]) for r in rows if r.get("mpc/success_rate")]
    assert len(logged) == 1 and 0.0 <= logged[0] <= 1.0
    assert any(float(r["mpc/episodes"]) == 2.0 for r in rows if r.get("mpc/episodes"))
    assert list(out.rglob("mpc_videos/*.mp4"))


def test_callback_disabled_or_bad_settings():
    cb = MPCEvalCallback(enabled=False)
    cb.setup(trainer=None, pl_module=None, stage="fit")  # returns before touching either
    assert not cb.active
    with pytest.raises(ValueError, match="worker"):
        MPCEvalCallback(worker="thread")
    # refused when the callback is built, not at the first evaluation after an epoch of training
    for setting, value in [("eval.step_budget", 0), ("eval.step_budget", -5), ("eval.episodes", 0),
                           ("every_n_epochs", 0), ("eval.step_budget", None), ("eval.record_videos", -1)]:
        low = 0 if setting == "eval.record_videos" else 1
        with pytest.raises(ValueError, match=rf"^callbacks.mpc_eval.{setting}={value} is invalid: "
                                             rf"callbacks.mpc_eval.{setting} must be an integer >= {low}$"):
            callback(**{setting.removeprefix("eval."): value})
    with pytest.raises(ValueError, match="needs eval"):
        MPCEvalCallback()


def test_frame_grid():
    frames = np.arange(10)[:, None, None, None] * np.ones((10, 4, 4, 3), np.uint8)
    grid = _frame_grid(frames, columns=4)
    assert grid.shape == (4, 16, 3) and grid[0, 0, 0] == 0 and grid[0, -1, 0] == 9


@pytest.mark.slow
def test_callback_in_spawned_worker(tmp_path):
    """worker=spawn: the episodes run in a separate process with a CPU copy of the model."""
    import train
    from conftest import SMOKE_MPC, compose

    cfg = compose("train", ["stage=dense", "debug=smoke", f"paths.output_root={tmp_path}", "trainer.max_epochs=1",
                            "trainer.limit_train_batches=1", "trainer.limit_val_batches=1", *SMOKE_MPC,
                            "callbacks.mpc_eval.worker=spawn"])
    train.train(cfg)
    rows = []
    for f in Path(cfg.paths.output_dir).rglob("metrics.csv"):
        with f.open() as fh:
            rows += list(csv.DictReader(fh))
    assert [r for r in rows if r.get("mpc/success_rate")]


def test_video_to_tensorboard_without_moviepy_is_an_image_grid(tmp_path, caplog, monkeypatch):
    import importlib.util
    import types

    from lightning.pytorch.loggers import TensorBoardLogger

    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "moviepy" else real_find_spec(name, *a))
    tb = TensorBoardLogger(save_dir=str(tmp_path), name="tb", version="")
    trainer = types.SimpleNamespace(loggers=[tb], global_step=3, current_epoch=0)
    frames = np.zeros((6, 8, 16, 3), np.uint8)
    with caplog.at_level("WARNING", logger="ddpwm.callbacks.mpc_eval"):
        callback()._log_video(trainer, frames, "mpc/episode_000")
    tb.experiment.flush()
    assert "moviepy is not installed" in caplog.text
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))

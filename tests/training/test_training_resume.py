"""ckpt_path=last continues an interrupted stage in the same run folder and the same logger runs."""

import csv

import pytest
import torch

from ddpwm import checkpoints as ck
from ddpwm.utils.instantiators import MLFLOW_RUN_ID_FILE


@pytest.mark.parametrize(
    "loggers",
    [
        "[csv,tensorboard]",
        # a fresh MLflow SQLite store costs ~15 s of schema migrations here: in the slow set
        pytest.param("many", marks=pytest.mark.slow),
    ],
)
def test_resume_continues_the_same_run(cfg_train, train_script, tmp_path, loggers):
    # an "interrupted" run: one epoch of three
    cfg, _ = cfg_train("stage=localizer", f"logger={loggers}", "trainer.max_epochs=1")
    train_script.train(cfg)
    stage_dir = tmp_path / "smoke" / "localizer"
    last = stage_dir / "checkpoints" / "last.ckpt"
    first = torch.load(last, weights_only=True)
    assert first["epoch"] == 0 and first["global_step"] == 4
    mlflow_used = loggers == "many"
    run_id = (stage_dir / MLFLOW_RUN_ID_FILE).read_text() if mlflow_used else None

    cfg, _ = cfg_train("stage=localizer", f"logger={loggers}", "trainer.max_epochs=3", "ckpt_path=last")
    metrics = train_script.train(cfg)
    resumed = torch.load(last, weights_only=True)
    assert resumed["epoch"] == 2 and resumed["global_step"] == 12  # continued, not restarted
    assert "val/loss" in metrics
    # the same CSV file holds the epochs of both runs, with steps that go on
    with open(stage_dir / "csv" / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    val_epochs = [int(r["epoch"]) for r in rows if r.get("val/loss")]
    assert val_epochs == [0, 1, 2]
    steps = [int(r["step"]) for r in rows if r.get("train/loss_step")]
    assert steps == sorted(steps) and steps[-1] == 11
    # the same TensorBoard run folder (one events file per process) and the same MLflow run
    assert len(list((stage_dir / "tensorboard").glob("events.out.tfevents.*"))) == 2
    if mlflow_used:
        import mlflow

        assert (stage_dir / MLFLOW_RUN_ID_FILE).read_text() == run_id
        client = mlflow.tracking.MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
        assert sorted(m.step for m in client.get_metric_history(run_id, "val/loss")) == [3, 7, 11]
        assert client.get_run(run_id).data.params["resume.trainer/max_epochs"] == "3"
    # the resumed checkpoint still describes itself
    assert ck.read_checkpoint(last)["hyper_parameters"]["stage"] == "localizer"


def test_resume_without_a_checkpoint_fails_clearly(cfg_train, train_script, tmp_path):
    cfg, _ = cfg_train("stage=localizer", "ckpt_path=last")
    try:
        train_script.train(cfg)
    except FileNotFoundError as e:
        assert "last.ckpt" in str(e) and str(tmp_path) in str(e)
    else:
        raise AssertionError("ckpt_path=last without a checkpoint must fail")

"""Loggers that continue a resumed run in place, without the rows an interrupted run logged past its checkpoint.

Lightning's ``CSVLogger`` deletes an existing ``metrics.csv`` when it opens its folder, so ``ckpt_path=last``
would lose the interrupted run's rows. ``ResumableCSVLogger`` appends to it instead (widening the header when
new metrics appear), so one stage folder holds one continuous metrics file.

A run killed between two checkpoints has logged steps that the resumed run will log again. ``rewind_loggers``
cuts every logger back to the checkpoint's progress (``ddpwm.training.checkpointing.checkpoint_progress``) before
training resumes: the CSV rows past it are dropped, TensorBoard purges the events past it when the writer opens
(``purge_step``), and the MLflow metric points past it are deleted from a SQL tracking store.
"""

from __future__ import annotations

import csv
import io
import logging
from pathlib import Path
from typing import Any, Mapping

from lightning.fabric.loggers.logger import rank_zero_experiment
from lightning.pytorch.loggers import CSVLogger
from lightning.pytorch.loggers.csv_logs import ExperimentWriter

from ddpwm.utils.io import write_text_atomic

log = logging.getLogger(__name__)


class _AppendingWriter(ExperimentWriter):
    def _check_log_dir_exists(self) -> None:
        # keep an existing metrics file and start from its columns (instead of deleting it)
        if self._fs.isfile(self.metrics_file_path):
            with self._fs.open(self.metrics_file_path, "r", newline="") as f:
                self.metrics_keys = sorted(next(csv.reader(f), []))


class ResumableCSVLogger(CSVLogger):
    """``CSVLogger`` that appends to the ``metrics.csv`` of its folder (same arguments)."""

    @property
    @rank_zero_experiment
    def experiment(self) -> ExperimentWriter:
        if self._experiment is None:
            self._fs.makedirs(self.root_dir, exist_ok=True)
            self._experiment = _AppendingWriter(log_dir=self.log_dir)
        return self._experiment


def _number(value: Any) -> float | None:
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


def keep_row(epoch: float | None, step: float | None, progress: Mapping[str, Any]) -> bool:
    """Whether a point logged at (epoch, step) belongs to the state a checkpoint with ``progress`` holds.

    Lightning logs the batch that brings the global step to S at step S - 1, and an epoch's end-of-epoch and
    validation points at the step of its last batch; so a checkpoint at step S holds the points logged before
    step S, and for a complete epoch E also every point of epoch E.
    """
    E, S = int(progress["epoch"]), int(progress["global_step"])
    if step is None:
        return epoch is None or epoch <= E
    if epoch is not None and epoch != E:
        return epoch < E
    return step < S or (epoch == E and bool(progress.get("epoch_complete")))


def rewind_csv(path: str | Path, progress: Mapping[str, Any]) -> int:
    """Drop the rows of ``metrics.csv`` past ``progress`` (atomically); returns how many were dropped."""
    path = Path(path)
    if not path.is_file():
        return 0
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
        f.seek(0)
        header = next(csv.reader(f), [])
    kept = [r for r in rows if keep_row(_number(r.get("epoch")), _number(r.get("step")), progress)]
    if len(kept) == len(rows):
        return 0
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=header, lineterminator="\n")
    writer.writeheader()
    writer.writerows(kept)
    write_text_atomic(path, buf.getvalue())
    return len(rows) - len(kept)


def rewind_mlflow(logger, progress: Mapping[str, Any]) -> int:
    """Delete the metric points of the logger's MLflow run past ``progress`` (SQL tracking stores); returns how
    many were deleted. Other stores cannot delete points: a warning says so and nothing is changed."""
    try:
        from mlflow.store.tracking.dbmodels.models import SqlLatestMetric, SqlMetric
        from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore
    except ImportError:  # pragma: no cover - mlflow is a dependency
        return 0
    store = logger.experiment._tracking_client.store
    if not isinstance(store, SqlAlchemyStore):
        log.warning("MLflow store %s cannot delete metric points: the interrupted run's points past step %s stay "
                    "in run %s", type(store).__name__, progress["global_step"], logger.run_id)
        return 0
    run_id = logger.run_id
    try:  # MLflow 3 opens read-only sessions unless told otherwise; older versions take no argument
        session_maker = store.ManagedSessionMaker(read_only=False)
    except TypeError:
        session_maker = store.ManagedSessionMaker()
    with session_maker as session:
        points = session.query(SqlMetric).filter(SqlMetric.run_uuid == run_id).all()
        epochs = {}  # MLflow has no epoch per point: Lightning logs "epoch" as a metric at the same step
        for p in points:
            if p.key == "epoch":
                epochs[p.step] = p.value
        dropped = [p for p in points if not keep_row(epochs.get(p.step), p.step, progress) and p.key != "epoch"]
        dropped += [p for p in points if p.key == "epoch" and not keep_row(p.value, p.step, progress)]
        for p in dropped:
            session.delete(p)
        session.flush()
        for latest in session.query(SqlLatestMetric).filter(SqlLatestMetric.run_uuid == run_id).all():
            rest = [p for p in points if p.key == latest.key and p not in dropped]
            if not rest:
                session.delete(latest)
                continue
            best = max(rest, key=lambda p: (p.step, p.timestamp, p.value))
            latest.value, latest.step, latest.timestamp, latest.is_nan = best.value, best.step, best.timestamp, best.is_nan
    return len(dropped)


def rewind_loggers(loggers, progress: Mapping[str, Any]) -> None:
    """Cut each of ``loggers`` back to a checkpoint's ``progress`` (see the module docstring)."""
    from lightning.pytorch.loggers import MLFlowLogger, TensorBoardLogger

    for logger in loggers:
        if isinstance(logger, CSVLogger):
            n = rewind_csv(Path(logger.log_dir) / ExperimentWriter.NAME_METRICS_FILE, progress)
        elif isinstance(logger, TensorBoardLogger):
            # the SummaryWriter drops every event at or after purge_step of the files it continues
            logger._kwargs["purge_step"] = int(progress["global_step"])
            n = None
        elif isinstance(logger, MLFlowLogger):
            n = rewind_mlflow(logger, progress)
        else:
            n = None
        if n:
            log.info("%s: dropped %d points logged after the checkpoint (epoch %s, step %s)", type(logger).__name__,
                     n, progress["epoch"], progress["global_step"])

"""Instantiate the Lightning callbacks and loggers of a Hydra config group (each entry a ``_target_`` node)."""

from __future__ import annotations

import logging
from pathlib import Path

import hydra
from lightning.pytorch import Callback
from lightning.pytorch.loggers import Logger, MLFlowLogger
from omegaconf import DictConfig, open_dict

from ddpwm.utils.io import write_text_atomic

log = logging.getLogger(__name__)

#: file in a stage folder that remembers the MLflow run, so a resumed stage logs into the same run
MLFLOW_RUN_ID_FILE = "mlflow_run_id"


def _nodes(group: DictConfig | None, what: str):
    if not group:
        return
    if not isinstance(group, DictConfig):
        raise TypeError(f"{what} config must be a mapping of name -> {{_target_: ...}}, got {type(group).__name__}")
    for name, node in group.items():
        if isinstance(node, DictConfig) and "_target_" in node:
            yield name, node
        elif node is not None:
            raise ValueError(f"{what}.{name}: expected a node with a _target_, got {node!r}")


def instantiate_callbacks(callbacks_cfg: DictConfig | None) -> list[Callback]:
    """One callback per ``_target_`` node of ``callbacks_cfg`` (the ``callbacks`` group)."""
    callbacks = []
    for name, node in _nodes(callbacks_cfg, "callbacks"):
        log.info("Instantiating callback %s <%s>", name, node._target_)
        callbacks.append(hydra.utils.instantiate(node))
    return callbacks


def instantiate_loggers(logger_cfg: DictConfig | None, output_dir: str | Path, resume: bool) -> list[Logger]:
    """One logger per ``_target_`` node of ``logger_cfg``.

    With ``resume`` the MLflow logger reattaches to the run id saved in ``output_dir`` by the interrupted run,
    so metrics continue in the same run (TensorBoard and CSV continue by writing into the same folder).
    """
    loggers = []
    run_id_file = Path(output_dir) / MLFLOW_RUN_ID_FILE
    for name, node in _nodes(logger_cfg, "logger"):
        target = str(node._target_)
        if target.endswith("MLFlowLogger") and resume and run_id_file.is_file():
            node = node.copy()
            with open_dict(node):
                node.run_id = run_id_file.read_text().strip()
            log.info("Resuming MLflow run %s", node.run_id)
        log.info("Instantiating logger %s <%s>", name, target)
        logger = hydra.utils.instantiate(node)
        if isinstance(logger, MLFlowLogger):
            write_text_atomic(run_id_file, str(logger.run_id))
        loggers.append(logger)
    return loggers

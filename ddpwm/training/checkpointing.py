"""Checkpoints a long run can rely on: ``last.ckpt`` is always the newest state, and no file is ever half-written.

Lightning's ``ModelCheckpoint(save_last=True)`` writes ``last.ckpt`` only when it also writes a top-k checkpoint,
so after an epoch that did not improve the monitored metric ``last.ckpt`` is stale, and the final weights of a
run may be saved nowhere. ``StageCheckpoint`` fixes that and adds what interrupted runs need:

- ``last.ckpt`` at the end of every epoch (after validation), whatever the top-k ranking;
- SIGTERM or SIGINT (Ctrl-C): the trainer finishes the batch in progress, ``last.ckpt`` is written with that
  exact state and the run raises :class:`TrainingInterrupted` (``train.py`` exits with 128 + the signal number);
  a second Ctrl-C interrupts at once, as usual;
- every checkpoint records ``ddpwm_progress`` (epoch, global step, whether the epoch was complete), so a resume
  can cut the loggers back to what the checkpoint holds (:mod:`ddpwm.utils.loggers`).

``AtomicCheckpointIO`` writes each checkpoint to a hidden temp file beside its target, fsyncs it and renames it
into place (:func:`ddpwm.utils.io.atomic_path`): a full disk or a kill during a write leaves the previous files
intact and no truncated ``*.ckpt`` among them.
"""

from __future__ import annotations

import logging
import os
import signal
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint
from lightning.pytorch.plugins.io import TorchCheckpointIO
from lightning.pytorch.utilities.exceptions import SIGTERMException

from ddpwm.utils.io import atomic_path, safe_torch_load

log = logging.getLogger(__name__)

#: key of the progress record in every checkpoint written while a StageCheckpoint is active
PROGRESS_KEY = "ddpwm_progress"


class TrainingInterrupted(RuntimeError):
    """A run stopped by SIGTERM/SIGINT after saving ``last.ckpt``; ``signum`` is the signal received."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.signum = signum


class AtomicCheckpointIO(TorchCheckpointIO):
    """``TorchCheckpointIO`` whose writes are atomic on a local file system (temp file + fsync + rename)."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options: Any | None = None) -> None:
        if storage_options is not None:
            raise TypeError(f"{type(self).__name__} takes no storage_options, got {storage_options!r}")
        with atomic_path(path) as tmp:
            torch.save(checkpoint, tmp)


def checkpoint_progress(ckpt: dict[str, Any]) -> dict[str, Any]:
    """``{"epoch", "global_step", "epoch_complete"}`` of a checkpoint (from ``ddpwm_progress``, else from
    Lightning's own fields, which cannot tell a mid-epoch checkpoint: ``epoch_complete`` is then None)."""
    if isinstance(ckpt.get(PROGRESS_KEY), dict):
        return dict(ckpt[PROGRESS_KEY])
    return {"epoch": int(ckpt.get("epoch", 0)), "global_step": int(ckpt.get("global_step", 0)),
            "epoch_complete": None}


class StageCheckpoint(ModelCheckpoint):
    """``ModelCheckpoint`` (same arguments) with a ``last.ckpt`` that is always current; see the module doc."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._last_step_written: int | None = None
        self._epoch_complete = False
        self._signal: int | None = None
        self._pending = False  # a signal received during validation, acted on when it ends
        self._active = False
        self._previous_sigint = self._previous_sigterm = None

    # -- progress record ----------------------------------------------------------------------------------
    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict) -> None:
        checkpoint[PROGRESS_KEY] = {"epoch": int(trainer.current_epoch), "global_step": int(trainer.global_step),
                                    "epoch_complete": bool(self._epoch_complete)}

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._epoch_complete = False

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        # the last batch of the epoch: what follows (validation, epoch-end saves) belongs to a complete epoch
        self._epoch_complete = trainer.fit_loop.epoch_loop.done or batch_idx + 1 >= trainer.num_training_batches
        super().on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)

    # -- last.ckpt every epoch ----------------------------------------------------------------------------
    def _save_last_checkpoint(self, trainer: L.Trainer, monitor_candidates: dict) -> None:
        super()._save_last_checkpoint(trainer, monitor_candidates)
        if self.save_last:
            self._last_step_written = trainer.global_step

    def _ensure_last(self, trainer: L.Trainer) -> None:
        if (self.save_last and not trainer.fast_dev_run and not trainer.sanity_checking
                and trainer.state.fn == "fit" and self._last_step_written != trainer.global_step):
            self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._epoch_complete = True
        super().on_train_epoch_end(trainer, pl_module)
        if self._should_save_on_train_epoch_end(trainer):
            self._ensure_last(trainer)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        super().on_train_end(trainer, pl_module)
        self._ensure_last(trainer)

    # -- SIGTERM / SIGINT ---------------------------------------------------------------------------------
    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Ctrl-C asks for the same clean stop as SIGTERM (Lightning checks the flag after each batch)."""
        self._signal, self._pending = None, False
        self._active = True

        def request_stop(signum) -> None:
            self._signal = self._signal or signum
            # a stop inside validation would skip that validation on resume: stop once it has finished
            if trainer.validating or trainer.sanity_checking:
                self._pending = True
                trainer._signal_connector.received_sigterm = False
            else:
                trainer._signal_connector.received_sigterm = True  # what Lightning checks after each batch

        def on_sigterm(signum, frame):
            if not self._active:  # after this fit: the default action
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                os.kill(os.getpid(), signal.SIGTERM)
                return
            request_stop(signum)  # runs after Lightning's own handler, which has set the flag already

        def on_sigint(signum, frame):
            if self._signal is not None or not self._active:  # a second Ctrl-C: stop now, without saving
                raise KeyboardInterrupt
            log.warning("Ctrl-C: stopping after this batch and saving last.ckpt (Ctrl-C again to stop at once)")
            request_stop(signum)

        if _main_thread():
            self._previous_sigint = signal.signal(signal.SIGINT, on_sigint)
            self._previous_sigterm = signal.signal(signal.SIGTERM, on_sigterm)

    def on_validation_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        # a stop asked for just before validation also waits for its end
        if trainer.received_sigterm and self._signal is not None:
            self._pending = True
            trainer._signal_connector.received_sigterm = False

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        super().on_validation_end(trainer, pl_module)
        if not self._should_save_on_train_epoch_end(trainer) and self._epoch_complete:
            self._ensure_last(trainer)
        if self._pending:
            self._pending = False
            trainer._signal_connector.received_sigterm = True

    def teardown(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        self._active = False
        if _main_thread() and self._previous_sigint is not None:
            signal.signal(signal.SIGINT, self._previous_sigint)
            signal.signal(signal.SIGTERM, self._previous_sigterm)
            self._previous_sigint = None

    def on_exception(self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException) -> None:
        if not isinstance(exception, SIGTERMException) or trainer.sanity_checking:
            return super().on_exception(trainer, pl_module, exception)
        signum = self._signal or signal.SIGTERM
        if self.save_last and self._last_step_written != trainer.global_step and trainer.global_step > 0:
            self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))
        last = Path(self.dirpath) / f"{self.CHECKPOINT_NAME_LAST}{self.FILE_EXTENSION}"
        self.interrupted = TrainingInterrupted(
            f"stopped by {signal.Signals(signum).name} in epoch {trainer.current_epoch} at step "
            f"{trainer.global_step}; {last} holds this state: resume with ckpt_path=last", signum)


class EarlyStoppingToBest(EarlyStopping):
    """Lightning's ``EarlyStopping`` (same arguments) that, when the fit ends, loads the weights of the best
    checkpoint (``trainer.checkpoint_callback.best_model_path``) into the module: the model a finished fit leaves
    in memory is the best one, not the last. ``last.ckpt`` keeps the last state (it is what a resume needs), and
    the next stage and the planner read the best checkpoint through ``ddpwm.checkpoints.best_checkpoint``.
    ``best_path`` is the checkpoint restored (None when there was none: then the last weights stay).
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.best_path: str | None = None

    def on_fit_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        # on_fit_end comes after every on_train_end, so last.ckpt was written with the last weights already
        best = getattr(trainer.checkpoint_callback, "best_model_path", "") or ""
        if trainer.interrupted or not best or not Path(best).is_file():
            return
        state = safe_torch_load(best, what="best checkpoint")["state_dict"]
        pl_module.load_state_dict(state)
        self.best_path = best
        # Lightning leaves stopped_epoch at 0 unless the patience ran out
        why = (f"stopped early at epoch {self.stopped_epoch}" if self.stopped_epoch
               else f"ran to its limit ({trainer.current_epoch} epochs)")
        log.info("Early stopping: %s; restored the best weights from %s", why, best)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread() and os.name == "posix"

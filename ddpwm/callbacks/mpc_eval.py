"""Scheduled closed-loop evaluation during training: every N epochs, K seeded MPC episodes with the model
being trained; logs the success rate (or Chamfer distance) and a video to the configured loggers.

Only stages whose model can plan evaluate: ``lrm`` (DDP-WM), ``primary`` (naive sparse: evaluated with its
background copied, i.e. without the not-yet-trained LRM) and ``dense``. With ``enabled=false``, or on a stage
that cannot plan, the callback does nothing at all. The env runs in the training process (``worker: main``) or
in one spawned worker process kept for the whole fit (``worker: spawn``; e.g. to keep Taichi out of it).
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import tempfile
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Mapping

import lightning as L
import numpy as np
import torch
from lightning.pytorch.loggers import MLFlowLogger, TensorBoardLogger

from ddpwm.checkpoints import PLANNABLE
from ddpwm.planning.config import EvalConfig, check_count
from ddpwm.planning.evaluator import MPCEvaluator
from ddpwm.planning.video import write_video

log = logging.getLogger(__name__)
WORKERS = ("main", "spawn")


def _evaluate(model: Any, evaluator_kwargs: dict[str, Any], episodes: int) -> dict[str, Any]:
    """Run the evaluation (in this process or a spawned worker); returns metrics, records and video frames."""
    evaluator = MPCEvaluator(**evaluator_kwargs)
    out = evaluator.run(model, out_dir=None, episodes=episodes)
    return {k: out[k] for k in ("metrics", "episodes", "video_frames")}


class MPCEvalCallback(L.Callback):
    """Every ``every_n_epochs`` epochs, ``eval.episodes`` seeded closed-loop MPC episodes with the model in training.

    Args:
        eval: the evaluation's settings (``EvalConfig``, ddpwm/conf/eval/default.yaml as ``callbacks.mpc_eval.eval``):
            as plan.py, but ``episodes``, ``step_budget`` (env steps) and ``alpha`` must be set (0 or null raise
            ``ValueError`` here); ``record_videos`` episodes are recorded, the first is logged as a video (or as
            an image grid, see below).
        planner: a ``CEMPlanner``/``GradientPlanner`` (ddpwm/conf/planner/cem.yaml, smaller).
        every_n_epochs: evaluation period (after the train epoch's validation).
        env_kwargs: passed to the task (e.g. ``image_size``); the task itself is the one the model was trained on.
        worker: "main" or "spawn".
        enabled: false -> the callback is inert (``eval`` and ``planner`` may then be left out).

    TensorBoard's ``add_video`` needs moviepy; without it the video is logged as an image grid of frames
    (a warning says so). MLflow gets the mp4 as an artifact; other loggers (CSV) get it in their log_dir.
    """

    def __init__(
        self,
        eval: EvalConfig | None = None,
        planner: Any | None = None,
        every_n_epochs: int = 10,
        env_kwargs: Mapping[str, Any] | None = None,
        worker: str = "main",
        enabled: bool = True,
    ) -> None:
        super().__init__()
        if worker not in WORKERS:
            raise ValueError(f"mpc_eval.worker must be one of {WORKERS}, got {worker!r}")
        # checked here, not at the first evaluation after an epoch of training; null has no meaning here
        self.every_n_epochs = check_count("callbacks.mpc_eval.every_n_epochs", every_n_epochs)
        if enabled and (eval is None or planner is None):
            raise ValueError("callbacks.mpc_eval needs eval (an EvalConfig) and planner when enabled")
        self.eval_cfg = eval.checked("callbacks.mpc_eval.eval.") if eval is not None else None
        self.planner = planner
        self.env_kwargs = dict(env_kwargs or {})
        self.worker = worker
        self.enabled = enabled
        self.active = False
        self.last_metrics: dict[str, float] | None = None
        self._pool: ProcessPoolExecutor | None = None
        self._warned_moviepy = False

    # ---------------------------------------------------------------- lifecycle
    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if not self.enabled or stage != "fit":
            return
        model_stage = pl_module.hparams.get("stage")
        if model_stage not in PLANNABLE:
            log.info("mpc_eval: stage %r cannot plan; closed-loop evaluation is off for this run", model_stage)
            return
        self.active = True
        if self.worker == "spawn" and trainer.is_global_zero:
            self._pool = ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn"))

    def teardown(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not self.active or (trainer.current_epoch + 1) % self.every_n_epochs != 0 or trainer.sanity_checking:
            return
        if trainer.is_global_zero:
            self.evaluate(trainer, pl_module)
        trainer.strategy.barrier("mpc_eval")

    # ---------------------------------------------------------------- evaluation
    def evaluator_kwargs(self, pl_module: L.LightningModule, device: torch.device | str) -> dict[str, Any]:
        settings = pl_module.settings
        stats = pl_module.hparams.get("stats")
        if not stats:
            raise ValueError("mpc_eval: the module has no normalisation stats (hparams.stats is set from the datamodule)")
        return dict(env_id=settings["env_id"], planner=self.planner, stats=stats, frameskip=int(settings["frameskip"]),
                    config=self.eval_cfg, env_kwargs=self.env_kwargs, device=device)

    @contextlib.contextmanager
    def _planning_model(self, pl_module: L.LightningModule):
        """The module's world model with its frozen encoder attached (``WorldModel.attach_encoder``); the
        primary stage plans as naive sparse (no LRM). Everything is put back afterwards, the train/eval modes
        of the module's parts included."""
        model = pl_module.model
        naive = pl_module.hparams["stage"] == "primary" and getattr(model, "lrm", None) is not None
        lrm = model.lrm if naive else None
        attach = getattr(model, "encoder", None) is None
        was_training = pl_module.training
        if naive:
            model.lrm = None
        if attach:
            model.attach_encoder(pl_module.encoder_module)
        try:
            yield model
        finally:
            if attach:
                del model.encoder  # back to the plain ``encoder = None`` of a model without one
                model.encoder = None
            if naive:
                model.lrm = lrm
            pl_module.train(was_training)  # frozen parts back in eval mode (StageModule.train)

    def evaluate(self, trainer: L.Trainer, pl_module: L.LightningModule) -> dict[str, float]:
        """Run the episodes now and log them; returns the metrics."""
        episodes = self.eval_cfg.episodes
        with self._planning_model(pl_module) as model:
            if self._pool is not None:
                import copy

                cpu_model = copy.deepcopy(model).cpu()  # the attached encoder comes along
                out = self._pool.submit(_evaluate, cpu_model, self.evaluator_kwargs(pl_module, "cpu"), episodes).result()
            else:
                out = _evaluate(model, self.evaluator_kwargs(pl_module, pl_module.device), episodes)
        metrics = {f"mpc/{k}": float(v) for k, v in out["metrics"].items()}
        for lg in trainer.loggers:
            lg.log_metrics(metrics, step=trainer.global_step)
        self.last_metrics = metrics
        primary = "mpc/chamfer_mean" if "mpc/chamfer_mean" in metrics else "mpc/success_rate"
        log.info("mpc_eval epoch %d: %s = %.4f over %d episodes (step budget %d)", trainer.current_epoch, primary,
                 metrics[primary], episodes, self.eval_cfg.step_budget)
        frames = out["video_frames"]
        if frames:
            first = min(frames)
            self._log_video(trainer, np.stack(frames[first]), f"mpc/episode_{first:03d}")
        return metrics

    def _log_video(self, trainer: L.Trainer, frames: np.ndarray, tag: str) -> None:
        """frames (T, H, W, 3) uint8 -> each configured logger."""
        step, fps = trainer.global_step, self.eval_cfg.video_fps
        name = f"{tag.replace('/', '_')}_epoch{trainer.current_epoch:03d}.mp4"
        for lg in trainer.loggers:
            if isinstance(lg, TensorBoardLogger):
                if importlib.util.find_spec("moviepy") is not None:
                    video = torch.from_numpy(frames).permute(0, 3, 1, 2)[None]  # (1, T, 3, H, W)
                    lg.experiment.add_video(tag, video, step, fps=fps)
                else:
                    if not self._warned_moviepy:
                        log.warning("mpc_eval: moviepy is not installed, so TensorBoard gets the episode as an image "
                                    "grid of frames instead of a video (pip install moviepy for add_video)")
                        self._warned_moviepy = True
                    lg.experiment.add_image(tag, _frame_grid(frames), step, dataformats="HWC")
            elif isinstance(lg, MLFlowLogger):
                with tempfile.TemporaryDirectory() as tmp:
                    path = write_video(Path(tmp) / name, list(frames), fps)
                    lg.experiment.log_artifact(lg.run_id, str(path), artifact_path="mpc_videos")
            elif getattr(lg, "log_dir", None):
                write_video(Path(lg.log_dir) / "mpc_videos" / name, list(frames), fps)


def _frame_grid(frames: np.ndarray, columns: int = 8) -> np.ndarray:
    """Up to ``columns`` frames evenly spaced over the episode, side by side: (H, columns * W, 3)."""
    idx = np.unique(np.linspace(0, len(frames) - 1, num=min(columns, len(frames))).round().astype(int))
    return np.concatenate([frames[i] for i in idx], axis=1)


__all__ = ["MPCEvalCallback"]

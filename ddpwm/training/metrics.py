"""Metrics of the DDP-WM stages (torchmetrics): the changed-patch mask against the ground-truth labels."""

from __future__ import annotations

import torch
from torchmetrics import MetricCollection
from torchmetrics.classification import BinaryF1Score, BinaryJaccardIndex, BinaryPrecision, BinaryRecall


def mask_metrics(prefix: str) -> MetricCollection:
    """IoU / precision / recall / F1 of predicted vs labelled changed patches, accumulated over an epoch."""
    return MetricCollection(
        {
            "mask_iou": BinaryJaccardIndex(),
            "mask_precision": BinaryPrecision(),
            "mask_recall": BinaryRecall(),
            "mask_f1": BinaryF1Score(),
        },
        prefix=prefix,
    )


def masked_mse(pred: torch.Tensor, target: torch.Tensor, where: torch.Tensor) -> torch.Tensor:
    """Mean over the selected tokens and their channels: pred/target (B, L, C), where (B, L) bool.

    Zero (still attached to the graph) when nothing is selected, so a batch without foreground trains nothing
    rather than producing NaN.
    """
    w = where.unsqueeze(-1).to(pred.dtype)  # (B, L, 1)
    sq = (pred - target).pow(2) * w
    return sq.sum() / (w.sum() * pred.shape[-1]).clamp_min(1.0)


def check_proprio_weight(weight: float) -> float:
    """``module.proprio_weight`` as a float if it is >= 0, else a clear error."""
    if not float(weight) >= 0.0:
        raise ValueError(f"module.proprio_weight must be >= 0, got {weight!r}")
    return float(weight)


def check_rollout_steps(steps: int) -> int:
    """``module.rollout_steps`` if it is an integer >= 1, else a clear error."""
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"module.rollout_steps must be an integer >= 1, got {steps!r}")
    return steps


def zscored_proprio_mse(proprio_encoder: torch.nn.Module, pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """MSE between predicted and true proprio embeddings (..., Dp), both mapped back to z-scored proprio by the
    embedding's least-squares inverse (``StepEmbedding.invert``): 1 is the error of predicting the mean, whatever
    scale training gave the embedding."""
    return torch.nn.functional.mse_loss(proprio_encoder.invert(pred), proprio_encoder.invert(true))

"""How sparse a sparse world model's predictions were over an evaluation: the patches its localizer flagged per
predicted frame (the ``k`` of the planning records) and the adaptive size k = max(k_min, max over the batch) its
primary predictor ran at.

Counted by forward hooks on ``model.localizer`` and ``model.primary`` while a :class:`SparsityMeter` is open, so
the models' code and the planner's hot path are untouched: the localizer hook adds one threshold and sum over its
(B, N, 4) logits per model step (about 0.1 % of a step at the CPU scale, docs/reproduction.md), the primary hook
reads two shapes. Counts stay on the model's device until :meth:`summary`. A model without a localizer (dense,
the simulator of ``ddpwm.analysis.oracle_plan``) gives ``None``.
"""

from __future__ import annotations

from typing import Any

import torch


class SparsityMeter:
    """``with SparsityMeter(model) as meter: ...`` then ``meter.summary()``.

    ``summary()`` -> ``{"changed_mean": mean flagged patches per predicted frame, "k_mean": mean adaptive size
    per predicted frame (each frame counted with the k of the batch it was predicted in), "predictions": frames
    predicted}``; both means are None when the model has no localizer or predicted nothing.
    """

    def __init__(self, model: Any) -> None:
        self.model = model
        self.active = isinstance(getattr(model, "localizer", None), torch.nn.Module) and isinstance(
            getattr(model, "primary", None), torch.nn.Module) and hasattr(model, "mask")
        self._handles: list[Any] = []
        self._changed: torch.Tensor | int = 0  # flagged patches, summed over predicted frames
        self._frames = 0  # frames the localizer ran on
        self._k_frames = 0  # sum over primary calls of k x rows
        self._k_rows = 0

    def _on_localizer(self, module, args, logits: torch.Tensor) -> None:
        self._changed = self._changed + self.model.mask(logits).sum()
        self._frames += logits.shape[0]

    def _on_primary(self, module, args) -> None:
        idx = args[1]  # PrimaryPredictor.forward(fused, idx (B, k), is_fg (B, k))
        self._k_frames += idx.shape[0] * idx.shape[1]
        self._k_rows += idx.shape[0]

    def __enter__(self) -> "SparsityMeter":
        if self.active:
            self._handles = [self.model.localizer.register_forward_hook(self._on_localizer),
                             self.model.primary.register_forward_pre_hook(self._on_primary)]
        return self

    def __exit__(self, *exc) -> None:
        for h in self._handles:
            h.remove()
        self._handles = []

    def state_dict(self) -> dict[str, float | int]:
        """The counts so far (JSON-able): a resumed evaluation (``ddpwm.planning.progress``) restores them."""
        return {"changed": float(self._changed), "frames": self._frames, "k_frames": self._k_frames,
                "k_rows": self._k_rows}

    def load_state_dict(self, state: dict[str, float | int]) -> None:
        """Add the counts of ``state_dict()`` (of the interrupted part of the same evaluation) to these."""
        self._changed = self._changed + float(state["changed"])
        self._frames += int(state["frames"])
        self._k_frames += int(state["k_frames"])
        self._k_rows += int(state["k_rows"])

    def summary(self) -> dict[str, float | int | None]:
        changed = float(self._changed) / self._frames if self._frames else None
        k = self._k_frames / self._k_rows if self._k_rows else None
        return {"changed_mean": changed, "k_mean": k, "predictions": self._frames}

"""Z-scoring of actions and proprio with the training split's statistics (a checkpoint's ``stats``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import torch


@dataclass
class Normalizer:
    """The world model works in normalised action/proprio space; the env in raw units."""

    action_mean: np.ndarray  # (A,) per env-action dim
    action_std: np.ndarray
    proprio_mean: np.ndarray  # (P,)
    proprio_std: np.ndarray

    @classmethod
    def from_stats(cls, stats: Mapping[str, Sequence[float]]) -> "Normalizer":
        missing = [k for k in ("action_mean", "action_std", "proprio_mean", "proprio_std") if k not in stats]
        if missing:
            raise ValueError(f"normalisation stats lack {missing} (have {sorted(stats)})")
        return cls(*(np.asarray(stats[k], dtype=np.float64) for k in ("action_mean", "action_std", "proprio_mean", "proprio_std")))

    def proprio(self, p: np.ndarray) -> np.ndarray:
        return ((np.asarray(p, dtype=np.float64) - self.proprio_mean) / self.proprio_std).astype(np.float32)

    def model_action(self, env_actions: np.ndarray) -> np.ndarray:
        """Env actions (frameskip, A) -> one normalised model-step action (frameskip * A,)."""
        return ((np.asarray(env_actions, dtype=np.float64) - self.action_mean) / self.action_std).reshape(-1).astype(np.float32)

    def env_actions(self, a: torch.Tensor | np.ndarray, frameskip: int) -> np.ndarray:
        """Normalised model-step actions (..., frameskip * A) -> env actions (..., frameskip, A), de-normalised."""
        a = np.asarray(a.detach().cpu() if isinstance(a, torch.Tensor) else a, dtype=np.float64)
        A = self.action_mean.shape[0]
        a = a.reshape(*a.shape[:-1], frameskip, A)
        return a * self.action_std + self.action_mean

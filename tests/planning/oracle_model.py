"""The true simulator as a "world model": tests the MPC loop itself, independently of any learned model.

A thin test wrapper of ``ddpwm.analysis.oracle_plan.SimulatorWorldModel`` with the state cost (the position as a
single "visual token", so ``goal_cost`` becomes a state MSE), which also counts its rollout calls and checks the
history actions the MPC passes when it observes more than one frame.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from ddpwm.analysis.oracle_plan import SimulatorWorldModel


class OracleWorldModel(SimulatorWorldModel):
    kind = "oracle"

    def __init__(self, env_id: str, stats: dict, frameskip: int, state_of: Callable[[np.ndarray], np.ndarray],
                 env_kwargs: dict | None = None, num_hist: int = 1, token_dims: tuple[int, ...] = (0, 1)):
        if tuple(token_dims) != (0, 1):
            raise ValueError("the state cost scores the position, state dims (0, 1)")
        super().__init__(env_id, dict(env_kwargs or {}), stats, frameskip, encoder=None, cost="state")
        self.state_of = state_of  # the test's own reconstruction of the state from proprio
        self.num_hist = num_hist
        self.rollout_calls = 0
        self.hist_shapes: list[tuple[int, ...]] = []
        self.rows = 0

    def rollout(self, z0: dict, actions: torch.Tensor, hist_actions: torch.Tensor | None = None) -> dict:
        self.rollout_calls += 1
        self.rows += actions.shape[0]
        if z0["state"].shape[1] > 1:  # the MPC passes the actions executed between its observed frames
            assert hist_actions is not None and hist_actions.shape == (actions.shape[0], z0["state"].shape[1] - 1,
                                                                       self.action_dim)
            self.hist_shapes.append(tuple(hist_actions.shape))
        return super().rollout(z0, actions, hist_actions)

"""The true simulator as a "world model": tests the MPC loop itself, independently of any learned model.

``encode`` turns an observation into the simulator state (for Wall with its fixed layout the proprio plus the
layout is the full state, for PointMaze the proprio is the state) and stores the task-relevant part of it
(``token_dims``, e.g. the position) as a single "visual token", so ``goal_cost`` becomes a state MSE; ``rollout``
places an env copy in each row's state and steps it with the de-normalised, clipped actions.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from ddpwm.planning.mpc import Normalizer, make_env


class OracleWorldModel:
    kind = "oracle"

    def __init__(self, env_id: str, stats: dict, frameskip: int, state_of: Callable[[np.ndarray], np.ndarray],
                 env_kwargs: dict | None = None, num_hist: int = 1, token_dims: tuple[int, ...] = (0, 1)):
        self.env = make_env(env_id, env_kwargs)
        # the oracle never looks at images: skip rendering in its own env copy (dynamics are untouched)
        self.env.observation = lambda: None
        self.norm = Normalizer.from_stats(stats)
        self.frameskip = frameskip
        self.state_of = state_of
        self.action_dim = frameskip * self.env.action_dim
        self.proprio_dim = self.env.proprio_dim
        self.num_hist = num_hist
        self.token_dims = list(token_dims)
        self.rollout_calls = 0
        self.hist_shapes: list[tuple[int, ...]] = []
        self.rows = 0

    def encode(self, visual: torch.Tensor, proprio: torch.Tensor) -> dict:
        raw = proprio.double().numpy() * self.norm.proprio_std + self.norm.proprio_mean  # (B, T, P)
        states = np.apply_along_axis(self.state_of, -1, raw)  # (B, T, state_dim)
        states = torch.as_tensor(states, dtype=torch.float64)
        return {"visual": states[..., None, self.token_dims].float(), "proprio": proprio.float(), "state": states}

    def rollout(self, z0: dict, actions: torch.Tensor, hist_actions: torch.Tensor | None = None) -> dict:
        self.rollout_calls += 1
        self.rows += actions.shape[0]
        h = z0["state"].shape[1]
        if h > 1:  # the MPC passes the actions executed between its observed frames
            assert hist_actions is not None and hist_actions.shape == (actions.shape[0], h - 1, self.action_dim)
            self.hist_shapes.append(tuple(hist_actions.shape))
        M, H, _ = actions.shape
        env_actions = np.clip(self.norm.env_actions(actions, self.frameskip), self.env.action_space.low,
                              self.env.action_space.high)  # (M, H, frameskip, A)
        start = z0["state"][:, -1].numpy()  # (M, state_dim)
        vis = np.empty((M, H, 1, len(self.token_dims)), np.float32)
        sta = np.empty((M, H, start.shape[1]), np.float64)
        pro = np.empty((M, H, self.proprio_dim), np.float32)
        for m in range(M):
            self.env.set_state(start[m])
            for t in range(H):
                for a in env_actions[m, t]:
                    self.env.step(a)
                sta[m, t] = self.env.get_state()
                vis[m, t, 0] = sta[m, t, self.token_dims]
                pro[m, t] = self.norm.proprio(self.env.proprio())
        return {"visual": torch.from_numpy(vis), "proprio": torch.from_numpy(pro), "state": torch.from_numpy(sta)}

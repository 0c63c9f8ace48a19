"""The planner's objective: every candidate action sequence rolled out by the world model, scored by
``goal_cost`` on its last predicted frame (DINO-WM's last-frame cost)."""

from __future__ import annotations

from typing import Any, Callable

import torch

from ddpwm.planning.cost import goal_cost


def chunked_rollout(
    model: Any, z0: dict[str, torch.Tensor], actions: torch.Tensor, hist: torch.Tensor | None = None,
    max_batch: int | None = None,
) -> dict[str, torch.Tensor]:
    """``model.rollout`` over (M, ...) rows in chunks of ``max_batch`` rows (all at once by default)."""
    M = actions.shape[0]
    step = max_batch or M

    def one(i: int) -> dict[str, torch.Tensor]:
        z = {k: v[i : i + step] for k, v in z0.items()}
        if hist is None:
            return model.rollout(z, actions[i : i + step])
        return model.rollout(z, actions[i : i + step], hist_actions=hist[i : i + step])

    outs = [one(i) for i in range(0, M, step)]
    return outs[0] if len(outs) == 1 else {k: torch.cat([o[k] for o in outs]) for k in outs[0]}


def rollout_cost(
    model: Any,
    z0: dict[str, torch.Tensor],
    z_goal: dict[str, torch.Tensor],
    mask: torch.Tensor | None,
    alpha: float,
    hist: torch.Tensor | None = None,
    max_batch: int | None = None,
    mask_norm: str = "masked",
) -> Callable[[torch.Tensor], torch.Tensor]:
    """The planner's objective for B problems: actions (B, S, H, Da) -> cost (B, S).

    z0 (B, h, ...) the observed context, z_goal (B, 1, ...) the goal, mask (B, N) the cost mask or None,
    hist (B, h - 1, Da) the actions between the observed frames. All B x S candidates go through one rollout
    (or chunks of ``max_batch`` rows); the cost is ``goal_cost`` on the last predicted frame (``mask_norm``: its
    normalisation of the masked error).
    """

    def cost(actions: torch.Tensor) -> torch.Tensor:
        B, S, H, Da = actions.shape
        rep = lambda t: t.repeat_interleave(S, dim=0)  # (B, ...) -> (B * S, ...), problem-major
        z = chunked_rollout(
            model, {k: rep(v) for k, v in z0.items()}, actions.reshape(B * S, H, Da),
            None if hist is None else rep(hist), max_batch,
        )
        last = {k: z[k][:, -1] for k in ("visual", "proprio")}  # (B * S, N, D), (B * S, Dp)
        goal = {k: rep(z_goal[k][:, -1]) for k in ("visual", "proprio")}
        return goal_cost(last, goal, None if mask is None else rep(mask), alpha, mask_norm).reshape(B, S)

    return cost

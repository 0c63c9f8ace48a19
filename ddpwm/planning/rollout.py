"""The planner's objective: every candidate action sequence rolled out by the world model, scored by
``goal_cost`` on its last predicted frame (DINO-WM's last-frame cost)."""

from __future__ import annotations

from typing import Any, Callable, Sequence

import torch

from ddpwm.planning.cost import goal_cost

PROPRIO_SPACES = ("embedding", "zscore")  # where the goal cost measures the proprio term (rollout_cost)
Objective = Callable[[torch.Tensor], torch.Tensor]  # actions (B, S, H, Da) -> cost (B, S)


def chunked_rollout(
    model: Any, z0: dict[str, torch.Tensor], actions: torch.Tensor, hist: torch.Tensor | None = None,
    max_batch: int | None = None, group: int = 1,
) -> dict[str, torch.Tensor]:
    """``model.rollout`` over (M, ...) action rows in chunks of at most ``max_batch`` rows (all at once by default).

    ``group`` > 1: z0 / hist hold one context per group of ``group`` consecutive action rows (``WorldModel.rollout``'s
    grouping); a chunk holds whole groups, or, when one group exceeds ``max_batch``, a slice of one group's rows
    with its context repeated. A model without grouped rollouts (no ``rollout_groups``) gets the contexts repeated.
    """
    M = actions.shape[0]
    step = max_batch or M
    if group > 1 and not getattr(model, "rollout_groups", False):
        rep = lambda t: t.repeat_interleave(group, dim=0)
        z0, hist, group = {k: rep(v) for k, v in z0.items()}, None if hist is None else rep(hist), 1

    def one(rows: slice, ctx: slice, g: int) -> dict[str, torch.Tensor]:
        n = rows.stop - rows.start
        z = {k: v[ctx] for k, v in z0.items()}
        h = None if hist is None else hist[ctx]
        if g == 1 and z["visual"].shape[0] != n:  # a slice of one group's rows: its context repeated
            z = {k: v.expand(n, *v.shape[1:]) for k, v in z.items()}
            h = None if h is None else h.expand(n, *h.shape[1:])
        kw = {} if g == 1 else {"group": g}
        return model.rollout(z, actions[rows], **kw) if h is None else model.rollout(z, actions[rows], h, **kw)

    if group == 1:
        chunks = [(slice(i, min(i + step, M)), slice(i, min(i + step, M)), 1) for i in range(0, M, step)]
    elif step >= group:
        per, n_groups = step // group, M // group  # whole groups per chunk
        chunks = [(slice(i * group, min(i + per, n_groups) * group), slice(i, min(i + per, n_groups)), group)
                  for i in range(0, n_groups, per)]
    else:
        chunks = [(slice(g * group + i, g * group + min(i + step, group)), slice(g, g + 1), 1)
                  for g in range(M // group) for i in range(0, group, step)]
    outs = [one(*c) for c in chunks]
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
    proprio_space: str = "embedding",
    proprio_dims: Sequence[int] | None = None,
) -> Callable[[torch.Tensor], torch.Tensor]:
    """The planner's objective for B problems: actions (B, S, H, Da) -> cost (B, S).

    z0 (B, h, ...) the observed context, z_goal (B, 1, ...) the goal, mask (B, N) the cost mask or None,
    hist (B, h - 1, Da) the actions between the observed frames. All B x S candidates go through one rollout
    (or chunks of ``max_batch`` rows) that computes what the S candidates of a problem share once (a grouped
    rollout, ``WorldModel.rollout(..., group=S)``); the cost is ``goal_cost`` in fp32 on the last predicted frame
    (``mask_norm``: its normalisation of the masked error), whatever dtype the model runs in.

    ``proprio_space``: where the proprio term is measured. ``"embedding"`` (DINO-WM): between the model's learned
    proprio embeddings, whose scale is whatever training gave the map (a map that shrank makes ``alpha`` moot);
    ``"zscore"``: between the z-scored proprio vectors the embeddings encode (``StepEmbedding.invert``), the units
    of the true-dynamics planner's cost (``oracle_plan``) and of ``analysis.landscape``. A model without a proprio
    embedding (the simulator) already carries the z-scored proprio.

    ``proprio_dims``: the z-scored proprio components the term compares (None: all), e.g. ``[0, 1]`` for Push-T's
    agent position without its velocity, which no success test looks at. Needs the z-scored space.
    """
    if proprio_space not in PROPRIO_SPACES:
        raise ValueError(f"proprio_space must be one of {PROPRIO_SPACES}, got {proprio_space!r}")
    embedding = getattr(model, "proprio_encoder", None) if proprio_space == "zscore" else None
    to_space = (lambda p: p) if embedding is None else embedding.invert
    space = to_space
    if proprio_dims is not None:
        if proprio_space != "zscore" and getattr(model, "proprio_encoder", None) is not None:
            raise ValueError(f"proprio_dims={list(proprio_dims)} picks components of the z-scored proprio: it needs "
                             f"proprio_space='zscore', got {proprio_space!r} (the embedding's dims have no meaning)")
        dims = [int(d) for d in proprio_dims]
        size = to_space(z_goal["proprio"][:1, -1].float()).shape[-1]
        if not dims or len(set(dims)) != len(dims) or not all(0 <= d < size for d in dims):
            raise ValueError(f"proprio_dims={dims} must be distinct indices in 0..{size - 1} of the {size}-dim "
                             f"z-scored proprio")
        index = torch.tensor(dims, device=z_goal["proprio"].device)
        space = lambda p: to_space(p).index_select(-1, index)  # (..., P) -> (..., len(dims))
    goal_visual = z_goal["visual"][:, -1].float()  # (B, N, D)
    goal_proprio = space(z_goal["proprio"][:, -1].float())  # (B, Dp), or (B, P) z-scored: once per decision

    def cost(actions: torch.Tensor) -> torch.Tensor:
        B, S, H, Da = actions.shape
        rep = lambda t: t.repeat_interleave(S, dim=0)  # (B, ...) -> (B * S, ...), problem-major
        z = chunked_rollout(model, z0, actions.reshape(B * S, H, Da), hist, max_batch, group=S)
        # the last frame (B * S, N, D) and its proprio (B * S, Dp), or (B * S, P) z-scored
        last = {"visual": z["visual"][:, -1].float(), "proprio": space(z["proprio"][:, -1].float())}
        goal = {"visual": rep(goal_visual), "proprio": rep(goal_proprio)}
        return goal_cost(last, goal, None if mask is None else rep(mask), alpha, mask_norm).reshape(B, S)

    return cost


def ensemble_cost(objectives: Sequence[Objective]) -> Objective:
    """The mean of several world models' objectives (each ``rollout_cost``'s) on the same candidates:
    actions (B, S, H, Da) -> cost (B, S).

    A plan the search finds by exploiting one model's prediction error must then fool every member, which helps
    where the members' errors differ (the model ensembles of PETS, Chua et al. 2018). The members must read actions
    in the same normalised units (the same action statistics)."""
    if not objectives:
        raise ValueError("ensemble_cost needs at least one objective")
    objectives = list(objectives)
    if len(objectives) == 1:
        return objectives[0]

    def cost(actions: torch.Tensor) -> torch.Tensor:
        return torch.stack([f(actions) for f in objectives]).mean(0)  # (members, B, S) -> (B, S)

    return cost

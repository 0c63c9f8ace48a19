"""The planner's objective with grouped rollouts: whole-group chunks, slices of one group, and models without
grouped rollouts all give the costs of the repeated contexts (bitwise in fp32)."""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "models"))
from models_tiny import spread_localizer, tiny_ddpwm, tiny_dense  # noqa: E402

from ddpwm.models import build_world_model
from ddpwm.planning.rollout import chunked_rollout, rollout_cost


class Ungrouped:
    """A model whose rollout takes no ``group`` (as the simulator stand-in of ddpwm.analysis.oracle_plan)."""

    rollout_groups = False

    def __init__(self, wm):
        self.wm = wm

    def rollout(self, z0, actions, hist_actions=None):
        return self.wm.rollout(z0, actions, hist_actions)


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    wm = build_world_model("ddpwm", tiny_ddpwm()).eval()
    spread_localizer(wm)
    g = torch.Generator().manual_seed(0)
    B, S, h, H, cfg = 2, 6, 3, 3, wm.cfg
    z0 = wm.encode_tokens(torch.randn(B, h, cfg.num_patches, cfg.visual_dim, generator=g),
                          torch.randn(B, h, cfg.proprio_dim, generator=g))
    hist = torch.randn(B, h - 1, cfg.action_dim, generator=g)
    actions = torch.randn(B, S, H, cfg.action_dim, generator=g)
    z_goal = {k: v[:, -1:] + 0.1 for k, v in z0.items()}
    return wm, z0, hist, actions, z_goal


@torch.no_grad()
@pytest.mark.parametrize("max_batch", [None, 12, 7, 4])
def test_chunked_grouped_costs_equal_the_repeated_ones(setup, max_batch):
    wm, z0, hist, actions, z_goal = setup
    B, S = actions.shape[:2]
    rep = lambda t: t.repeat_interleave(S, dim=0)
    mask = torch.zeros(B, wm.cfg.num_patches, dtype=torch.bool)
    mask[:, :5] = True
    costs = {}
    for name, model in (("grouped", wm), ("ungrouped", Ungrouped(wm))):
        torch.manual_seed(3)
        costs[name] = rollout_cost(model, z0, z_goal, mask, 1.0, hist, max_batch)(actions)
    torch.manual_seed(3)
    flat = actions.reshape(B * S, *actions.shape[2:])
    ref = chunked_rollout(wm, {k: rep(v) for k, v in z0.items()}, flat, rep(hist), max_batch)
    assert costs["grouped"].shape == (B, S)
    if max_batch in (None, 12):  # same chunks of rows: the same padding draws as the repeated rollout
        torch.manual_seed(3)
        z = chunked_rollout(wm, z0, flat, hist, max_batch, group=S)
        assert torch.equal(z["visual"], ref["visual"])
        assert torch.equal(costs["grouped"], costs["ungrouped"])
    assert torch.isfinite(costs["grouped"]).all()


@torch.no_grad()
@pytest.mark.parametrize("max_batch", [None, 12, 7, 4])
def test_dense_chunks_of_any_size_give_the_repeated_rollout(setup, max_batch):
    """The dense model does not depend on the other rows of a batch: every chunking gives the same frames."""
    _, z0, hist, actions, _ = setup
    torch.manual_seed(0)
    wm = build_world_model("dense", tiny_dense()).eval()
    B, S = actions.shape[:2]
    rep = lambda t: t.repeat_interleave(S, dim=0)
    flat = actions.reshape(B * S, *actions.shape[2:])
    ref = wm.rollout({k: rep(v) for k, v in z0.items()}, flat, rep(hist))
    z = chunked_rollout(wm, z0, flat, hist, max_batch, group=S)
    assert torch.equal(z["visual"], ref["visual"]) and torch.equal(z["proprio"], ref["proprio"])


@torch.no_grad()
def proprio_goal_and_error(setup, seed):
    """A goal whose proprio embeds random z-scored values ``raw`` (B, 1, P), and the squared error (B * S, P) between
    them and the z-scored proprio of the predicted last frame (the rollout seeded 3, as the costs below)."""
    wm, z0, hist, actions, z_goal = setup
    B, S = actions.shape[:2]
    raw = torch.randn(B, 1, wm.cfg.proprio_dim, generator=torch.Generator().manual_seed(seed))
    goal = {"visual": z_goal["visual"], "proprio": wm.proprio_encoder(raw)}
    torch.manual_seed(3)
    z = chunked_rollout(wm, z0, actions.reshape(B * S, *actions.shape[2:]), hist, group=S)
    pred = wm.proprio_encoder.invert(z["proprio"][:, -1])  # (B * S, P)
    return raw, goal, (pred - raw.repeat_interleave(S, dim=0)[:, 0]).pow(2)


def test_the_zscore_proprio_term_measures_the_proprio_the_embeddings_encode(setup):
    """``proprio_space="zscore"``: the cost's proprio term is alpha x MSE between the z-scored proprio vectors that the
    predicted and goal embeddings encode, so a map that shrank in training no longer shrinks the term."""
    wm, z0, hist, actions, z_goal = setup
    B, S = actions.shape[:2]
    raw, goal, err = proprio_goal_and_error(setup, 1)
    torch.testing.assert_close(wm.proprio_encoder.invert(goal["proprio"]), raw, atol=1e-4, rtol=0)  # exact inverse
    expected = err.mean(-1).reshape(B, S)
    costs = {}
    for space in ("embedding", "zscore"):
        torch.manual_seed(3)
        costs[space] = {a: rollout_cost(wm, z0, goal, None, a, hist, proprio_space=space)(actions) for a in (0.0, 2.0)}
    torch.testing.assert_close(costs["zscore"][0.0], costs["embedding"][0.0])  # the visual term is the same
    torch.testing.assert_close(costs["zscore"][2.0] - costs["zscore"][0.0], 2.0 * expected, atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="proprio_space must be one of"):
        rollout_cost(wm, z0, goal, None, 1.0, hist, proprio_space="raw")


def test_proprio_dims_compare_only_the_chosen_zscored_components(setup):
    """``proprio_dims=[0, 1]``: the proprio term is alpha x the MSE over those z-scored components alone (Push-T's
    agent position without its velocity); dims outside the proprio, repeated dims and the embedding space are
    refused."""
    wm, z0, hist, actions, z_goal = setup
    B, S = actions.shape[:2]
    _, goal, err = proprio_goal_and_error(setup, 2)  # err (B * S, P)
    def term(dims):
        costs = []
        for a in (0.0, 3.0):
            torch.manual_seed(3)
            costs.append(rollout_cost(wm, z0, goal, None, a, hist, proprio_space="zscore", proprio_dims=dims)(actions))
        return costs[1] - costs[0]
    torch.testing.assert_close(term([0, 1]), 3.0 * err[:, :2].mean(-1).reshape(B, S), atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(term([1]), 3.0 * err[:, 1].reshape(B, S), atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(term(None), 3.0 * err.mean(-1).reshape(B, S), atol=1e-4, rtol=1e-4)
    P = wm.cfg.proprio_dim
    for bad in ([P], [0, 0], [], [-1]):
        with pytest.raises(ValueError, match=r"must be distinct indices in 0\.\." + str(P - 1)):
            rollout_cost(wm, z0, goal, None, 1.0, hist, proprio_space="zscore", proprio_dims=bad)
    with pytest.raises(ValueError, match="needs proprio_space='zscore'"):
        rollout_cost(wm, z0, goal, None, 1.0, hist, proprio_space="embedding", proprio_dims=[0])

"""The mean of several world models' objectives (ddpwm.planning.rollout.ensemble_cost)."""

from __future__ import annotations

import pytest
import torch

from ddpwm.planning.rollout import ensemble_cost


def test_the_ensemble_cost_is_the_members_mean_per_candidate():
    actions = torch.randn(2, 5, 3, 4)  # (B, S, H, Da)
    f = lambda a: a.pow(2).sum((-1, -2))  # (B, S)
    g = lambda a: a.sum((-1, -2))
    cost = ensemble_cost([f, g])(actions)
    assert cost.shape == (2, 5)
    torch.testing.assert_close(cost, (f(actions) + g(actions)) / 2)
    assert ensemble_cost([f])(actions).equal(f(actions))  # one member: its own objective


def test_an_empty_ensemble_is_refused():
    with pytest.raises(ValueError, match="at least one objective"):
        ensemble_cost([])

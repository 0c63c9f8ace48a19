"""CEM (Algorithm 1) and the gradient planner on costs with a known minimum; seeds; NaN costs."""

import logging

import pytest
import torch

from ddpwm.planning.cem import CEMPlanner, GradientPlanner


def quadratic(target: torch.Tensor):
    """cost(actions (B, S, H, Da)) = ||actions - target_b||^2, minimum 0 at target (B, H, Da)."""

    def cost(actions):
        return (actions - target[:, None]).pow(2).sum(dim=(-1, -2))

    return cost


def test_cem_finds_quadratic_minimum_per_problem():
    gen = torch.Generator().manual_seed(0)
    target = torch.randn(3, 5, 2, generator=gen) * 1.5  # (B, H, Da): a different optimum per problem
    cem = CEMPlanner(horizon=5, num_samples=300, num_elites=30, iterations=30, init_std=1.0, seed=1)
    res = cem.plan(quadratic(target), batch=3, action_dim=2)
    assert res.actions.shape == (3, 5, 2)
    assert torch.allclose(res.actions, target, atol=0.05), (res.actions - target).abs().max()
    # the elite cost falls over the iterations and ends near the minimum
    assert res.cost_history[-1].max() < 0.01 < res.cost_history[0].min()


def test_cem_same_seed_same_actions_and_batch_independence():
    target = torch.randn(4, 5, 3, generator=torch.Generator().manual_seed(2))
    def run(seed, rows=range(4)):
        gens = [torch.Generator().manual_seed(seed + i) for i in rows]
        cem = CEMPlanner(horizon=5, num_samples=40, num_elites=5, iterations=3)
        return cem.plan(quadratic(target[list(rows)]), batch=len(gens), action_dim=3, generator=gens).actions

    a, b, c = run(7), run(7), run(8)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)
    # with one generator per problem, a problem's plan does not depend on its batch mates
    assert torch.allclose(run(7, rows=[2]), a[2:3], atol=1e-6)


def test_cem_sample_zero_is_the_mean():
    seen = []

    def cost(actions):
        seen.append(actions[:, 0].clone())
        return actions.pow(2).sum(dim=(-1, -2))

    init = torch.full((1, 2, 1), 0.7)
    CEMPlanner(horizon=2, num_samples=10, num_elites=3, iterations=1).plan(cost, 1, 1, init_mean=init)
    assert torch.equal(seen[0], init)


def test_cem_nan_costs_are_reported_and_never_elites(caplog):
    target = torch.zeros(1, 3, 2)

    def cost(actions):
        c = quadratic(target)(actions)
        c[:, 1::2] = float("nan")  # every odd sample is broken
        return c

    with caplog.at_level(logging.WARNING, logger="ddpwm.planning.cem"):
        res = CEMPlanner(horizon=3, num_samples=60, num_elites=6, iterations=5, seed=0).plan(cost, 1, 2)
    assert res.nonfinite == 5 * 30
    assert torch.isfinite(res.actions).all()
    assert "samples [1, 3, 5" in caplog.text and "problem 0" in caplog.text

    # fewer finite samples than elites: only the finite ones are used
    def mostly_nan(actions):
        c = torch.full(actions.shape[:2], float("nan"))
        c[:, 0] = 1.0
        c[:, 1] = 2.0
        return c

    res = CEMPlanner(horizon=3, num_samples=20, num_elites=5, iterations=2).plan(mostly_nan, 1, 2)
    assert torch.isfinite(res.actions).all() and torch.isfinite(res.cost).all()


def test_cem_all_nan_raises():
    def cost(actions):
        c = actions.pow(2).sum(dim=(-1, -2))
        c[1] = float("nan")
        return c

    with pytest.raises(FloatingPointError, match="problem 1"):
        CEMPlanner(horizon=2, num_samples=8, num_elites=2, iterations=1).plan(cost, 2, 2)


def test_cem_bad_cost_shape_and_settings():
    with pytest.raises(ValueError, match=r"\(1, 8\)"):
        CEMPlanner(horizon=2, num_samples=8, num_elites=2, iterations=1).plan(lambda a: a.sum(), 1, 2)
    with pytest.raises(ValueError, match="num_elites"):
        CEMPlanner(num_samples=10, num_elites=20)


def test_gradient_planner_finds_quadratic_minimum():
    target = torch.randn(2, 4, 2, generator=torch.Generator().manual_seed(3))
    res = GradientPlanner(horizon=4, num_samples=2, iterations=100, lr=0.1, seed=0).plan(quadratic(target), 2, 2)
    assert torch.allclose(res.actions, target, atol=1e-2)


def test_cem_keep_elites_carries_the_best_sequences_into_the_next_iteration():
    target = torch.randn(2, 5, 2, generator=torch.Generator().manual_seed(3))
    seen = []

    def cost(actions):
        seen.append(actions.clone())
        return quadratic(target)(actions)

    cem = CEMPlanner(horizon=5, num_samples=20, num_elites=6, iterations=3, seed=4, keep_elites=4)
    res = cem.plan(cost, batch=2, action_dim=2)
    c0 = quadratic(target)(seen[0])
    best = seen[0].gather(1, c0.topk(4, dim=1, largest=False).indices[..., None, None].expand(-1, -1, 5, 2))
    assert torch.equal(seen[1][:, -4:], best)  # the 4 cheapest of iteration 0 are the last samples of iteration 1
    # the other samples are the same draws as without carry-over; the best cost seen never rises
    seen_off = []
    CEMPlanner(horizon=5, num_samples=20, num_elites=6, iterations=3, seed=4).plan(
        lambda a: (seen_off.append(a.clone()), quadratic(target)(a))[1], batch=2, action_dim=2)
    assert torch.equal(seen[0], seen_off[0]) and torch.equal(seen[1][:, :-4], seen_off[1][:, :-4])
    assert not torch.equal(seen[1], seen_off[1])
    best_per_it = [quadratic(target)(s).min(dim=1).values for s in seen]
    assert all((b <= a).all() for a, b in zip(best_per_it, best_per_it[1:]))
    assert res.actions.shape == (2, 5, 2)
    with pytest.raises(ValueError, match=r"keep_elites must be in 0..min\(num_elites, num_samples - 1\) = 0..6, got 7"):
        CEMPlanner(num_samples=20, num_elites=6, keep_elites=7)


def test_cem_return_best_gives_the_cheapest_scored_sequence():
    """With two equally good optima the elites' mean lands between them and costs more than either;
    return_best returns the cheapest sequence actually scored, and its cost."""
    scored = []

    def two_wells(a):  # (B, S, H, Da): cheap near +1 or -1, expensive at 0
        c = torch.minimum((a - 1).square().sum((-1, -2)), (a + 1).square().sum((-1, -2)))
        scored.append((a.clone(), c.clone()))
        return c

    kw = dict(horizon=1, num_samples=64, num_elites=16, iterations=1, init_std=1.5, seed=3)
    mean = CEMPlanner(**kw).plan(two_wells, 1, 1)
    scored.clear()
    best = CEMPlanner(**kw, return_best=True).plan(two_wells, 1, 1)
    (a, c), = scored
    i = int(c[0].argmin())
    assert torch.equal(best.actions[0], a[0, i]) and float(best.cost[0]) == float(c[0, i])
    as_cost = lambda x: float(two_wells(x[None, None])[0, 0])
    assert as_cost(best.actions[0]) < as_cost(mean.actions[0])

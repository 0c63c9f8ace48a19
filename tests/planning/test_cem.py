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


def test_colored_noise_filter_gives_unit_variance_and_power_law_correlation():
    from ddpwm.planning.cem import colored_noise_filter

    assert torch.allclose(colored_noise_filter(6, 0.0), torch.eye(12)[:, :6], atol=1e-6)  # beta 0: the white draws
    filt = colored_noise_filter(25, 2.0)  # (50, 25)
    cov = filt.T @ filt  # (25, 25): the covariance of the colored steps
    assert torch.allclose(cov.diagonal(), torch.ones(25), atol=1e-5)
    lag1 = cov.diagonal(offset=1)
    assert lag1.min() > 0.9  # Brownian-like: neighbours nearly equal
    # correlation falls with the lag, and the last step is not tied to the first (no periodic wrap-around)
    assert cov[0, 1] > cov[0, 5] > cov[0, 24]
    assert cov[0, 24] < cov[0, 12]
    with pytest.raises(ValueError, match="beta >= 0"):
        colored_noise_filter(5, -1.0)


def test_cem_colored_noise_correlates_the_env_steps_inside_a_model_step():
    """noise_substeps=5: a model step's 10 values are 5 env actions of 2; colored draws make consecutive env
    actions alike (white ones do not), the same seed repeats, and CEM still finds the minimum."""
    seen = []

    def cost(actions):
        seen.append(actions.clone())
        return actions.pow(2).sum(dim=(-1, -2))

    def draws(beta):
        seen.clear()
        cem = CEMPlanner(horizon=4, num_samples=400, num_elites=10, iterations=1, noise_beta=beta, noise_substeps=5,
                         seed=3)
        cem.plan(cost, batch=2, action_dim=10)
        return seen[0][:, 1:].reshape(2, 399, 20, 2)  # (B, S, env steps, 2) without sample 0 (the mean)

    white, colored = draws(0.0), draws(2.0)
    for x in (white, colored):
        assert abs(float(x.std()) - 1.0) < 0.05  # init_std 1: unit variance per value either way
    def lag1(x):
        return float(torch.corrcoef(torch.stack([x[:, :, :-1].flatten(), x[:, :, 1:].flatten()]))[0, 1])
    assert abs(lag1(white)) < 0.05 and lag1(colored) > 0.8
    # the two action dimensions stay independent
    assert abs(float(torch.corrcoef(torch.stack([colored[..., 0].flatten(), colored[..., 1].flatten()]))[0, 1])) < 0.05
    assert torch.equal(draws(2.0), colored)

    # a smooth optimum (a push per problem that turns slowly): colored draws get nearer in 10 iterations than white
    steps = torch.linspace(0, 1, 20)[:, None]  # (20, 1) env steps
    target = torch.stack([torch.cat([1.0 + 0.5 * steps, -0.8 + steps], 1), torch.cat([-steps, 0.3 * steps], 1)])
    target = target.reshape(2, 4, 10)  # (B, 20 env steps, 2) -> (B, H, 5 * 2)
    def final_cost(beta):
        cem = CEMPlanner(horizon=4, num_samples=300, num_elites=30, iterations=10, noise_beta=beta, noise_substeps=5,
                         seed=1)
        return cem.plan(quadratic(target), batch=2, action_dim=10).cost_history[-1]  # (B,) mean elite cost
    assert (final_cost(2.0) < 0.5 * final_cost(0.0)).all()


def test_cem_colored_noise_refuses_an_action_that_is_not_whole_env_actions():
    cem = CEMPlanner(horizon=2, num_samples=10, num_elites=2, iterations=1, noise_beta=1.0, noise_substeps=3)
    with pytest.raises(ValueError, match="action_dim 10 is not noise_substeps=3"):
        cem.plan(lambda a: a.pow(2).sum(dim=(-1, -2)), batch=1, action_dim=10)
    with pytest.raises(ValueError, match="noise_beta >= 0"):
        CEMPlanner(noise_beta=-0.5)

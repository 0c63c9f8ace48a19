"""The data's action sequences as CEM candidates (``planner.prior_fraction``, plan.py ``action_prior=``)."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from conftest import compose

from ddpwm.planning.cem import CEMPlanner
from ddpwm.planning.normalize import Normalizer
from ddpwm.planning.prior import ActionPrior, action_library, check_prior_source, frame_keys


class FakeData:
    """Episodes with known actions and frames: episode e's action t is (100 e + t, -t); its frame t is uniform grey
    of level 10 e + t (so every frame has its own thumbnail)."""

    def __init__(self, lengths):
        self.lengths = lengths
        self.folder = "fake"

    def __len__(self):
        return len(self.lengths)

    def episode(self, i, images=True):
        t = np.arange(self.lengths[i], dtype=np.float32)
        frames = np.broadcast_to((10 * i + np.arange(self.lengths[i] + 1))[:, None, None, None], (len(t) + 1, 28, 28, 3))
        return SimpleNamespace(actions=np.stack([100 * i + t, -t], axis=1),  # (T - 1, 2)
                               images=frames.astype(np.uint8) if images else np.zeros((len(t) + 1, 0, 0, 3), np.uint8))


NORM = Normalizer(np.array([1.0, 0.0]), np.array([2.0, 4.0]), np.zeros(3), np.ones(3))


def test_the_library_cuts_every_episode_into_normalised_model_step_sequences():
    lib = action_library(FakeData([7, 3, 6]), frameskip=2, horizon=3, normalizer=NORM, max_sequences=None).sequences
    # 6 env actions a sequence, starts every frameskip = 2 steps: episode 0 (7 actions) at 0; episode 1 (3) none;
    # episode 2 (6) at 0
    assert lib.shape == (2, 3, 4)
    raw = FakeData([7, 3, 6]).episode(2).actions[:6]  # (6, 2)
    expected = np.stack([NORM.model_action(raw[2 * h : 2 * h + 2]) for h in range(3)])  # as the evaluator groups
    assert torch.allclose(lib[1], torch.as_tensor(expected))
    lib1 = action_library(FakeData([7, 3, 6]), frameskip=2, horizon=3, normalizer=NORM, stride=1,
                          max_sequences=None).sequences
    assert len(lib1) == 2 + 1  # starts 0, 1 of episode 0 and 0 of episode 2
    sub = action_library(FakeData([40] * 5), frameskip=2, horizon=3, normalizer=NORM, max_sequences=10, seed=3)
    again = action_library(FakeData([40] * 5), frameskip=2, horizon=3, normalizer=NORM, max_sequences=10, seed=3)
    assert sub.sequences.shape == (10, 3, 4) and torch.equal(sub.sequences, again.sequences) and sub.keys is None
    with pytest.raises(ValueError, match="has the 6 env actions"):
        action_library(FakeData([4, 5]), frameskip=2, horizon=3, normalizer=NORM)


def test_the_neighbours_of_a_frame_are_the_sequences_that_started_from_frames_like_it():
    data = FakeData([30, 30])
    prior = action_library(data, frameskip=2, horizon=2, normalizer=NORM, max_sequences=None, keys=True)
    assert prior.keys.shape == (len(prior.sequences), 3 * 14 * 14)
    near = ActionPrior(prior.sequences, prior.keys, neighbours=2)
    # episode 1's frame 12 (grey 22): the nearest starts are 22 itself (episode 1, t 12) and then t 10 or 14, or
    # episode 0's t 22 (also grey 22)
    frame = data.episode(1).images[12][None]  # (1, 28, 28, 3)
    got = near.candidates(frame)  # (1, 2, H, Da)
    expected = {NORM.model_action(data.episode(e).actions[t : t + 2])[0] for e, t in ((1, 12), (0, 22))}
    assert got.shape == (1, 2, 2, 4) and {float(v) for v in got[0, :, 0, 0]} == {float(v) for v in expected}
    assert torch.equal(ActionPrior(prior.sequences).candidates(frame), prior.sequences)  # no neighbours: all
    torch.testing.assert_close(frame_keys(frame)[0], torch.full((588,), 22 / 255))
    with pytest.raises(ValueError, match="one key"):
        ActionPrior(prior.sequences, None, neighbours=3)
    with pytest.raises(ValueError, match="neighbours must be in"):
        ActionPrior(prior.sequences, prior.keys, neighbours=len(prior.sequences) + 1)


def test_cem_draws_each_problem_from_its_own_library():
    libs = torch.stack([torch.full((4, 2, 3), 5.0), torch.full((4, 2, 3), -5.0)])  # (B, L, H, Da)
    seen = []

    def cost(actions):
        seen.append(actions.clone())
        return actions.pow(2).sum(dim=(-1, -2))

    CEMPlanner(horizon=2, num_samples=6, num_elites=2, iterations=1, prior_fraction=0.5).plan(cost, 2, 3, prior=libs)
    assert (seen[0][0, 1:4] == 5.0).all() and (seen[0][1, 1:4] == -5.0).all()
    assert (seen[0][:, 4:].abs() < 5.0).all()  # the rest from N(0, 1)


def test_cem_draws_its_prior_share_from_the_library_in_the_iterations_asked():
    library = torch.randn(7, 2, 3, generator=torch.Generator().manual_seed(0)) + 10.0  # far from the Gaussian's draws
    seen = []

    def cost(actions):
        seen.append(actions.clone())
        return actions.pow(2).sum(dim=(-1, -2))

    cem = CEMPlanner(horizon=2, num_samples=10, num_elites=3, iterations=3, prior_fraction=0.4, prior_iterations=2)
    assert cem.prior_samples == 4
    cem.plan(cost, batch=2, action_dim=3, prior=library)
    flat = library.flatten(1)  # (L, H * Da)
    for it, samples in enumerate(seen):
        rows = samples.flatten(2)  # (B, S, H * Da)
        from_library = (rows[..., None, :] == flat).all(-1).any(-1)  # (B, S)
        if it < 2:
            assert from_library[:, 1:5].all() and not from_library[:, 5:].any() and not from_library[:, 0].any()
        else:
            assert not from_library.any()


def test_a_library_holding_the_optimum_lets_a_small_search_find_it():
    target = torch.full((1, 3, 2), 4.0)  # four sigma from CEM's start: white draws rarely come near

    def cost(actions):
        return (actions - target[:, None]).pow(2).sum(dim=(-1, -2))

    library = torch.cat([torch.randn(50, 3, 2, generator=torch.Generator().manual_seed(1)), target])
    kw = dict(horizon=3, num_samples=30, num_elites=3, iterations=2, seed=0, return_best=True)
    plain = CEMPlanner(**kw).plan(cost, 1, 2)
    prior = CEMPlanner(**kw, prior_fraction=0.5).plan(cost, 1, 2, prior=library)
    assert prior.cost.item() == 0.0 and torch.equal(prior.actions, target)
    assert plain.cost.item() > 5.0


def test_the_planner_refuses_a_library_of_another_shape_or_share():
    cost = lambda a: a.pow(2).sum(dim=(-1, -2))  # noqa: E731
    cem = CEMPlanner(horizon=3, num_samples=10, num_elites=2, prior_fraction=0.5)
    with pytest.raises(ValueError, match=r"must be \(L, 3, 2\)"):
        cem.plan(cost, 1, 2, prior=torch.zeros(4, 2, 2))
    with pytest.raises(ValueError, match=r"must be \(L, 3, 2\)"):
        cem.plan(cost, 2, 2, prior=torch.zeros(3, 4, 3, 2))  # 3 libraries for 2 problems
    with pytest.raises(ValueError, match="was not given"):
        cem.plan(cost, 1, 2)
    with pytest.raises(ValueError, match="was given"):
        CEMPlanner(horizon=3, num_samples=10, num_elites=2).plan(cost, 1, 2, prior=torch.zeros(4, 3, 2))
    with pytest.raises(ValueError, match="prior_fraction must be in"):
        CEMPlanner(horizon=3, num_samples=10, num_elites=2, prior_fraction=1.5)
    with pytest.raises(ValueError, match="is the goal dataset"):
        check_prior_source("/data/held", "/data/held/")


PLAN_SMALL = ["env=wall", "eval.episodes=1", "eval.step_budget=4", "planner.num_samples=8", "planner.num_elites=2",
              "planner.iterations=2", "planner.horizon=1", "eval.n_exec=1", "env.kwargs.image_size=56",
              "eval.progress=false", "eval.record_videos=0"]


def test_plan_draws_candidates_from_the_training_data_and_records_it(smoke_dense_run, smoke_dense_ckpt, tmp_path):
    import plan
    from ddpwm.training.smoke_data import ensure_smoke_dataset

    data = ensure_smoke_dataset(smoke_dense_run[0])
    res = plan.plan(compose("plan", [f"ckpt={smoke_dense_ckpt}", f"action_prior={data}", "planner.prior_fraction=0.5",
                                     *PLAN_SMALL]), tmp_path / "a")
    saved = json.loads((tmp_path / "a" / "results.json").read_text())
    assert saved["action_prior"]["folder"] == str(data.resolve()) and saved["action_prior"]["sequences"] > 0
    assert saved["settings"]["planner"]["prior_fraction"] == 0.5 and res["episodes"] == 1
    assert saved["action_prior"]["neighbours"] is None
    plan.plan(compose("plan", [f"ckpt={smoke_dense_ckpt}", f"action_prior={data}", "planner.prior_fraction=0.5",
                               "action_prior_neighbours=3", *PLAN_SMALL]), tmp_path / "n")
    near = json.loads((tmp_path / "n" / "results.json").read_text())
    assert near["action_prior"]["neighbours"] == 3 and near["settings"]["action_prior"]["neighbours"] == 3
    with pytest.raises(ValueError, match="give their folder as action_prior="):
        plan.plan(compose("plan", [f"ckpt={smoke_dense_ckpt}", "planner.prior_fraction=0.5", *PLAN_SMALL]),
                  tmp_path / "b")
    with pytest.raises(ValueError, match="planner.prior_fraction is 0"):
        plan.plan(compose("plan", [f"ckpt={smoke_dense_ckpt}", f"action_prior={data}", *PLAN_SMALL]), tmp_path / "c")
    with pytest.raises(ValueError, match="is the goal dataset"):
        plan.plan(compose("plan", [f"ckpt={smoke_dense_ckpt}", f"action_prior={data}", f"dataset={data}",
                                   "goal_horizon=1", "planner.prior_fraction=0.5", *PLAN_SMALL]), tmp_path / "d")

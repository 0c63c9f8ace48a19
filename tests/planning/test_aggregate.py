"""Data aggregation (``ddpwm.planning.aggregate``): a plan.py run's episodes replayed into a new dataset beside the
offline one, each checked against what the run recorded."""

import json

import numpy as np
import pytest
from conftest import compose

from ddpwm.planning.aggregate import aggregate
from ddpwm.data.collect import collect
from ddpwm.data.reader import TrajectoryDataset

PLAN_SMALL = ["eval.episodes=2", "eval.step_budget=10", "planner.num_samples=8", "planner.num_elites=2",
              "planner.iterations=1", "env.kwargs.image_size=56", "eval.progress=false", "eval.record_videos=0"]


@pytest.fixture(scope="module")
def wall_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("agg") / "wall"
    collect(env="wall", episodes=3, output_dir=out, episode_length=12, env_kwargs={"image_size": 56}, workers=0,
            progress=False)
    return out


@pytest.fixture(scope="module")
def plan_run(smoke_dense_ckpt, wall_data, tmp_path_factory):
    """Two Wall episodes planned to goals replayed from ``wall_data`` (goal_horizon 2 = 10 env steps)."""
    import plan

    out = tmp_path_factory.mktemp("agg_plan")
    cfg = compose("plan", [f"ckpt={smoke_dense_ckpt}", "env=wall", f"dataset={wall_data}", "goal_horizon=2",
                           *PLAN_SMALL])
    plan.plan(cfg, out)
    return out


def test_aggregation_keeps_the_base_and_replays_the_planned_episodes(wall_data, plan_run, tmp_path):
    out = aggregate(wall_data, [plan_run], tmp_path / "agg", progress=False)
    base, agg = TrajectoryDataset(wall_data), TrajectoryDataset(out)
    run = json.loads((plan_run / "results.json").read_text())
    planned = run["episodes_detail"]
    assert len(agg) == len(base) + len(planned) == 5
    for i in range(len(base)):  # the offline episodes, frame for frame
        a, b = base.episode(i), agg.episode(i)
        assert np.array_equal(a.images, b.images) and np.array_equal(a.actions, b.actions)
    for k, ep in enumerate(planned):  # the planner's: its executed actions, and one more frame than actions
        got = agg.episode(len(base) + k)
        assert np.allclose(got.actions, np.asarray(ep["actions"], np.float32))
        assert len(got.images) == len(got.actions) + 1 == ep["env_steps"] + 1
        assert got.seed == ep["seed"]
    assert agg.meta["policy"] == f"{base.meta['policy']} + MPC episodes"
    assert agg.meta["source"] == "ddpwm.planning.aggregate"
    provenance = json.loads((out / "aggregate.json").read_text())
    assert provenance["base_episodes"] == [0, 3] and provenance["runs"][0]["episodes"] == [3, 5]
    assert provenance["runs"][0]["checkpoint"] == run["checkpoint"]
    # the datamodule trains on it
    from ddpwm.datamodules import TrajectoryDataModule

    dm = TrajectoryDataModule(str(out), num_hist=1, num_pred=1, frameskip=5, batch_size=2, image_cache=False,
                              progress=False)
    dm.setup()
    assert len(dm.train_set) + len(dm.val_set) > 0
    # a rerun rewrites an earlier aggregation's folder (here with every planned episode written twice); a folder
    # of something else is refused
    second = agg.episode(4).images
    aggregate(wall_data, [plan_run], tmp_path / "agg", copies=2, progress=False)
    twice = TrajectoryDataset(tmp_path / "agg")
    assert len(twice) == 3 + 2 * 2
    assert np.array_equal(twice.episode(3).images, twice.episode(4).images)
    assert np.array_equal(twice.episode(5).images, second)
    assert json.loads((tmp_path / "agg" / "aggregate.json").read_text())["runs"][0]["episodes"] == [3, 7]
    with pytest.raises(ValueError, match="copies=0: must be an integer >= 1"):
        aggregate(wall_data, [plan_run], tmp_path / "agg", copies=0, progress=False)
    # an interrupted aggregation (its aggregate.json is written first, a shard half done) is rewritten too
    partial = tmp_path / "partial"
    partial.mkdir()
    (partial / "aggregate.json").write_text("{}")
    (partial / "shard_00000.mcap").write_bytes(b"half a shard")
    assert len(TrajectoryDataset(aggregate(wall_data, [plan_run], partial, progress=False))) == 5
    with pytest.raises(ValueError, match="is not an earlier aggregation's output"):
        aggregate(wall_data, [plan_run], wall_data.parent, progress=False)
    with pytest.raises(ValueError, match="is the base dataset"):
        aggregate(wall_data, [plan_run], wall_data, progress=False)


def test_a_replay_that_does_not_end_where_the_run_did_is_refused(wall_data, plan_run, tmp_path):
    run = json.loads((plan_run / "results.json").read_text())
    ep = run["episodes_detail"][0]
    ep["actions"] = [[-a for a in step] for step in ep["actions"]]  # other actions: another final state
    forged = tmp_path / "results.json"
    forged.write_text(json.dumps(run))
    with pytest.raises(ValueError, match=r"episode 0 replayed to state_dist .*, the run recorded"):
        aggregate(wall_data, [forged], tmp_path / "agg", progress=False)
    run["settings"]["env_kwargs"]["image_size"] = 64
    forged.write_text(json.dumps(run))
    with pytest.raises(ValueError, match=r"planned in ddpwm/Wall-v0 \{'image_size': 64"):
        aggregate(wall_data, [forged], tmp_path / "agg2", progress=False)
    with pytest.raises(ValueError, match="cannot read a planning results.json"):
        aggregate(wall_data, [tmp_path / "missing"], tmp_path / "agg3", progress=False)

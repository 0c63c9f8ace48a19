"""The planner's search against a known solution (ddpwm.analysis.plan_search), true Push-T dynamics."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ddpwm.analysis import plan_search as ps
from ddpwm.analysis.oracle_plan import SimulatorWorldModel
from ddpwm.data import TrajectoryDataset
from ddpwm.data.collect import collect
from ddpwm.data.split import dataset_stats
from ddpwm.planning.instances import make_env, sample_instance
from ddpwm.planning.normalize import Normalizer

KW = {"image_size": 16}


@pytest.fixture(scope="module")
def pusht_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("pusht16")
    collect(env="pusht", episodes=3, output_dir=out, episode_length=30, env_kwargs=KW, workers=0, seed=0,
            progress=False)
    return out


def test_data_goal_instances_carry_the_actions_that_reach_them(pusht_data):
    env = make_env("pusht", KW)
    inst = sample_instance(env, 0, 3, TrajectoryDataset(pusht_data), 10)
    assert inst.reference_actions.shape == (10, 2)
    env.reset(seed=inst.seed, options={"state": inst.start_state})
    for a in inst.reference_actions:
        env.step(a)
    np.testing.assert_array_equal(env.get_state(), inst.goal_state)
    # env goals (no dataset) have none
    assert sample_instance(make_env("wall", KW), 0, 3).reference_actions is None


def test_the_reference_replays_to_its_goal_and_costs_nothing(pusht_data):
    stats = dataset_stats(pusht_data)
    norm = Normalizer.from_stats(stats)
    env = make_env("pusht", KW)
    insts = [sample_instance(env, i, 3, TrajectoryDataset(pusht_data), 10) for i in range(2)]
    model = SimulatorWorldModel("pusht", KW, stats, 5, None, cost="state")
    rows = ps.search_gap(model, env, insts, norm, 5, [(8, 2)], horizon=2)
    ref = [r for r in rows if r["planner"] == ps.REFERENCE]
    assert len(ref) == 2 and all(r["success"] for r in ref)
    assert all(r["cost"] == pytest.approx(0.0, abs=1e-6) and r["pos_dist"] < 1e-6 for r in ref)
    cem = [r for r in rows if r["planner"] == "cem8x2"]
    assert len(cem) == 2 and all(r["cost"] >= -1e-6 for r in cem)  # nothing beats an exact solution
    zero = [r for r in rows if r["planner"] == ps.ZERO_ACTION]
    assert len(zero) == 2 and all(r["cost"] > 0 and not r["success"] for r in zero)  # the start is not the goal
    # Push-T's distance is the agent's and the T's: summarised for every planner
    assert all(r["pos_dist"] == pytest.approx(np.hypot(r["agent_dist"], r["block_dist"])) for r in rows)
    s = {x["planner"]: x for x in ps.summarise(rows)}
    assert s[ps.REFERENCE]["successes"] == 2 and s[ps.REFERENCE]["costlier_than_reference"] == 0
    assert s[ps.ZERO_ACTION]["median_block_dist"] == pytest.approx(np.median([r["block_dist"] for r in zero]))
    assert "median_chamfer" not in s[ps.ZERO_ACTION]
    assert s["cem8x2"]["costlier_than_reference"] == sum(r["cost"] > 0 for r in cem)


def test_the_reference_is_the_segment_in_model_actions(pusht_data):
    stats = dataset_stats(pusht_data)
    norm = Normalizer.from_stats(stats)
    inst = sample_instance(make_env("pusht", KW), 1, 3, TrajectoryDataset(pusht_data), 10)
    ref = ps.reference_plan(inst, norm, 5, 2)
    assert ref.shape == (2, 10)
    np.testing.assert_allclose(norm.env_actions(ref, 5).reshape(10, 2), inst.reference_actions, atol=1e-5)
    with pytest.raises(ValueError, match="horizon 3 x frameskip 5 = 15"):
        ps.reference_plan(inst, norm, 5, 3)


def test_command_writes_the_rows_and_summary(pusht_data, tmp_path):
    out = tmp_path / "search.json"
    ps.main(["--env", "pusht", "--env-kwargs", json.dumps(KW), "--data", str(pusht_data), "--goal-data",
             str(pusht_data), "--goal-horizon", "2", "--episodes", "1", "--cem", "6x1", "--json", str(out)])
    d = json.loads(out.read_text())
    assert [s["planner"] for s in d["summary"]] == [ps.REFERENCE, ps.ZERO_ACTION, "cem6x1"]
    assert len(d["rows"]) == 3 and d["settings"]["cost"] == "state"
    with pytest.raises(SystemExit):
        ps.main(["--data", str(pusht_data), "--goal-data", str(pusht_data), "--cem", "300", "--json", str(out)])


def test_a_trained_model_scores_the_reference_with_its_own_cost(pusht_data, tmp_path):
    """``--ckpt``: the zoo's Push-T DDP-WM (history 1) is the dynamics; the reference still reaches its goal in the
    env, and its cost is the model's (not the simulator's zero)."""
    from pathlib import Path

    entry = Path(__file__).resolve().parents[2] / "zoo" / "pusht" / "ddpwm-112px"
    out = tmp_path / "search.json"
    ps.main(["--env", "pusht", "--env-kwargs", json.dumps(KW), "--goal-data", str(pusht_data), "--goal-horizon",
             "2", "--ckpt", str(entry), "--episodes", "1", "--cem", "6x1", "--json", str(out)])
    d = json.loads(out.read_text())
    assert d["settings"]["dynamics"] == str(entry) and d["settings"]["cost"] == "encoder"
    ref, zero, cem = d["rows"]
    assert ref["planner"] == ps.REFERENCE and ref["success"] and ref["cost"] > 1e-3
    assert cem["cost_over_reference"] == pytest.approx(cem["cost"] - ref["cost"])
    with pytest.raises(SystemExit):  # the checkpoint brings its own encoder and scaling
        ps.main(["--goal-data", str(pusht_data), "--ckpt", str(entry), "--encoder", "{}", "--json", str(out)])
    with pytest.raises(SystemExit):  # without a checkpoint the scaling comes from --data
        ps.main(["--goal-data", str(pusht_data), "--json", str(out)])


def test_a_history_3_model_is_scored_from_the_one_observed_start_frame(pusht_data, tmp_path):
    """A model trained at history 3 (the zoo's Push-T entry) plans its first decision from one frame in the closed
    loop; plan_search scores it the same way instead of refusing it, and says so in its settings."""
    from pathlib import Path

    entry = Path(__file__).resolve().parents[2] / "zoo" / "pusht" / "ddpwm-h3-smallloc-rollout3-112px"
    out = tmp_path / "search_h3.json"
    ps.main(["--env", "pusht", "--env-kwargs", json.dumps(KW), "--goal-data", str(pusht_data), "--goal-horizon",
             "2", "--ckpt", str(entry), "--episodes", "1", "--cem", "6x1", "--proprio-space", "zscore",
             "--json", str(out)])
    d = json.loads(out.read_text())
    assert d["settings"]["model_history"] == 3 and d["settings"]["observed_frames"] == 1
    ref, zero, cem = d["rows"]
    assert ref["success"] and ref["cost"] > 1e-3 and np.isfinite(cem["cost"])
    assert zero["cost_over_reference"] == pytest.approx(zero["cost"] - ref["cost"])


def test_several_checkpoints_plan_with_their_mean_cost(pusht_data, tmp_path):
    """Two checkpoints: every row's cost is the mean of the two models' own costs for the same plan (the reference
    and the zero action are the same plans in all three runs)."""
    from pathlib import Path

    zoo = Path(__file__).resolve().parents[2] / "zoo" / "pusht"
    a, b = str(zoo / "ddpwm-h3-smallloc-rollout3-112px"), str(zoo / "dense-h3-proprio10-112px")
    common = ["--env", "pusht", "--env-kwargs", json.dumps(KW), "--goal-data", str(pusht_data), "--goal-horizon", "2",
              "--episodes", "1", "--cem", "6x1", "--proprio-space", "zscore"]
    runs = {}
    for name, ckpts in (("a", [a]), ("b", [b]), ("ab", [a, b])):
        ps.main(common + ["--ckpt", *ckpts, "--json", str(tmp_path / f"{name}.json")])
        runs[name] = {r["planner"]: r for r in json.loads((tmp_path / f"{name}.json").read_text())["rows"]}
    settings = json.loads((tmp_path / "ab.json").read_text())["settings"]
    assert settings["dynamics"] == [a, b] and settings["model_history"] == [3, 3]
    for planner in (ps.REFERENCE, ps.ZERO_ACTION):
        mean = (runs["a"][planner]["cost"] + runs["b"][planner]["cost"]) / 2
        assert runs["ab"][planner]["cost"] == pytest.approx(mean, rel=1e-5)
    assert runs["a"][ps.REFERENCE]["cost"] != pytest.approx(runs["b"][ps.REFERENCE]["cost"])


def test_an_ensemble_refuses_members_with_other_action_scaling(monkeypatch):
    stats = {"action_mean": [0.0, 0.0], "action_std": [1.0, 1.0], "proprio_mean": [0.0] * 4, "proprio_std": [1.0] * 4}
    other = {**stats, "action_std": [2.0, 1.0]}
    monkeypatch.setattr(ps, "trained_model", lambda c: (object(), stats if c == "a" else other, 1))

    def error(msg):
        raise SystemExit(msg)

    with pytest.raises(SystemExit, match=r"--ckpt b: its action_std \[2.0, 1.0\] differs from a's"):
        ps.trained_ensemble(["a", "b"], error)
    models, got, hists = ps.trained_ensemble(["a", "a"], error)
    assert len(models) == 2 and got == stats and hists == [1, 1]

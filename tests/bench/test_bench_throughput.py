"""Throughput harness on tiny models: positive figures, alternating timing, the trained-k distribution."""

import numpy as np
import torch

from ddpwm.bench import throughput as tp
from ddpwm.bench.common import changed_patches
from ddpwm.models import build_world_model

from test_bench_flops import DENSE, PARTS, SIZES


def tiny_models(task):
    torch.manual_seed(0)
    return {"ddpwm": build_world_model("ddpwm", dict(SIZES, num_hist=2, **PARTS)).eval(),
            "dense": build_world_model("dense", dict(SIZES, num_hist=2, **DENSE)).eval()}


def test_run_returns_positive_figures_for_every_setting():
    res = tp.run(["tiny"], [3], ["fp32", "bf16", "bf16-autocast"], reps=1, k_counts={"tiny": np.array([1, 6, 2, 9])},
                 models_for=tiny_models)
    assert [r["dtype"] for r in res["runs"]] == ["fp32", "bf16", "bf16-autocast"]
    for r in res["runs"]:
        names = set(r["results"])
        assert names == {"dense", "ddpwm@k_min", "ddpwm@trained_p50", "ddpwm@trained_p90"}
        for v in r["results"].values():
            assert len(v["seconds"]) == 1 and all(s > 0 for s in v["seconds"])
            assert v["samples_per_s"] > 0
        assert all(v["speedup"] > 0 for n, v in r["results"].items() if n != "dense")
    assert "k_min" in tp.format_table(res)


def test_changed_patches_pins_k():
    wm = tiny_models("x")["ddpwm"]
    z = {"visual": torch.randn(4, 2, 16, 32), "proprio": torch.randn(4, 2, 5)}
    for n, k in ((0, 4), (3, 4), (7, 7)):
        with torch.no_grad(), changed_patches(wm, n):
            out = wm.step(wm.tokens(z, torch.randn(4, 2, 4)))
        assert out["mask"].sum(1).tolist() == [n] * 4
        assert out["idx"].shape[1] == k
    with torch.no_grad():  # the hook is gone afterwards
        assert wm.localizer.mask(wm.localize(wm.fuse(wm.tokens(z, torch.randn(4, 2, 4))))).shape == (4, 16)
    assert not wm.localizer._forward_hooks


def test_k_distribution_is_batch_max_floored_at_k_min():
    d = tp.k_distribution(np.array([1] * 99 + [50]), batch=300, k_min=32, draws=20)
    assert d["k_batch"]["p50"] == 50  # a batch of 300 almost surely holds the one busy sample
    d = tp.k_distribution(np.array([1, 2, 3]), batch=4, k_min=32, draws=20)
    assert d["k_batch"] == {"p50": 32, "p90": 32}


def test_alternate_flips_order():
    calls = []
    steps = {"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}
    tp.alternate(steps, reps=2, warm={})
    assert calls == ["a", "b", "b", "a"]


def test_paired_speedup_follows_a_drifting_load():
    # the load halves between repetitions: each rep's ratio is 8, the ratio of the medians is not
    dense, ddpwm = [80.0, 40.0, 20.0], [10.0, 5.0, 2.5]
    assert tp.paired_speedup(dense, ddpwm) == 8.0
    assert tp.paired_speedup([10.0, 40.0, 20.0], [1.0, 10.0, 1.0]) == 10.0


def test_main_times_trained_checkpoints_with_their_own_localizer_k(tiny_world, tmp_path):
    ck = tiny_world["ckpt"]
    out = tmp_path / "tp.json"
    res = tp.main(["--model", f"dense={ck['dense']}", "--model", f"ddpwm={ck['lrm']}", "--localizer-ckpt", ck["lrm"],
                   "--data", tiny_world["data"], "--k-samples", "8", "--batches", "4", "--dtypes", "fp32",
                   "--reps", "1", "--json", str(out)])
    (run,) = res["runs"]
    assert run["task"] == "wall" and run["k_trained"]["samples"] > 0
    assert {"dense", "ddpwm@k_min", "ddpwm@trained_p50"} <= set(run["results"])
    assert res["models"] == {"dense": ck["dense"], "ddpwm": ck["lrm"]}
    import json

    assert json.loads(out.read_text())["runs"][0]["batch"] == 4


def test_main_refuses_a_model_of_the_wrong_kind(tiny_world):
    import pytest

    with pytest.raises(SystemExit):
        tp.main(["--model", f"dense={tiny_world['ckpt']['lrm']}", "--model", f"ddpwm={tiny_world['ckpt']['lrm']}"])


def test_decision_time_of_trained_checkpoints_at_a_given_k(tiny_world, tmp_path):
    import json

    import pytest

    from ddpwm.bench import planning

    ck = tiny_world["ckpt"]
    models = ["--model", f"dense={ck['dense']}", "--model", f"ddpwm={ck['lrm']}"]
    with pytest.raises(SystemExit):  # the trained localizer's k must be given
        planning.main([*models, "--samples", "4", "--iterations", "1"])
    out = tmp_path / "plan.json"
    record = tmp_path / "results" / "decision_time.json"
    res = planning.main([*models, "--changed", "2.6", "--samples", "4", "--iterations", "1", "--reps", "1",
                         "--dtypes", "fp32", "--json", str(out), "--record", str(record)])
    rows = {r.get("kind", "speedup"): r for r in res["rows"]}
    assert rows["ddpwm"]["setting"] == "wall-trained" and rows["ddpwm"]["trained"] is True
    assert rows["ddpwm"]["changed_patches"] == 3 and rows["ddpwm"]["checkpoint"] == ck["lrm"]
    assert rows["dense"]["checkpoint"] == ck["dense"] and rows["ddpwm"]["full_plan_extrapolated"] is True
    assert rows["speedup"]["speedup"] > 0 and json.loads(out.read_text())["rows"] == res["rows"]
    [row] = json.loads(record.read_text())
    assert row["task"] == "wall" and row["setting"] == "wall-trained" and row["ddpwm_trained"] and row["dense_trained"]
    assert (row["samples"], row["iterations"], row["timed_samples"], row["timed_iterations"]) == (300, 30, 4, 1)
    assert row["ddpwm_s"] == pytest.approx(rows["ddpwm"]["full_plan_s"]) and row["speedup"] == rows["speedup"]["speedup"]
    # where no dense model was trained: one of the DDP-WM checkpoint's scale, randomly initialised, timed only
    same = planning.main(["--model", "dense=same-scale", "--model", f"ddpwm={ck['lrm']}", "--changed", "3",
                          "--samples", "4", "--iterations", "1", "--reps", "1", "--dtypes", "fp32",
                          "--record", str(record)])
    dense = next(r for r in same["rows"] if r.get("kind") == "dense")
    assert dense["trained"] is False and dense["checkpoint"] == "same-scale"
    [row] = json.loads(record.read_text())  # the same task, setting and dtype: the row replaced
    assert row["ddpwm_trained"] is True and row["dense_trained"] is False


def test_decision_time_setting_name_keeps_two_experiments_apart(tiny_world, tmp_path):
    import json

    import pytest

    from ddpwm.bench import planning

    ck = tiny_world["ckpt"]
    models = ["--model", f"dense={ck['dense']}", "--model", f"ddpwm={ck['lrm']}", "--changed", "2",
              "--samples", "4", "--iterations", "1", "--reps", "1", "--dtypes", "fp32"]
    record = tmp_path / "decision_time.json"
    planning.main([*models, "--record", str(record)])
    res = planning.main([*models, "--name", "wall-trained-h1", "--record", str(record)])
    assert {r["setting"] for r in res["rows"]} == {"wall-trained-h1"}
    assert sorted(r["setting"] for r in json.loads(record.read_text())) == ["wall-trained", "wall-trained-h1"]
    with pytest.raises(SystemExit):  # a name is for trained checkpoints only
        planning.main(["--name", "x", "--samples", "4", "--iterations", "1"])


def test_decision_time_at_another_history_rebuilds_both_models_untrained(tiny_world, tmp_path):
    import json

    import pytest

    from ddpwm.bench import planning

    ck = tiny_world["ckpt"]
    models = ["--model", f"dense={ck['dense']}", "--model", f"ddpwm={ck['lrm']}", "--changed", "2",
              "--samples", "4", "--iterations", "1", "--reps", "1", "--dtypes", "fp32"]
    trained = planning.checkpoint_models(models[1::2][:2], pytest.fail)[0](None)
    assert {m.cfg.num_hist for m in trained.values()} == {2}
    rebuilt = planning.at_history(trained, 3)
    for kind, wm in rebuilt.items():  # the checkpoint's sizes at history 3, fresh weights
        assert wm.cfg.num_hist == 3 and wm.cfg.num_patches == trained[kind].cfg.num_patches
        assert not torch.equal(next(iter(wm.state_dict().values())), next(iter(trained[kind].state_dict().values())))
    record = tmp_path / "decision_time.json"
    res = planning.main([*models, "--history", "3", "--name", "wall-h3", "--record", str(record)])
    assert all(not r["trained"] for r in res["rows"] if "kind" in r)
    [row] = json.loads(record.read_text())
    assert row["setting"] == "wall-h3" and not row["ddpwm_trained"] and not row["dense_trained"]
    with pytest.raises(SystemExit):  # only with checkpoints
        planning.main(["--history", "3", "--samples", "4", "--iterations", "1"])


def test_flops_of_trained_checkpoints_and_at_another_history(tiny_world):
    from ddpwm.bench import flops

    ck = tiny_world["ckpt"]
    models = ["--model", f"dense={ck['dense']}", "--model", f"ddpwm={ck['lrm']}", "--changed", "3"]
    res = flops.main(models)
    [(task, entry)] = res.items()
    assert task == "wall" and entry["num_hist"] == 2 and not entry["paper_scale"]
    longer = flops.main([*models, "--history", "4"])["wall"]
    assert longer["num_hist"] == 4
    # the dense model attends over every frame of its window: more history costs it more than DDP-WM
    assert longer["dense"]["total"] > entry["dense"]["total"]
    assert longer["ddpwm"]["3"]["reduction_all"] > entry["ddpwm"]["3"]["reduction_all"]
    assert longer["ddpwm"]["3"]["parts"]["primary"] == entry["ddpwm"]["3"]["parts"]["primary"]  # k tokens either way


def test_profile_of_a_trained_checkpoint_at_another_history(tiny_world, capsys):
    import pytest

    ck = tiny_world["ckpt"]
    models = ["--model", f"dense={ck['dense']}", "--model", f"ddpwm={ck['lrm']}"]
    tp.main(["--profile", *models, "--changed", "3", "--history", "3", "--batches", "2", "--dtypes", "fp32"])
    out = capsys.readouterr().out
    assert "DDP-WM step, batch 2, fp32, 3 changed patches" in out and "fusion" in out and "localizer" in out
    with pytest.raises(SystemExit):  # --history needs checkpoints
        tp.main(["--profile", "--history", "3", "--batches", "2"])

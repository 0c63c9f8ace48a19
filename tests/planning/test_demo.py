"""The main job end to end, shrunk (``python -m ddpwm.demo --quick``): collect, train three stages, plan, time a
decision beside a dense model of the same scale, record the rows."""

import json

import pytest


@pytest.mark.slow
def test_demo_quick_runs_the_whole_pipeline(tmp_path, capsys):
    from ddpwm.demo import main

    record = tmp_path / "results" / "planning.json"
    results = main(["--quick", "--out", str(tmp_path), "--record", str(record)])
    saved = json.loads((tmp_path / "plan" / "results.json").read_text())
    assert saved["model_kind"] == "ddpwm" and saved["stage"] == "lrm"
    assert saved["success_rate"] == results["success_rate"]
    assert saved["settings"]["n_exec"] == 1 and saved["settings"]["redraw_solved"]
    assert list((tmp_path / "plan" / "videos").glob("*.mp4"))
    timing = json.loads((tmp_path / "plan" / "decision_time.json").read_text())
    assert timing["ddpwm_s"] > 0 and timing["dense_s"] > 0 and timing["dense_trained"] is False
    assert timing["speedup"] == pytest.approx(timing["dense_s"] / timing["ddpwm_s"])
    rows = {r["model"]: r for r in json.loads(record.read_text())}
    assert sorted(rows) == ["ddpwm", "nothing"] and {r["setting"] for r in rows.values()} == {"demo"}
    assert rows["ddpwm"]["successes"] == round(results["success_rate"] * saved["episodes"])
    assert rows["nothing"]["successes"] == 0  # starts that already meet their goal are drawn again
    out = capsys.readouterr().out
    assert "success rate" in out and "dense model of the same scale" in out


def test_the_demo_trains_with_every_core_unless_told(tmp_path):
    """The demo runs alone: its pretraining and training take torch's default threads instead of the CPU
    experiments' one (``DemoScale.torch_threads``), and the composed training config carries it."""
    from hydra import compose, initialize_config_dir

    from ddpwm.conf import config_dir
    from ddpwm.demo import DemoScale, _common

    args = _common(tmp_path, tmp_path / "data", DemoScale(), 0)
    assert "torch_threads=null" in args
    assert "torch_threads=1" in _common(tmp_path, tmp_path / "data", DemoScale(torch_threads=1), 0)
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose(config_name="train", overrides=["stage=primary", *args])
        assert cfg.torch_threads is None
        assert compose(config_name="train", overrides=["stage=primary", "experiment=wall_cpu"]).torch_threads == 1

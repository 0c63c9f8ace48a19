"""The main job end to end, shrunk (``python -m ddpwm.demo --quick``): collect, train three stages, plan."""

import json

import pytest


@pytest.mark.slow
def test_demo_quick_runs_the_whole_pipeline(tmp_path, capsys):
    from ddpwm.demo import main

    results = main(["--quick", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "plan" / "results.json").read_text())
    assert saved["model_kind"] == "ddpwm" and saved["stage"] == "lrm"
    assert saved["success_rate"] == results["success_rate"]
    assert list((tmp_path / "plan" / "videos").glob("*.mp4"))
    assert "success rate" in capsys.readouterr().out

"""The benchmark report: reuses throughput runs, says what is absent, writes the dated page atomically."""

import json

import numpy as np

from ddpwm.bench import report, throughput as tp

from test_bench_throughput import tiny_models


def test_report_from_throughput_json(tmp_path):
    runs = tp.run(["tiny"], [2], ["fp32"], reps=1, k_counts={"tiny": np.array([1, 5])}, models_for=tiny_models)
    src = tmp_path / "tp.json"
    src.write_text(json.dumps(runs))
    out = tmp_path / "docs" / "benchmarks.md"
    note = tmp_path / "profile.txt"
    note.write_text("localizer 42 %")
    text = report.main(["--out", str(out), "--throughput-json", str(src), "--skip", "flops", "mpc", "train",
                        "--attach", str(note)])
    assert "localizer 42 %" in text
    assert out.read_text() == text
    assert "# Efficiency benchmarks (20" in text and "Load average" in text and "cores" in text
    assert "python -m ddpwm.bench.report --out" in text
    assert "| tiny [tp] | 2 | fp32 |" in text and "trained_p50" in text
    assert not list(out.parent.glob(".*.tmp"))


def test_optional_bench_reports_absence():
    data, why = report.optional_bench("ddpwm.no_such_bench", [])
    assert data is None and "not present" in why

"""The benchmark page: the committed docs/benchmarks.md is exactly what the committed records render, and the
renderer reads the records of every benchmark (made here at a tiny size)."""

import json
from pathlib import Path

import numpy as np

from ddpwm.bench import planning, report, throughput as tp

from test_bench_throughput import tiny_models

ROOT = Path(__file__).resolve().parents[2]


def test_committed_page_is_rendered_from_the_committed_records():
    records = ROOT / report.DEFAULT_RECORDS
    notes = records / "notes.md"
    text = report.render(report.load_records(records), notes.read_text() if notes.is_file() else None,
                         report.load_runs(records))
    assert (ROOT / report.DEFAULT_OUT).read_text() == text, "run python -m ddpwm.bench.report from the repository root"
    for name in report.RECORDS:  # every record carries its command, machine and load
        rec = json.loads((records / report.RECORDS[name]).read_text())
        assert rec["command"].startswith("python -m ddpwm.bench.") and "load_average_start" in rec and rec["machine"]


def test_render_and_check(tmp_path):
    runs = tp.run(["tiny"], [2], ["fp32"], reps=1, k_counts={"tiny": np.array([1, 5])}, models_for=tiny_models)
    rec = {"command": "python -m ddpwm.bench.throughput --tiny", "started": "s", "finished": "f",
           "load_average_start": 1.0, "load_average_end": 2.0, **runs}
    (tmp_path / "throughput.json").write_text(json.dumps(rec))
    plan = planning.main(["--settings", "demo", "--samples", "4", "--iterations", "1", "--reps", "1", "--dtypes",
                          "fp32", "--json", str(tmp_path / "planning.json")])
    assert plan["rows"][-1]["speedup"] > 0
    (tmp_path / "notes.md").write_text("## Notes\n\nlocalizer 42 %\n")
    out = tmp_path / "benchmarks.md"
    assert report.main(["--records", str(tmp_path), "--out", str(out)]) == 0
    text = out.read_text()
    assert "| tiny | 2 | fp32 |" in text and "python -m ddpwm.bench.throughput --tiny" in text
    assert "CEM decision, dense s / DDP-WM s" in text and "localizer 42 %" in text
    assert report.main(["--records", str(tmp_path), "--out", str(out), "--check"]) == 0
    out.write_text(text + "edited\n")
    assert report.main(["--records", str(tmp_path), "--out", str(out), "--check"]) == 1


def test_another_run_is_rendered_and_its_ratios_compared(tmp_path):
    def official_rec(ours, theirs):
        return {"command": "python -m ddpwm.bench.official --tiny", "started": "s", "finished": "f",
                "machine": {"cpu": "CPU-A"}, "load_average_start": 0.5, "load_average_end": 0.5, "reps": 7,
                "warmup": "one call", "runs": [{"batch": 32, "dtype": "fp32", "load_average": [0.5, 0.5], "models": {
                    "ours_ddpwm": {"samples_per_s": ours}, "official_ddpwm": {"samples_per_s": theirs}}}]}

    (tmp_path / "official_ddpwm.json").write_text(json.dumps(official_rec(30.0, 20.0)))  # 1.50x
    (tmp_path / "rerun").mkdir()
    rec = official_rec(22.0, 20.0)  # 1.10x: 27 % below the main run
    rec["machine"] = {"cpu": "CPU-B"}
    (tmp_path / "rerun" / "official_ddpwm.json").write_text(json.dumps(rec))
    (tmp_path / "empty").mkdir()  # a folder without records is not a run
    runs = report.load_runs(tmp_path)
    assert list(runs) == ["rerun"]
    rows = report.agreement_rows(report.load_records(tmp_path), runs)
    assert rows == [["rerun", "DDP-WM fp32 / official fp32", "batch 32", "1.50x", "1.10x", "-27%", "no"]]
    out = tmp_path / "benchmarks.md"
    assert report.main(["--records", str(tmp_path), "--out", str(out)]) == 0
    text = out.read_text()
    assert "## Another run: `rerun` (CPU-B)" in text and "### Speed targets" in text
    assert "| rerun | DDP-WM fp32 / official fp32 | batch 32 | 1.50x | 1.10x | -27% | no |" in text

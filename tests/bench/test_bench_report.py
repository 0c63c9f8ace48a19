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
    text = report.render(report.load_records(records), notes.read_text() if notes.is_file() else None)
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

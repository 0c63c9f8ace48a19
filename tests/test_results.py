"""Results as data: records checked and appended atomically, docs' tables rendered from the files."""

from concurrent.futures import ProcessPoolExecutor

import pytest

from ddpwm.utils.results import ResultsError, append_record, read_records, render_doc

ROW = {"task": "wall", "setting": "demo", "model": "ddpwm", "variant": None, "seed": 0, "episodes": 50, "successes": 41, "final_distance": 2.5,
       "decision_s": 1.25, "k": 14.0}


def test_records_are_checked_and_a_rerun_replaces_its_row(tmp_path):
    path = tmp_path / "results" / "planning.json"
    append_record(path, "planning", ROW)
    append_record(path, "planning", {**ROW, "model": "dense", "successes": 30, "k": None})
    append_record(path, "planning", {**ROW, "successes": 44})  # the same task/setting/model/seed: replaces
    append_record(path, "planning", {**ROW, "setting": "cpu112", "successes": 7})  # another protocol: a new row
    append_record(path, "planning", {**ROW, "variant": "rollout3", "successes": 45})  # a model variant: a new row
    records = read_records(path)
    assert [(r["setting"], r["model"], r["variant"], r["successes"]) for r in records] == [
        ("cpu112", "ddpwm", None, 7), ("demo", "ddpwm", None, 44), ("demo", "ddpwm", "rollout3", 45),
        ("demo", "dense", None, 30)]
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".")]  # no temp file left
    with pytest.raises(ResultsError, match=r"field 'episodes' = '50' is a str, expected int"):
        append_record(path, "planning", {**ROW, "episodes": "50"})
    with pytest.raises(ResultsError, match=r"missing fields \['k'\]"):
        append_record(path, "planning", {k: v for k, v in ROW.items() if k != "k"})
    with pytest.raises(ResultsError, match="model 'dreamer'"):
        append_record(path, "planning", {**ROW, "model": "dreamer"})
    assert len(read_records(path)) == 4  # refused records changed nothing
    path.write_text("{oops")
    with pytest.raises(ResultsError, match="planning.json: not valid JSON"):
        read_records(path)


def _append_seeds(path, seeds):
    for seed in seeds:
        append_record(path, "planning", {**ROW, "seed": seed})


def test_concurrent_writers_lose_no_record(tmp_path):
    # plan.py runs that finish together each read, extend and rewrite the file: without the folder lock one
    # rewrite drops the other's record
    path = tmp_path / "results" / "planning.json"
    with ProcessPoolExecutor(4) as pool:
        list(pool.map(_append_seeds, [path] * 4, [range(i, 60, 4) for i in range(4)]))
    assert sorted(r["seed"] for r in read_records(path)) == list(range(60))
    assert not [p for p in path.parent.iterdir() if p.name != "planning.json"]  # no lock or temp file left


def test_a_doc_renders_its_tables_from_the_data(tmp_path):
    append_record(tmp_path / "results" / "planning.json", "planning", ROW)
    doc = tmp_path / "reproduction.md"
    doc.write_text("# Results\n<!-- results:planning -->\nstale table\n<!-- /results:planning -->\nafter\n")
    assert render_doc(doc) == ["planning"]
    text = doc.read_text()
    assert "stale" not in text and "| wall | demo | ddpwm | — | 0 | 50 | 41 | 2.500 | 1.250 | 14.000 |" in text
    assert text.endswith("<!-- /results:planning -->\nafter\n")
    before = doc.read_text()
    render_doc(doc)  # rendering again changes nothing
    assert doc.read_text() == before



def test_a_seed_summary_renders_mean_and_worst_seed_from_the_planning_rows(tmp_path):
    path = tmp_path / "results" / "planning.json"
    for seed, successes in ((0, 40), (1, 45), (2, 20)):
        append_record(path, "planning", {**ROW, "seed": seed, "successes": successes})
    append_record(path, "planning", {**ROW, "model": "dense", "seed": 0})  # one seed only: no summary row
    for seed, dist in ((0, 1.0), (1, 1.5)):  # Chamfer tasks: the mean final distance, worst = the largest
        append_record(path, "planning", {**ROW, "task": "rope", "seed": seed, "successes": None,
                                         "final_distance": dist})
    doc = tmp_path / "reproduction.md"
    doc.write_text("<!-- results:planning_seeds -->\n<!-- /results:planning_seeds -->\n")
    assert render_doc(doc) == ["planning_seeds"]
    lines = doc.read_text().splitlines()
    assert len(lines) == 2 + 2 + 2  # the markers, the header, one row per task with two or more seeds
    # rates 0.8 / 0.9 / 0.4: mean 0.7, sample s.d. 0.265, s.e. 0.153; worst 0.4
    row = "| wall | demo | ddpwm | — | 3 | 0: 40/50, 1: 45/50, 2: 20/50 | success rate | 0.700 ± 0.153 | 0.400 |"
    assert row in lines
    assert "| rope | demo | ddpwm | — | 2 | 0: 1.000, 1: 1.500 | chamfer | 1.250 ± 0.250 | 1.500 |" in lines

"""``ddpwm.analysis.paired``: episode-by-episode comparison of planning runs, matched by episode seed."""

import json

import numpy as np
import pytest

from ddpwm.analysis import paired
from ddpwm.utils.results import read_records, render_doc


def write(path, key, finals, seeds):
    path.write_text(json.dumps({key: [{"index": i, "seed": s, "final": {"chamfer": f}}
                                      for i, (s, f) in enumerate(zip(seeds, finals, strict=True))]}))
    return path


def test_pairs_are_matched_by_seed_and_the_difference_is_its_mean_and_standard_error(tmp_path):
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0, 2, 8), rng.uniform(0, 2, 8)
    seeds = [99 * n + 1 for n in range(8)]
    # the oracle_plan layout for the reference, plan.py's for the other, which has only the first 6 episodes
    # and lists them in another order
    ra = write(tmp_path / "a.json", "episodes", a.tolist(), seeds)
    (tmp_path / "plan").mkdir()  # plan.py's run folder, given as the folder
    write(tmp_path / "plan" / "results.json", "episodes_detail", b[:6][::-1].tolist(), seeds[:6][::-1])
    out = paired.main(["--run", f"nothing={ra}", "--run", f"model={tmp_path / 'plan'}",
                       "--json", str(tmp_path / "out.json")])
    (pair,) = out["pairs"]
    d = b[:6] - a[:6]
    assert pair["episodes"] == 6 and pair["a"] == "nothing" and pair["b"] == "model"
    assert pair["diff"] == pytest.approx(d.mean())
    assert pair["diff_se"] == pytest.approx(d.std(ddof=1) / np.sqrt(6))
    assert pair["b_lower"] == int((d < 0).sum()) and pair["b_higher"] == int((d > 0).sum())
    assert out["runs"]["nothing"]["episodes"] == 8 and out["runs"]["nothing"]["mean"] == pytest.approx(a.mean())
    assert json.loads((tmp_path / "out.json").read_text())["pairs"][0]["diff"] == pytest.approx(d.mean())


def test_runs_that_cannot_be_compared_are_refused_with_the_reason(tmp_path):
    ra = write(tmp_path / "a.json", "episodes", [1.0, 2.0], [1, 100])
    other_seed = write(tmp_path / "b.json", "episodes", [1.0, 2.0], [2, 3])
    with pytest.raises(ValueError, match="share no episode"):
        paired.main(["--run", f"a={ra}", "--run", f"b={other_seed}"])
    with pytest.raises(ValueError, match="no final 'pos_dist'.*chamfer"):
        paired.main(["--run", f"a={ra}", "--run", f"b={ra}", "--metric", "pos_dist"])
    (tmp_path / "c.json").write_text(json.dumps({"metrics": {}}))
    with pytest.raises(ValueError, match="c.json: no per-episode list"):
        paired.main(["--run", f"a={ra}", "--run", f"c={tmp_path / 'c.json'}"])
    with pytest.raises(FileNotFoundError, match="missing: no such results file"):
        paired.main(["--run", f"a={ra}", "--run", f"b={tmp_path / 'missing'}"])
    with pytest.raises(SystemExit):
        paired.main(["--run", f"a={ra}"])


def test_recorded_pairs_are_rows_of_the_paired_table_and_a_rerun_replaces_them(tmp_path):
    seeds = [99 * n + 1 for n in range(4)]
    ra = write(tmp_path / "a.json", "episodes", [1.0, 2.0, 3.0, 4.0], seeds)
    rb = write(tmp_path / "b.json", "episodes_detail", [0.5, 2.5, 2.0, 3.0], seeds)
    rc = write(tmp_path / "c.json", "episodes_detail", [1.5, 1.0, 3.5, 4.0], seeds)
    rec = tmp_path / "results" / "paired.json"
    args = ["--run", f"nothing={ra}", "--run", f"ddpwm={rb}", "--run", f"dense={rc}", "--record", str(rec),
            "--record-task", "rope", "--record-setting", "cpu112", "--record-seed", "0"]
    paired.main(args)
    paired.main(args)  # the same rows again: replaced, not duplicated
    rows = read_records(rec)
    assert sorted((r["a"], r["b"]) for r in rows) == [("ddpwm", "dense"), ("nothing", "ddpwm"), ("nothing", "dense")]
    row = next(r for r in rows if (r["a"], r["b"]) == ("nothing", "ddpwm"))
    assert row["diff"] == pytest.approx(-0.5) and (row["b_lower"], row["b_higher"]) == (3, 1)
    assert row["task"] == "rope" and row["variant"] is None and row["metric"] == "chamfer"
    doc = tmp_path / "doc.md"
    doc.write_text("<!-- results:paired -->\n<!-- /results:paired -->\n")
    assert render_doc(doc) == ["paired"] and "| rope | cpu112 |" in doc.read_text()
    with pytest.raises(SystemExit):  # a row needs its task and setting
        paired.main(["--run", f"a={ra}", "--run", f"b={rb}", "--record", str(rec)])


def test_a_name_with_several_runs_pools_them_per_episode_before_pairing(tmp_path):
    rng = np.random.default_rng(1)
    seeds = [99 * n + 1 for n in range(6)]
    a = rng.uniform(0, 2, (3, 6))  # three training seeds of one model on the same six goals
    b = rng.uniform(0, 2, (3, 6))
    ra = [write(tmp_path / f"a{i}.json", "episodes_detail", a[i].tolist(), seeds) for i in range(3)]
    # the last run of b has only the first five goals: the pooled name keeps those every run has
    rb = [write(tmp_path / f"b{i}.json", "episodes_detail", b[i][: 6 - (i == 2)].tolist(), seeds[: 6 - (i == 2)])
          for i in range(3)]
    out = paired.main(["--run", "a=" + ",".join(map(str, ra)), "--run", "b=" + ",".join(map(str, rb))])
    (pair,) = out["pairs"]
    d = b[:, :5].mean(0) - a[:, :5].mean(0)  # per goal: the mean over seeds, then the pair over goals
    assert pair["episodes"] == 5 and out["runs"]["a"]["episodes"] == 6 and out["runs"]["b"]["episodes"] == 5
    assert pair["diff"] == pytest.approx(d.mean())
    assert pair["diff_se"] == pytest.approx(d.std(ddof=1) / np.sqrt(5))
    other = write(tmp_path / "other.json", "episodes_detail", [1.0], [7])
    with pytest.raises(ValueError, match="b: its 2 runs share no episode"):
        paired.main(["--run", f"a={ra[0]}", "--run", f"b={rb[0]},{other}"])


def test_successes_are_paired_with_the_exact_sign_test_of_the_discordant_episodes(tmp_path):
    seeds = [99 * n + 1 for n in range(11)]
    def run(name, wins):
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps({"episodes": [{"index": i, "seed": s, "success": w, "final": {"pos_dist": 1.0}}
                                                 for i, (s, w) in enumerate(zip(seeds, wins, strict=True))]}))
        return f"{name}={path}"
    a = [True] * 9 + [False, False]  # 9 solved, two of them by a alone
    b = [True] * 7 + [False, False, True, True]  # 9 solved, two of them by b alone: discordant 2 vs 2
    c = [False] * 9 + [True, True]  # a alone solves 9, c alone 2 -> p = 2 * (1 + 11 + 55) / 2**11
    out = paired.main(["--metric", "pos_dist", "--run", run("a", a), "--run", run("b", b), "--run", run("c", c)])
    ab, ac, _ = out["successes"]
    assert (ab["both"], ab["a_only"], ab["b_only"], ab["sign_test_p"]) == (7, 2, 2, 1.0)
    assert (ac["both"], ac["a_only"], ac["b_only"]) == (0, 9, 2)
    assert ac["sign_test_p"] == pytest.approx(2 * (1 + 11 + 55) / 2**11)
    # a pooled run (several files under one name) has no single success per episode: no success pairs
    out = paired.main(["--metric", "pos_dist", "--run", run("a", a), "--run",
                       f"bc={tmp_path / 'b.json'},{tmp_path / 'c.json'}"])
    assert "successes" not in out

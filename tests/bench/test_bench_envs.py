"""The planar tasks' benchmark script (``python -m ddpwm.bench.envs``) at tiny settings."""

from ddpwm.bench import envs as bench

PLANAR = ["pusht", "pointmaze", "wall"]


def test_bench_measures_each_env(tmp_path):
    out = tmp_path / "bench.json"
    res = bench.main(["--steps", "20", "--num-envs", "0", "--image-size", "32", "--json", str(out)])
    assert set(res["envs"]) == set(PLANAR)
    for r in res["envs"].values():
        assert r["step_per_s"] > 0 and r["policy_step_per_s"] > 0
    assert out.exists()

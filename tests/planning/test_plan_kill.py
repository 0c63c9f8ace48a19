"""``kill -9`` of a running plan.py loses at most the episodes in progress: the same command run again into its
folder plans the rest and ends with the episodes of an uninterrupted run."""

import json
import os
import subprocess
import sys
import time

from conftest import compose

# one episode per batch (the same batch sizes with and without the kill, so the rollouts are identical), and a
# search slow enough for the kill to land while episodes remain
PLAN = ["env=wall", "env.kwargs.image_size=56", "eval.episodes=12", "eval.batch_episodes=1", "eval.step_budget=10",
        "planner.num_samples=32", "planner.num_elites=4", "planner.iterations=12", "eval.progress=false",
        "eval.record_videos=0"]


def _start(repo_root, ckpt, run_dir, log):
    cmd = [sys.executable, str(repo_root / "plan.py"), f"ckpt={ckpt}", *PLAN, f"hydra.run.dir={run_dir}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "1"}
    return subprocess.Popen(cmd, cwd=run_dir.parent, env=env, stdout=log, stderr=subprocess.STDOUT)


def test_kill_9_loses_at_most_the_episodes_in_progress(repo_root, smoke_dense_ckpt, tmp_path):
    import plan

    whole = plan.plan(compose("plan", [f"ckpt={smoke_dense_ckpt}", *PLAN]), tmp_path / "whole")

    run_dir, log_path = tmp_path / "killed", tmp_path / "killed.log"
    progress = run_dir / "progress.json"
    with open(log_path, "w") as log:
        proc = _start(repo_root, smoke_dense_ckpt, run_dir, log)
        deadline = time.monotonic() + 300
        done = 0
        while time.monotonic() < deadline and proc.poll() is None:
            if progress.is_file():
                done = len(json.loads(progress.read_text())["episodes"])  # atomic writes: never half a file
                if done >= 2:
                    break
            time.sleep(0.02)
        assert proc.poll() is None, f"plan.py ended before the kill:\n{log_path.read_text()}"
        proc.kill()
        proc.wait(timeout=30)
    kept = json.loads(progress.read_text())["episodes"]
    assert 2 <= len(kept) < 12 and not (run_dir / "results.json").exists()

    with open(log_path, "a") as log:
        proc = _start(repo_root, smoke_dense_ckpt, run_dir, log)
        assert proc.wait(timeout=300) == 0, log_path.read_text()
    resumed = json.loads((run_dir / "results.json").read_text())
    assert f"{len(kept)} of its episodes already planned" in log_path.read_text()
    assert resumed["episodes_detail"] == whole["episodes_detail"]
    assert resumed["success_rate"] == whole["success_rate"]

"""trainer=ddp: Lightning DDP with 2 CPU processes (gloo), through train.py as a user runs it."""

import os
import subprocess
import sys

import pytest
import torch

from ddpwm import checkpoints as ck


@pytest.mark.slow
def test_ddp_two_cpu_processes(tmp_path, smoke_data_root, repo_root):
    cmd = [sys.executable, "train.py", "stage=localizer", "debug=smoke", "trainer=ddp", "trainer.accelerator=cpu",
           "trainer.devices=2", f"paths.output_root={tmp_path}", f"smoke_data.root={smoke_data_root}"]
    env = dict(os.environ, DDPWM_CACHE_DIR=str(tmp_path / "cache"))
    proc = subprocess.run(cmd, cwd=repo_root, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "Starting with 2 processes" in proc.stdout + proc.stderr
    last = tmp_path / "smoke" / "localizer" / "checkpoints" / "last.ckpt"
    ckpt = ck.read_checkpoint(last)
    # 4 batches per epoch and rank (limit_train_batches), 3 epochs: the step counter is per optimizer step
    assert ckpt["global_step"] == 12 and ckpt["hyper_parameters"]["stage"] == "localizer"
    assert all(torch.isfinite(v).all() for v in ckpt["state_dict"].values())

"""pretrain.py: encoder pretraining on its own root config (pretrain.yaml), fitted, resumed and finished by the
same code as train.py's stages (ddpwm.training.run); its encoder.pt is where train.py's experiments look."""

import os
import subprocess
import sys

import torch

from ddpwm.models.encoders import build_encoder
from ddpwm.training.run import fit, stage_finished


def test_pretrain_entry_writes_the_encoder_and_resumes(repo_root, smoke_overrides, smoke_data_root, tmp_path,
                                                       cfg_pretrain):
    # the entry point as a user runs it, with pretraining's budget (max_steps, no epoch limit) cut short
    budget = ["trainer.max_epochs=-1"]
    cmd = [sys.executable, str(repo_root / "pretrain.py"),
           *smoke_overrides(tmp_path, smoke_data_root, *budget, "trainer.max_steps=2")]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "1"}
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    stage_dir = tmp_path / "smoke" / "encoder"
    last = stage_dir / "checkpoints" / "last.ckpt"
    first = torch.load(last, weights_only=True)
    assert first["global_step"] == 2 and first["hyper_parameters"]["stage"] == "encoder"
    assert (stage_dir / "config.yaml").is_file() and (stage_dir / "finished.json").is_file()
    encoder = build_encoder({"kind": "pretrained", "ckpt": str(stage_dir / "encoder.pt"), "image_size": 56,
                             "patch_size": 8})
    assert encoder(torch.zeros(1, 3, 56, 56, dtype=torch.uint8)).shape[:2] == (1, 49)

    # ckpt_path=last continues it in the same folder, as for every stage
    cfg, _ = cfg_pretrain(*budget, "trainer.max_steps=4", "ckpt_path=last")
    assert not stage_finished(cfg)  # other limits than the finished run's
    metrics = fit(cfg)
    resumed = torch.load(last, weights_only=True)
    assert resumed["global_step"] == 4 and "val/loss" in metrics  # continued, not restarted
    assert stage_finished(cfg)

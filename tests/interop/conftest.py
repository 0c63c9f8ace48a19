"""Shared by the interop tests: the committed reference fixtures, tiny encoders that fit them, imported files."""

import json
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # plan.py lives at the repository root

FIXTURES = Path(__file__).resolve().parent / "fixtures"
DINO_CKPT = FIXTURES / "dino_wm_tiny" / "checkpoints" / "model_latest.pth"
DDP_CKPT = FIXTURES / "ddp_wm_tiny" / "checkpoints" / "model_latest.pth"
# seeded random DINOv2 encoders of the fixtures' sizes: 16-d tokens, 4 x 4 patches (56 px) / 8 x 8 (112 px)
TINY_ARCH = {"hidden_size": 16, "num_hidden_layers": 1, "num_attention_heads": 2, "mlp_ratio": 2}
DINO_ENCODER = {"pretrained": False, "image_size": 56, "arch": TINY_ARCH}
DDP_ENCODER = {"pretrained": False, "image_size": 112, "arch": TINY_ARCH}
# the fixtures' raw sizes: Wall's proprio (2) and model-step action (frameskip 5 x 2)
WALL_STATS = {"action_mean": [0.0, 0.0], "action_std": [1.0, 1.0], "proprio_mean": [32.0, 32.0],
              "proprio_std": [16.0, 16.0]}
TOL = 1e-4


def max_err(a: torch.Tensor, b: torch.Tensor) -> float:
    assert a.shape == b.shape, (a.shape, b.shape)
    return float((a.float() - b.float()).abs().max())


@pytest.fixture(scope="session")
def stats_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("stats") / "wall_stats.json"
    path.write_text(json.dumps(WALL_STATS))
    return path


@pytest.fixture(scope="session")
def dino_io() -> dict:
    return torch.load(FIXTURES / "dino_wm_tiny_io.pt", weights_only=True)


@pytest.fixture(scope="session")
def ddp_io() -> dict:
    return torch.load(FIXTURES / "ddp_wm_tiny_io.pt", weights_only=True)


@pytest.fixture(scope="session")
def dino_import(tmp_path_factory, stats_file) -> dict:
    """The DINO-WM fixture converted (model + decoder), with stats: the result dict of import_checkpoint."""
    from ddpwm.interop import import_checkpoint

    out = tmp_path_factory.mktemp("dino_import") / "dense.ckpt"
    return import_checkpoint("dino_wm", DINO_CKPT, out, encoder=DINO_ENCODER, stats=stats_file)


@pytest.fixture(scope="session")
def ddp_import(tmp_path_factory, stats_file) -> dict:
    from ddpwm.interop import import_checkpoint

    out = tmp_path_factory.mktemp("ddp_import") / "ddpwm.ckpt"
    return import_checkpoint("ddp_wm", DDP_CKPT, out, encoder=DDP_ENCODER, stats=stats_file)

"""The bf16 inference fast path: a cast copy (the trained model untouched, the encoder shared), fp32 inputs accepted,
and rollouts that match fp32 within the stated tolerance."""

import pytest
import torch
from models_tiny import spread_localizer, tiny_ddpwm, tiny_dense

from ddpwm.models import build_world_model
from ddpwm.models import precision
from ddpwm.models.precision import inference_copy, resolve_dtype, token_error

#: relative RMS error of the bf16 visual tokens against fp32, per rollout step: bf16 keeps 8 bits of mantissa
#: (~4e-3 relative per rounding); these tiny models measure 4e-3, 6e-3, 9e-3 over 3 steps, the bound leaves 2-3x
#: room (paper-scale figures: docs/benchmarks.md, python -m ddpwm.bench.accuracy)
REL_TOL = 2e-2


def test_resolve_dtype():
    assert resolve_dtype("fp32", "cpu") == torch.float32
    assert resolve_dtype("bf16", "cpu") == torch.bfloat16
    assert resolve_dtype("auto", "cpu") in (torch.float32, torch.bfloat16)
    with pytest.raises(ValueError, match="dtype must be one of"):
        resolve_dtype("fp16", "cpu")


def test_training_precision_is_bf16_autocast_only_on_bf16_hardware(monkeypatch):
    monkeypatch.setattr(precision, "cpu_has_fast_bf16", lambda: True)
    assert precision.training_precision("auto") == "bf16-mixed"
    monkeypatch.setattr(precision, "cpu_has_fast_bf16", lambda: False)
    assert precision.training_precision("auto") == "32-true"
    assert precision.training_precision("bf16-mixed") == "bf16-mixed"  # an explicit setting is kept


@pytest.mark.parametrize("kind", ["ddpwm", "dense"])
def test_bf16_copy_matches_fp32(kind):
    torch.manual_seed(0)
    wm = build_world_model(kind, tiny_ddpwm() if kind == "ddpwm" else tiny_dense()).eval()
    if kind == "ddpwm":
        spread_localizer(wm)
        wm.cfg.primary.k_min = wm.cfg.num_patches  # every patch predicted: the comparison does not hinge on a mask flip
    fast = inference_copy(wm, torch.bfloat16)
    assert fast is not wm and fast.compute_dtype == torch.bfloat16 and wm.compute_dtype == torch.float32
    assert inference_copy(wm, torch.float32) is wm
    g = torch.Generator().manual_seed(0)
    cfg = wm.cfg
    z0 = wm.encode_tokens(torch.randn(4, 3, cfg.num_patches, cfg.visual_dim, generator=g),
                          torch.randn(4, 3, cfg.proprio_dim, generator=g))
    hist, actions = torch.randn(4, 2, cfg.action_dim, generator=g), torch.randn(4, 3, cfg.action_dim, generator=g)
    err = token_error(wm, fast, z0, actions, hist)
    assert max(err["rel_rms"]) < REL_TOL, err
    with torch.no_grad():
        out = fast.rollout(z0, actions, hist)
    assert out["visual"].dtype == torch.bfloat16


def test_copy_shares_the_encoder():
    torch.manual_seed(0)
    wm = build_world_model("dense", tiny_dense()).eval()
    enc = torch.nn.Linear(2, 2)
    enc.embed_dim, enc.num_patches = wm.visual_dim, wm.cfg.num_patches
    wm.attach_encoder(enc)
    fast = inference_copy(wm, torch.bfloat16)
    assert fast.encoder is enc and wm.encoder is enc and enc.weight.dtype == torch.float32

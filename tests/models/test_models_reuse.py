"""Once-per-decision reuse: a grouped rollout (the observed frames given once per CEM problem) is the rollout of the
repeated context, bitwise in fp32, for DDP-WM (both fusion layouts) and the dense model."""

import pytest
import torch
from models_tiny import spread_localizer, tiny_ddpwm, tiny_dense

from ddpwm.models import build_world_model


def problem(wm, G, S, h, H, seed=0):
    g = torch.Generator().manual_seed(seed)
    cfg = wm.cfg
    z0 = wm.encode_tokens(torch.randn(G, h, cfg.num_patches, cfg.visual_dim, generator=g),
                          torch.randn(G, h, cfg.proprio_dim, generator=g))
    hist = torch.randn(G, h - 1, cfg.action_dim, generator=g) if h > 1 else None
    actions = torch.randn(G * S, H, cfg.action_dim, generator=g)
    return z0, hist, actions


def repeated(z0, hist, S):
    rep = lambda t: t.repeat_interleave(S, dim=0)
    return {k: rep(v) for k, v in z0.items()}, None if hist is None else rep(hist)


def models():
    torch.manual_seed(0)
    ddp = build_world_model("ddpwm", tiny_ddpwm())
    spread_localizer(ddp)
    post = build_world_model("ddpwm", tiny_ddpwm(fusion=dict(heads=2, dropout=0.0, norm="post", temporal_index="start"),
                                                 token_feedback=True))
    spread_localizer(post)
    dense = build_world_model("dense", tiny_dense())
    return {"ddpwm": ddp, "ddpwm_post": post, "dense": dense}


@pytest.mark.parametrize("name", ["ddpwm", "ddpwm_post", "dense"])
@pytest.mark.parametrize("h", [1, 2, 3])
def test_grouped_rollout_is_bitwise_the_repeated_rollout(name, h):
    wm = models()[name].eval()
    G, S, H = 2, 5, 4
    z0, hist, actions = problem(wm, G, S, h, H)
    zr, hr = repeated(z0, hist, S)
    with torch.no_grad():
        torch.manual_seed(1)  # DDP-WM's padding noise comes from the global RNG
        grouped = wm.rollout(z0, actions, hist, group=S)
        torch.manual_seed(1)
        plain = wm.rollout(zr, actions, hr)
    for k in ("visual", "proprio"):
        assert grouped[k].shape == plain[k].shape
        assert torch.equal(grouped[k], plain[k]), (name, h, k, (grouped[k] - plain[k]).abs().max())


def test_dense_last_frame_path_is_the_full_forward():
    """predict_next computes only the last frame in the last block; the full teacher-forcing pass agrees."""
    wm = models()["dense"].eval()
    z0, hist, actions = problem(wm, 3, 1, 3, 1)
    with torch.no_grad():
        tokens = wm.tokens(z0, torch.cat([hist, actions], 1))
        full = wm(tokens)[:, -1]
        nxt = wm.predict_next(tokens)
    assert torch.equal(nxt["visual"], full[..., : wm.visual_dim])


def test_grouped_rollout_checks_its_rows():
    wm = models()["dense"].eval()
    z0, hist, actions = problem(wm, 2, 3, 2, 2)
    with pytest.raises(ValueError, match="action rows"):
        wm.rollout(z0, actions[:5], hist, group=3)

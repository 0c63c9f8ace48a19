"""Tiny model configs imported by the model tests: 4x4 patch grid, 32-d visual tokens, one or two layers."""


import torch

from ddpwm.models import DDPWMConfig, DenseConfig

TINY = dict(num_patches=16, visual_dim=32, proprio_dim=3, action_dim=4, proprio_emb_dim=5, action_emb_dim=5,
            num_hist=3)


def tiny_ddpwm(**kw) -> DDPWMConfig:
    return DDPWMConfig(**{**TINY, **dict(
        fusion=dict(heads=2, dropout=0.0),
        localizer=dict(proj_dim=16, depth=1, heads=2, head_dim=8, dropout=0.0),
        primary=dict(depth=2, heads=2, head_dim=8, mlp_dim=32, dropout=0.0, k_min=4),
        lrm=dict(heads=2),
    ), **kw})


def tiny_dense(**kw) -> DenseConfig:
    return DenseConfig(**{**TINY, **dict(depth=2, heads=2, head_dim=8, mlp_dim=32, dropout=0.0), **kw})


def spread_localizer(wm, seed=0):
    """Make a random-init localizer flag some patches and not others (its head starts at p = prior)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for lin in wm.localizer.head[::2]:
            lin.weight.normal_(0, 2.0 / lin.in_features**0.5, generator=g)
        wm.localizer.head[-1].bias.fill_(-3.5)

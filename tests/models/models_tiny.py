"""Tiny model configs imported by the model tests: 4x4 patch grid, 32-d visual tokens, one or two layers."""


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



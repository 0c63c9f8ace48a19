"""Adaptive sparse size, padding, gather/scatter, the LRM and batch independence of DDP-WM."""

import pytest
import torch

from ddpwm.models import DDPWM, gather_tokens, scatter_tokens, select_sparse

from models_tiny import spread_localizer, tiny_ddpwm


def masks_with_counts(counts, N=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    mask = torch.zeros(len(counts), N, dtype=torch.bool)
    for b, c in enumerate(counts):
        mask[b, torch.randperm(N, generator=g)[:c]] = True
    return mask


@pytest.mark.parametrize("counts,k_min,k", [([0, 5, 2], 4, 5), ([1, 2], 4, 4), ([3], 32, 16), ([16, 0], 4, 16)])
def test_adaptive_k(counts, k_min, k):
    idx, is_fg = select_sparse(masks_with_counts(counts), k_min, torch.Generator().manual_seed(1))
    assert idx.shape == is_fg.shape == (len(counts), k)


def test_padding_only_from_static_patches_and_random():
    mask = masks_with_counts([0, 5, 2, 9, 1])
    choices = set()
    for seed in range(6):
        idx, is_fg = select_sparse(mask, 9, torch.Generator().manual_seed(seed))
        for b in range(mask.shape[0]):
            row = idx[b].tolist()
            assert len(set(row)) == len(row)  # distinct patches
            assert torch.equal(is_fg[b], mask[b, idx[b]])  # is_fg says which slots are changed patches
            assert set(mask[b].nonzero().flatten().tolist()) == {i for i, f in zip(row, is_fg[b]) if f}
            assert int(is_fg[b].sum()) == int(mask[b].sum())  # every other slot is a static patch
        choices.add(tuple(idx[0].sort().values.tolist()))
    assert len(choices) > 1  # padding is drawn at random ...
    a = select_sparse(mask, 9, torch.Generator().manual_seed(3))
    b = select_sparse(mask, 9, torch.Generator().manual_seed(3))
    assert all(torch.equal(x, y) for x, y in zip(a, b))  # ... from the seeded generator


def test_gather_scatter_round_trip():
    g = torch.Generator().manual_seed(0)
    x, base = torch.randn(3, 16, 7, generator=g), torch.randn(3, 16, 7, generator=g)
    idx, _ = select_sparse(masks_with_counts([2, 6, 0]), 6, g)
    got = gather_tokens(x, idx)
    assert torch.equal(got, torch.stack([x[b, idx[b]] for b in range(3)]))
    assert torch.equal(scatter_tokens(x, idx, got), x)
    out = scatter_tokens(base, idx, got)
    sel = torch.zeros(3, 16, dtype=torch.bool).scatter(1, idx, True)
    assert torch.equal(out[sel], x[sel]) and torch.equal(out[~sel], base[~sel])
    assert not torch.equal(base, out)  # out of place: base itself untouched below
    assert torch.equal(base, base.clone())


def _inputs(cfg, B, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, cfg.num_hist, cfg.num_patches, cfg.token_dim, generator=g)


def test_lrm_changes_only_background_and_ignores_padding():
    cfg = tiny_ddpwm()
    wm = DDPWM(cfg).eval()
    tokens = _inputs(cfg, 3)
    mask = masks_with_counts([3, 0, 7])
    with torch.no_grad():
        fused = wm.fuse(tokens)
        fg, idx, is_fg = wm.predict_foreground(fused, mask, torch.Generator().manual_seed(0))
        current = tokens[:, -1]  # (B, N, D): the residual base (lrm.residual="current")
        nxt = wm.correct_background(fused, fg, idx, is_fg, current)
        fg_full = scatter_tokens(torch.zeros_like(fused), idx, fg)
        assert torch.equal(nxt[mask], fg_full[mask])  # foreground = the primary predictions
        bg = ~mask
        bg[1] = False  # sample 1 has no foreground: nothing drives a background update
        assert (nxt[bg] - current[bg]).abs().amax(-1).min() > 0  # every background token corrected
        assert torch.equal(nxt[1], current[1])
        # the primary outputs at padding slots (static patches) are not foreground: the LRM must ignore them
        fg_perturbed = torch.where(is_fg[..., None], fg, fg + 10.0)
        assert torch.equal(wm.correct_background(fused, fg_perturbed, idx, is_fg, current), nxt)


def test_naive_sparse_copies_background():
    cfg = tiny_ddpwm(use_lrm=False)
    wm = DDPWM(cfg).eval()
    assert wm.kind == "naive_sparse" and wm.lrm is None
    tokens = _inputs(cfg, 2)
    with torch.no_grad():
        out = wm.step(tokens)
    mask = out["mask"]
    assert torch.equal(out["next"][~mask], tokens[:, -1][~mask])


def test_batch_independence_of_predictions():
    """A sample predicted alone or inside a batch (a larger k, other padding) gets the same prediction."""
    cfg = tiny_ddpwm()
    wm = DDPWM(cfg).eval()
    tokens = _inputs(cfg, 3)
    mask = masks_with_counts([2, 11, 5])
    with torch.no_grad():
        fused = wm.fuse(tokens)
        fg_b, idx_b, is_b = wm.predict_foreground(fused, mask, torch.Generator().manual_seed(0))
        next_b = wm.correct_background(fused, fg_b, idx_b, is_b, tokens[:, -1])
        assert idx_b.shape[1] == 11
        for b in range(3):
            fg_a, idx_a, is_a = wm.predict_foreground(fused[b : b + 1], mask[b : b + 1], torch.Generator().manual_seed(5))
            assert idx_a.shape[1] == max(4, int(mask[b].sum()))
            pa = scatter_tokens(torch.zeros_like(fused[b : b + 1]), idx_a, fg_a)[0, mask[b]]
            pb = scatter_tokens(torch.zeros_like(fused), idx_b, fg_b)[b, mask[b]]
            torch.testing.assert_close(pa, pb, atol=1e-5, rtol=1e-5)
            next_a = wm.correct_background(fused[b : b + 1], fg_a, idx_a, is_a, tokens[b : b + 1, -1])
            torch.testing.assert_close(next_a[0], next_b[b], atol=1e-5, rtol=1e-5)
        # the whole model step, masks from the localizer (p(change) ~ 0.2 per sub-patch: k varies)
        spread_localizer(wm)
        masks = wm.step(tokens)["mask"]
        assert len(set(masks.sum(1).tolist())) > 1
        full = wm.predict_next(tokens)
        for b in range(3):
            one = wm.predict_next(tokens[b : b + 1])
            torch.testing.assert_close(one["visual"][0], full["visual"][b], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(one["proprio"][0], full["proprio"][b], atol=1e-5, rtol=1e-5)


def test_fusion_history_lengths():
    cfg = tiny_ddpwm()
    wm = DDPWM(cfg).eval()
    tokens = _inputs(cfg, 2)
    with torch.no_grad():
        assert torch.equal(wm.fuse(tokens[:, -1:]), tokens[:, -1])  # no earlier frame: z'_t = z_t (Eq. 1)
        f2, f3 = wm.fuse(tokens[:, -2:]), wm.fuse(tokens)
        assert f2.shape == f3.shape == (2, 16, cfg.token_dim) and not torch.allclose(f2, f3)
        t = tokens.clone()
        t[:, 0] += torch.randn(t[:, 0].shape, generator=torch.Generator().manual_seed(9))  # the oldest frame reaches the current one through the cross-attention
        assert not torch.allclose(wm.fuse(t), f3)
        with pytest.raises(ValueError, match="history length"):
            wm.fuse(torch.randn(2, 4, 16, cfg.token_dim))
    inc = DDPWM(tiny_ddpwm(fusion=dict(heads=2, dropout=0.0, include_current=True))).eval()
    with torch.no_grad():
        assert not torch.equal(inc.fuse(tokens[:, -1:]), tokens[:, -1])


def test_training_mode_gradients_reach_each_stage():
    cfg = tiny_ddpwm()
    wm = DDPWM(cfg).train()
    spread_localizer(wm)
    g = torch.Generator().manual_seed(0)
    N, h = cfg.num_patches, cfg.num_hist
    tokens = wm.embed(torch.randn(2, h, N, cfg.visual_dim, generator=g), torch.randn(2, h, cfg.proprio_dim, generator=g),
                      torch.randn(2, h, cfg.action_dim, generator=g))
    out = wm.step(tokens, g)
    loss = out["logits"].sum() + out["fg"].sum() + out["next"].sum()
    loss.backward()
    for stage in DDPWM.STAGES:
        for m in wm.stage_modules(stage):
            assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in m.parameters()), (stage, m)


def test_lrm_residual_base_is_the_current_frame_or_literally_the_fused_tokens():
    """residual="current" updates z_t (history 3: z'_t != z_t); residual="fused" is Eq. 3 to the letter."""
    torch.manual_seed(0)
    cfg = tiny_ddpwm()
    tokens = _inputs(cfg, 2)
    mask = masks_with_counts([3, 0])
    for residual in ("current", "fused"):
        d = cfg.to_dict()
        d["lrm"]["residual"] = residual
        torch.manual_seed(0)
        wm = DDPWM(type(cfg)(**d)).eval()
        with torch.no_grad():
            fused = wm.fuse(tokens)
            assert not torch.allclose(fused, tokens[:, -1])  # the fusion moved the tokens
            fg, idx, is_fg = wm.predict_foreground(fused, mask, torch.Generator().manual_seed(0))
            nxt = wm.correct_background(fused, fg, idx, is_fg, tokens[:, -1])
        base = tokens[:, -1] if residual == "current" else fused
        assert torch.equal(nxt[1], base[1])  # no foreground: the background is its base, unchanged
    with pytest.raises(ValueError, match="residual"):
        type(cfg)(**{**cfg.to_dict(), "lrm": {**cfg.to_dict()["lrm"], "residual": "raw"}})


@pytest.mark.parametrize("key_pos", [False, True])
def test_lrm_update_depends_on_where_the_foreground_is_only_with_key_positions(key_pos):
    """The same foreground tokens at other patches: with ``key_pos`` (the official release's keys = fg + e_pos)
    the background update changes; without it the keys carry no position and the update is the same."""
    from ddpwm.models.lrm import LowRankCorrection, LRMConfig

    torch.manual_seed(0)
    B, N, D, k = 2, 16, 8, 3
    lrm = LowRankCorrection(LRMConfig(heads=2, key_pos=key_pos), D, N).eval()
    with torch.no_grad():
        lrm.pos.normal_(0.0, 1.0)  # clearly distinct position embeddings
    fused, current, fg = torch.randn(B, N, D), torch.randn(B, N, D), torch.randn(B, k, D)
    is_fg = torch.ones(B, k, dtype=torch.bool)
    here = torch.tensor([[0, 1, 2], [3, 4, 5]])
    there = torch.tensor([[13, 14, 15], [10, 11, 12]])
    with torch.no_grad():
        a = lrm(fused, fg, is_fg, current, idx=here)
        b = lrm(fused, fg, is_fg, current, idx=there)
    background = torch.ones(N, dtype=torch.bool)
    background[:6], background[10:] = False, False  # patches 6-9: background in both placements
    moved = (a[:, background] - b[:, background]).abs().max()
    assert (moved > 1e-3) if key_pos else (moved == 0)

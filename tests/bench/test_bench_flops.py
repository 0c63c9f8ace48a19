"""FLOPs counter: attention is counted under the MATH backend and scales with the tokens; parts sum to the whole."""

import pytest

from ddpwm.bench.flops import count_step
from ddpwm.models import build_world_model

SIZES = dict(num_patches=16, visual_dim=32, proprio_dim=3, action_dim=4, proprio_emb_dim=5, action_emb_dim=5)
DENSE = dict(depth=2, heads=2, head_dim=8, mlp_dim=32, dropout=0.0)
PARTS = dict(fusion=dict(heads=2, dropout=0.0), localizer=dict(proj_dim=16, depth=1, heads=2, head_dim=8, dropout=0.0),
             primary=dict(depth=2, heads=2, head_dim=8, mlp_dim=32, dropout=0.0, k_min=4), lrm=dict(heads=2))


def dense(num_hist):
    return build_world_model("dense", dict(SIZES, num_hist=num_hist, **DENSE)).eval()


def test_attention_counted_and_quadratic_in_tokens():
    D, inner, depth, N = 42, 16, 2, 16  # token width 32 + 5 + 5, 2 heads x 8
    for T in (1, 2):
        r = count_step(dense(T))
        L = T * N
        attention = r["total"] - r["linear_total"]
        # QK^T and AV: 2 matmuls per layer, 2 FLOPs per multiply-add; frame i's N queries score the keys of
        # frames 1..i only (frame-causal, computed frame by frame): N x iN keys, T(T+1)/2 x N^2 in all
        assert attention == depth * 2 * 2 * N * N * T * (T + 1) // 2 * inner
        per_token_linear = 2 * (D * inner * 3 + inner * D + 2 * D * 32)  # q, kv, proj, MLP
        embed = 2 * T * 4 * 5  # the action embedding (proprio is embedded when the latent state is encoded)
        assert r["linear_total"] == depth * L * per_token_linear + embed


def test_ddpwm_parts_sum_to_whole_and_follow_k():
    wm = build_world_model("ddpwm", dict(SIZES, num_hist=3, **PARTS)).eval()
    small = count_step(wm, changed=2)  # fewer changed than k_min: k = k_min
    big = count_step(wm, changed=9)
    assert small["k"] == 4 and big["k"] == 9
    for r in (small, big):
        assert r["other"] == 0
        assert sum(r["parts"].values()) == r["total"]
        assert sum(r["linear_parts"].values()) == r["linear_total"] < r["total"]
        assert all(r["parts"][p] > 0 for p in ("fusion", "localizer", "primary", "lrm"))
    # only the primary predictor and the LRM's keys grow with k
    assert big["parts"]["primary"] > small["parts"]["primary"]
    assert big["parts"]["localizer"] == small["parts"]["localizer"]
    assert big["parts"]["fusion"] == small["parts"]["fusion"]


def test_single_frame_has_no_fusion_cost():
    wm = build_world_model("ddpwm", dict(SIZES, num_hist=1, **PARTS)).eval()
    assert count_step(wm)["parts"]["fusion"] == 0


@pytest.mark.parametrize("bad", [-1, 17])
def test_changed_count_out_of_range(bad):
    wm = build_world_model("ddpwm", dict(SIZES, num_hist=1, **PARTS)).eval()
    with pytest.raises(ValueError, match="changed patch count"):
        count_step(wm, changed=bad)

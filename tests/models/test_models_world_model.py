"""WorldModel interface (DDP-WM, naive sparse, dense): configs, rollout, dense causality, state dict."""

import dataclasses

import pytest
import torch

from ddpwm.models import DDPWM, DDPWMConfig, DenseConfig, DenseWM, build_world_model, paper_config
from ddpwm.models.dense import frame_causal_mask
from models_tiny import spread_localizer, tiny_ddpwm, tiny_dense

KINDS = ["ddpwm", "naive_sparse", "dense"]


def tiny(kind):
    return tiny_dense() if kind == "dense" else tiny_ddpwm(use_lrm=kind == "ddpwm")


def latent(wm, B, T, seed=0):
    g = torch.Generator().manual_seed(seed)
    c = wm.cfg
    return wm.encode_tokens(torch.randn(B, T, c.num_patches, c.visual_dim, generator=g),
                            torch.randn(B, T, c.proprio_dim, generator=g))


@pytest.mark.parametrize("kind", KINDS)
def test_config_round_trip_through_plain_dict(kind):
    cfg = tiny(kind)
    d = cfg.to_dict()
    assert all(isinstance(v, (int, float, bool, str, dict)) for v in d.values())
    again = type(cfg)(**d)
    assert again == cfg
    wm = build_world_model(kind, d)
    assert wm.kind == kind and wm.cfg == cfg


@pytest.mark.parametrize("kind", KINDS)
def test_rollout_shapes_for_every_history_length(kind):
    torch.manual_seed(0)
    wm = build_world_model(kind, tiny(kind)).eval()
    if kind != "dense":
        spread_localizer(wm)  # some patches changed: the sparse path is exercised
    c, B, H = wm.cfg, 2, 5
    actions = torch.randn(B, H, c.action_dim)
    with torch.no_grad():
        for h in range(1, c.num_hist + 1):
            z0 = latent(wm, B, h)
            hist = torch.randn(B, h - 1, c.action_dim) if h > 1 else None
            out = wm.rollout(z0, actions, hist)
            assert out["visual"].shape == (B, H, c.num_patches, c.visual_dim)
            assert out["proprio"].shape == (B, H, c.proprio_emb_dim)
            assert torch.isfinite(out["visual"]).all()
            # the first rollout step is predict() on the observed frames
            acts = actions[:, :1] if h == 1 else torch.cat([hist, actions[:, :1]], 1)
            first = wm.predict(z0, acts)
            torch.testing.assert_close(first["visual"][:, 0], out["visual"][:, 0])
            torch.testing.assert_close(first["proprio"][:, 0], out["proprio"][:, 0])
        with pytest.raises(ValueError, match="hist_actions"):
            wm.rollout(latent(wm, B, 2), actions)


def test_rollout_keeps_a_window_of_num_hist():
    """Step t of a rollout sees only the last num_hist frames: changing an older frame changes nothing."""
    wm = build_world_model("dense", tiny("dense")).eval()
    c = wm.cfg
    z = latent(wm, 1, 4)
    acts = torch.randn(1, 4, c.action_dim)
    with torch.no_grad():
        a = wm.predict(z, acts)
        z2 = {k: v.clone() for k, v in z.items()}
        z2["visual"][:, 0] += 5.0
        b = wm.predict(z2, acts)
    assert torch.equal(a["visual"], b["visual"])


def test_dense_mask_keeps_later_frames_from_earlier_predictions():
    wm = DenseWM(tiny_dense()).eval()
    c = wm.cfg
    g = torch.Generator().manual_seed(0)
    tokens = torch.randn(2, 3, c.num_patches, c.token_dim, generator=g)
    with torch.no_grad():
        out = wm(tokens)
        later = tokens.clone()
        later[:, 2] = torch.randn(later[:, 2].shape, generator=g)
        out_later = wm(later)
        earlier = tokens.clone()
        earlier[:, 0] = torch.randn(earlier[:, 0].shape, generator=g)
        out_earlier = wm(earlier)
    assert torch.equal(out[:, :2], out_later[:, :2])  # frames 0, 1 never see frame 2
    assert not torch.allclose(out[:, 2], out_later[:, 2])
    assert not torch.allclose(out[:, 1], out_earlier[:, 1]) and not torch.allclose(out[:, 2], out_earlier[:, 2])
    m = frame_causal_mask(3, 2)
    assert m.tolist()[2] == [True] * 4 + [False] * 2  # token 2 is in frame 1


@pytest.mark.parametrize("first", [0, 1])
def test_frame_by_frame_attention_is_the_masked_attention(first):
    """SelfAttention.attend_frames equals attend with the frame-causal mask, values and gradients."""
    from ddpwm.models.blocks import SelfAttention

    torch.manual_seed(0)
    attn = SelfAttention(16, heads=2, head_dim=8).eval()
    N, T = 5, 3
    x = torch.randn(2, T * N, 16, requires_grad=True)
    q, k, v = attn.project(x)
    rows = slice(first * N, None)  # queries of frames first.. over the keys of all T frames
    masked = attn.attend(q[:, :, rows], k, v, frame_causal_mask(T, N)[rows])
    split = attn.attend_frames(q[:, :, rows], k, v, N, first)
    torch.testing.assert_close(split, masked, rtol=1e-5, atol=1e-6)
    g1, = torch.autograd.grad(masked.square().sum(), x, retain_graph=True)
    g2, = torch.autograd.grad(split.square().sum(), x)
    torch.testing.assert_close(g2, g1, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="whole frames of 4"):
        attn.attend_frames(q, k, v, 4)


def test_dense_teacher_forcing_matches_step_by_step():
    """One teacher-forced pass gives every frame's prediction: output t equals predicting from frames 0..t."""
    wm = DenseWM(tiny_dense()).eval()
    c = wm.cfg
    tokens = torch.randn(2, 3, c.num_patches, c.token_dim, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        out = wm(tokens)
        for t in range(3):
            torch.testing.assert_close(wm(tokens[:, : t + 1])[:, -1], out[:, t], atol=1e-5, rtol=1e-5)


def test_encoder_is_kept_out_of_the_state_dict():
    from ddpwm.models.encoders import build_encoder

    enc = build_encoder(dict(pretrained=False, image_size=56, arch=dict(hidden_size=32, num_hidden_layers=1,
                                                                       num_attention_heads=2, mlp_ratio=2)))
    wm = DDPWM(tiny_ddpwm(), encoder=enc)
    sd = wm.state_dict()
    assert not any(k.startswith("encoder.") for k in sd) and "proprio_encoder.proj.weight" in sd
    fresh = DDPWM(tiny_ddpwm(), encoder=enc)
    assert not fresh.load_state_dict(sd, strict=True).missing_keys
    imgs = torch.randint(0, 256, (2, 3, 3, 64, 64), dtype=torch.uint8)
    z = wm.encode(imgs, torch.randn(2, 3, 3))
    assert z["visual"].shape == (2, 3, 16, 32) and z["proprio"].shape == (2, 3, 5)
    with pytest.raises(RuntimeError, match="attach_encoder"):
        DDPWM(tiny_ddpwm()).encode(imgs, torch.randn(2, 3, 3))
    # the model with its state-dict hooks pickles (a spawned evaluation worker receives it so), and still drops
    # the encoder's keys afterwards
    import pickle

    copy = pickle.loads(pickle.dumps(wm))
    assert copy.state_dict().keys() == sd.keys()


def test_paper_configs():
    push = paper_config("ddpwm", "pusht")
    assert (push.num_hist, push.num_patches, push.token_dim) == (3, 196, 404)
    assert (push.localizer.proj_dim, push.localizer.depth, push.primary.depth, push.primary.k_min) == (192, 6, 6, 32)
    wall = paper_config("dense", "wall")
    assert isinstance(wall, DenseConfig) and wall.num_hist == 1
    assert (wall.depth, wall.heads, wall.head_dim, wall.mlp_dim, wall.dropout) == (6, 16, 64, 2048, 0.1)
    assert paper_config("naive_sparse", "pusht").use_lrm is False
    assert dataclasses.asdict(DDPWMConfig(**push.to_dict())) == dataclasses.asdict(push)
    with pytest.raises(ValueError, match="task"):
        paper_config("ddpwm", "nope")


@pytest.mark.parametrize("kind", KINDS)
def test_bf16_autocast_rollout_and_training_step(kind):
    wm = build_world_model(kind, tiny(kind))
    if kind != "dense":
        spread_localizer(wm)
    c = wm.cfg
    z0 = latent(wm.eval(), 2, 1)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = wm.rollout(z0, torch.randn(2, 3, c.action_dim))
    assert torch.isfinite(out["visual"]).all() and out["visual"].shape == (2, 3, c.num_patches, c.visual_dim)
    wm.train()
    tokens = wm.embed(torch.randn(2, 3, c.num_patches, c.visual_dim), torch.randn(2, 3, c.proprio_dim),
                      torch.randn(2, 3, c.action_dim))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        pred = wm(tokens) if kind == "dense" else wm.step(tokens)["next"]
    pred.float().square().mean().backward()
    assert all(torch.isfinite(p.grad).all() for p in wm.parameters() if p.grad is not None)


def test_a_step_embedding_inverts_to_the_vector_it_embeds_whatever_its_scale():
    from ddpwm.models.embeddings import StepEmbedding

    torch.manual_seed(0)
    emb = StepEmbedding(4, 10)
    x, y = torch.randn(7, 4), torch.randn(7, 4)
    torch.testing.assert_close(emb.invert(emb(x)), x, atol=1e-5, rtol=0)
    gap = (emb.invert(emb(x)) - emb.invert(emb(y))).pow(2).mean()
    before = (emb(x) - emb(y)).pow(2).mean()
    with torch.no_grad():  # a map that shrank: the embeddings' distance shrinks with it, the inverted one does not
        emb.proj.weight.mul_(0.1)
    assert float((emb(x) - emb(y)).pow(2).mean()) == pytest.approx(float(before) * 0.01, rel=1e-4)
    assert float((emb.invert(emb(x)) - emb.invert(emb(y))).pow(2).mean()) == pytest.approx(float(gap), rel=1e-3)
    with pytest.raises(ValueError, match="expected last dim 10"):
        emb.invert(torch.zeros(3, 4))

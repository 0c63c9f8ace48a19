"""The self-supervised patch encoder (encoder=ssl): interface, checkpoints, refusal of other sizes, the objective."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from ddpwm.envs import env_id
from ddpwm.models.encoders import build_encoder
from ddpwm.models.encoders.ssl import (
    SSLEncoderConfig,
    SSLViT,
    changed_patches,
    load_encoder_checkpoint,
    save_encoder_checkpoint,
)
from ddpwm.training.encoder_module import EncoderPretrainModule, token_mse_matrix

TINY = dict(image_size=32, patch_size=8, embed_dim=32, depth=1, num_heads=2)
OPTIMIZER = {"_target_": "torch.optim.AdamW", "_partial_": True, "lr": 3e-3, "weight_decay": 0.0}


def _images(n: int, size: int = 48, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, 3, size, size), generator=g, dtype=torch.uint8)


def test_interface_shapes_and_input_types():
    enc = SSLViT(SSLEncoderConfig(**TINY)).freeze()
    assert (enc.embed_dim, enc.patch_size, enc.image_size, enc.num_patches) == (32, 8, 32, 16)
    imgs = _images(3)  # 48 px: resized to 32
    with torch.no_grad():
        z = enc(imgs)
        z_float = enc(imgs.float() / 255.0)
    assert z.shape == (3, 16, 32)
    torch.testing.assert_close(z, z_float)
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        enc(torch.zeros(2, 32, 32, 3))


def test_frozen_features_are_deterministic(tmp_path):
    path = save_encoder_checkpoint(SSLViT(SSLEncoderConfig(**TINY)), tmp_path / "enc.pt")
    a, _ = load_encoder_checkpoint(path)
    b, _ = load_encoder_checkpoint(path)
    a.train()  # a frozen encoder stays in eval mode
    assert not a.training and not any(p.requires_grad for p in a.parameters())
    imgs = _images(4)
    with torch.no_grad():
        z1, z2, z3 = a(imgs), a(imgs), b(imgs)
        z_single = a(imgs[2:3])
    assert torch.equal(z1, z2) and torch.equal(z1, z3)
    torch.testing.assert_close(z_single, z1[2:3])  # a frame's tokens do not depend on the rest of the batch


def test_checkpoint_round_trip_and_cache_key(tmp_path):
    model = SSLViT(SSLEncoderConfig(**TINY, seed=3))
    path = save_encoder_checkpoint(model, tmp_path / "sub" / "enc.pt", meta={"objective": {"tc": 1.0}})
    loaded, meta = load_encoder_checkpoint(path, image_size=32, patch_size=8)
    assert meta == {"objective": {"tc": 1.0}}
    assert loaded.cfg == model.cfg
    imgs = _images(2)
    with torch.no_grad():
        torch.testing.assert_close(loaded(imgs), model.eval()(imgs))
    # built through the registry as encoder kind "pretrained"
    built = build_encoder({"kind": "pretrained", "ckpt": str(path), "image_size": 32, "patch_size": 8})
    assert built.cache_key() == loaded.cache_key()
    bf16 = build_encoder({"kind": "pretrained", "ckpt": str(path), "dtype": "bfloat16"})
    assert bf16.cache_key() != loaded.cache_key()  # other dtype, other features
    with torch.no_grad():
        assert bf16(imgs).dtype == torch.float32
    assert [p.name for p in (tmp_path / "sub").iterdir()] == ["enc.pt"]  # the atomic write left no temp file
    # other weights -> other checkpoint content -> other cache key
    other = save_encoder_checkpoint(SSLViT(SSLEncoderConfig(**TINY, seed=4)), tmp_path / "other.pt")
    assert load_encoder_checkpoint(other)[0].cache_key() != loaded.cache_key()


@pytest.mark.parametrize("key,value", [("image_size", 64), ("patch_size", 4)])
def test_refuses_checkpoint_of_another_size(tmp_path, key, value):
    path = save_encoder_checkpoint(SSLViT(SSLEncoderConfig(**TINY)), tmp_path / "enc.pt")
    with pytest.raises(ValueError, match=rf"trained with {key}={TINY[key]}.*asks for {key}={value}"):
        load_encoder_checkpoint(path, **{key: value})
    with pytest.raises(ValueError, match=key):
        build_encoder({"kind": "pretrained", "ckpt": str(path), "image_size": 32, "patch_size": 8, key: value})


def test_refuses_foreign_or_missing_checkpoint(tmp_path):
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(ValueError, match="not a ddpwm self-supervised encoder checkpoint"):
        load_encoder_checkpoint(foreign)
    with pytest.raises(FileNotFoundError, match=r"encoder checkpoint \(encoder.ckpt=\) .*missing.pt does not exist: "
                                                r"train one with `python pretrain.py`"):
        load_encoder_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="needs a checkpoint"):
        build_encoder({"kind": "pretrained", "ckpt": None})


def test_stage_checkpoints_that_name_the_kind_pretrained_still_load(tmp_path):
    """The kind was called ``pretrained`` before ``ssl``: the world-model checkpoints trained on it store that name
    in ``hyper_parameters.encoder`` and must rebuild the same encoder (same cache key) from it."""
    from models_tiny import tiny_ddpwm

    from ddpwm.checkpoints import load_ddpwm_checkpoint, load_world_model
    from ddpwm.models import DDPWM

    path = save_encoder_checkpoint(SSLViT(SSLEncoderConfig(**TINY)), tmp_path / "encoder.pt")
    cfg = {"ckpt": str(path), "image_size": 32, "patch_size": 8, "dtype": "float32"}
    old, new = build_encoder({"kind": "pretrained", **cfg}), build_encoder({"kind": "ssl", **cfg})
    assert type(old) is type(new) is SSLViT and old.cache_key() == new.cache_key()
    torch.manual_seed(0)
    wm = DDPWM(tiny_ddpwm(visual_dim=old.embed_dim, num_patches=old.num_patches))
    hp = {"stage": "lrm", "model": {"kind": "ddpwm", **wm.cfg.to_dict()},
          "encoder": {"kind": "pretrained", **cfg, "cache_key": old.cache_key(), "name": old.name},
          "data": {"env_id": "ddpwm/Wall-v0", "frameskip": 1, "num_hist": 3, "image_size": 32, "action_dim": 4,
                   "env_action_dim": 4, "proprio_dim": 3}}
    ckpt = tmp_path / "lrm.ckpt"
    torch.save({"hyper_parameters": hp, "state_dict": {f"model.{k}": v for k, v in wm.state_dict().items()}}, ckpt)
    for loaded, meta in (load_world_model(ckpt), load_ddpwm_checkpoint(ckpt, need="lrm")):
        assert isinstance(loaded.encoder, SSLViT) and loaded.encoder.cache_key() == old.cache_key()
        assert meta["encoder"]["kind"] == "pretrained"
        with torch.no_grad():
            z = loaded.encode(_images(2 * 3).view(2, 3, 3, 48, 48), torch.zeros(2, 3, 3))
        assert z["visual"].shape == (2, 3, 16, 32)


def test_changed_patches_marks_only_the_moved_patch():
    prev = torch.zeros(1, 3, 32, 32, dtype=torch.uint8)
    nxt = prev.clone()
    nxt[0, :, 9:12, 17:20] = 255  # inside patch (row 1, col 2) of the 4 x 4 grid
    moved = changed_patches(prev, nxt, image_size=32, patch_size=8, threshold=0.02)
    assert moved.shape == (1, 16) and moved[0].nonzero().flatten().tolist() == [1 * 4 + 2]


def test_token_mse_matrix_matches_direct_computation():
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(5, 4, 3, generator=g), torch.randn(6, 4, 3, generator=g)
    direct = (a[:, None] - b[None]).pow(2).mean(dim=(2, 3))
    torch.testing.assert_close(token_mse_matrix(a, b), direct, rtol=1e-4, atol=1e-5)


def _wall_windows(episodes: int, length: int, size: int, seed: int = 0):
    """Frames of random-policy Wall episodes: (E, L, 3, S, S) uint8 and (E, L-1, 2) actions."""
    env = gym.make(env_id("wall"), render_mode="rgb_array", image_size=size)
    rng = np.random.default_rng(seed)
    frames, actions = [], []
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        policy = env.unwrapped.data_policy(rng)
        f, acts = [obs["visual"]], []
        for _ in range(length - 1):
            a = policy(obs)
            obs, *_ = env.step(a)
            f.append(obs["visual"])
            acts.append(a)
        frames.append(np.stack(f))
        actions.append(np.stack(acts))
    env.close()
    return torch.from_numpy(np.stack(frames)).permute(0, 1, 4, 2, 3), torch.from_numpy(np.stack(actions))


DEFAULT_OBJECTIVE = dict(tc_weight=1.0, idm_weight=1.0, sparse_weight=1.0)


@pytest.mark.parametrize("weights", [DEFAULT_OBJECTIVE, dict(tc_weight=0.0, idm_weight=1.0)])
def test_objective_loss_falls_on_a_tiny_dataset(tmp_path, weights):
    torch.manual_seed(0)
    frames, actions = _wall_windows(episodes=6, length=16, size=32)
    fs, T = 3, 4
    module = EncoderPretrainModule(
        encoder={"image_size": 32, "patch_size": 8}, vit=dict(embed_dim=32, depth=1, num_heads=2),
        settings={"frameskip": fs, "action_dim": 2}, optimizer=OPTIMIZER, warmup_steps=1, **weights,
    )
    # fixed batch of windows: T frames fs steps apart, the fs actions between two frames concatenated
    starts = torch.tensor([0, 3, 6])
    idx = starts[:, None] + torch.arange(T)[None] * fs  # (3, T)
    visual = frames[:, idx].flatten(0, 1)  # (6*3, T, 3, S, S)
    act = torch.stack([actions[:, s : s + (T - 1) * fs] for s in starts.tolist()], 1).flatten(0, 1)
    act = ((act - act.mean()) / act.std()).reshape(len(visual), T - 1, fs * 2)
    batch = {"visual": visual, "action": act}
    opt = module.configure_optimizers()["optimizer"]
    losses = []
    for _ in range(30):
        out = module.losses(batch)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        losses.append(out["loss"].item())
    assert np.mean(losses[-5:]) < 0.9 * np.mean(losses[:5]), losses
    path = module.export_encoder(tmp_path / "encoder.pt")
    enc, meta = load_encoder_checkpoint(path, image_size=32, patch_size=8)
    assert meta["objective"]["tc"] == weights.get("tc_weight", 0.0)
    with torch.no_grad():
        torch.testing.assert_close(enc(visual[:2, 0]), module.encoder.eval()(visual[:2, 0]))


def test_sparse_warm_up_weights_the_term_by_step():
    # sparse_start_step / sparse_ramp_steps: weight 0 before the start, a linear ramp, then sparse_weight
    kw = dict(encoder={"image_size": 32, "patch_size": 8}, vit=dict(embed_dim=32, depth=1, num_heads=2),
              settings={"frameskip": 1, "action_dim": 2}, optimizer=OPTIMIZER, tc_weight=1.0, sparse_weight=0.5)
    module = EncoderPretrainModule(**kw, sparse_start_step=10, sparse_ramp_steps=4)
    weights = [module.sparse_weight_at(s) for s in (0, 9, 10, 11, 13, 100)]
    assert weights == pytest.approx([0.0, 0.0, 0.125, 0.25, 0.5, 0.5])
    assert EncoderPretrainModule(**kw).sparse_weight_at(0) == 0.5  # default: from the first step
    assert EncoderPretrainModule(**kw, sparse_start_step=3).sparse_weight_at(3) == 0.5  # no ramp: at once
    torch.manual_seed(0)
    batch = {"visual": torch.rand(2, 3, 3, 32, 32)}
    before, after = module.losses(batch, step=0), module.losses(batch, step=100)
    assert float(before["sparse_w"]) == 0.0 and float(after["sparse_w"]) == 0.5
    torch.testing.assert_close(before["loss"], before["tc"])  # the term is computed, logged, not applied
    torch.testing.assert_close(after["loss"], after["tc"] + 0.5 * after["sparse"])
    with pytest.raises(ValueError, match="sparse_start_step"):
        EncoderPretrainModule(**kw, sparse_start_step=-1)


def test_sparse_max_offset_scores_changes_over_several_frames():
    # a blob steps from patch 0 to 1 to 2 (32 px, 8 px patches); tokens (D=1) follow it, plus a drift at patch 5
    # that is small over one frame and large over two: shares 1/9 per consecutive pair, 1/3 over two frames
    kw = dict(encoder={"image_size": 32, "patch_size": 8}, vit=dict(embed_dim=32, depth=1, num_heads=2),
              settings={"frameskip": 1, "action_dim": 2}, optimizer=OPTIMIZER, sparse_weight=1.0)
    visual = torch.zeros(1, 3, 3, 32, 32)
    z = torch.zeros(1, 3, 16, 1)
    for t in range(3):
        visual[0, t, :, :8, 8 * t : 8 * t + 8] = 1.0
        z[0, t, t] = 1.0
        z[0, t, 5] = 0.5 * t
    one = EncoderPretrainModule(**kw).sparse_loss(z, visual)
    two = EncoderPretrainModule(**kw, sparse_max_offset=2).sparse_loss(z, visual)
    assert float(one) == pytest.approx(1 / 9, rel=1e-4)
    assert float(two) == pytest.approx((1 / 9 + 1 / 9 + 1 / 3) / 3, rel=1e-4)
    with pytest.raises(ValueError, match="sparse_max_offset"):
        EncoderPretrainModule(**kw, sparse_max_offset=0)

"""The pretraining terms for what the agent does not control: JEPA with an EMA target, VICReg, reconstruction."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from ddpwm.models.encoders.ssl import load_encoder_checkpoint
from ddpwm.training.encoder_module import EncoderPretrainModule
from ddpwm.training.encoder_objectives import (
    LatentPredictor,
    PatchPixelDecoder,
    ema_copy,
    ema_update,
    jepa_loss,
    recon_loss,
    vc_loss,
)

OPTIMIZER = {"_target_": "torch.optim.AdamW", "_partial_": True, "lr": 3e-3, "weight_decay": 0.0}
JEPA = dict(tc_weight=0.0, idm_weight=0.0, jepa_weight=1.0, jepa_horizon=2, vc_weight=1.0, cov_weight=0.04,
            predictor={"depth": 1, "num_heads": 2})


def _module(**weights) -> EncoderPretrainModule:
    return EncoderPretrainModule(
        encoder={"image_size": 32, "patch_size": 8}, vit=dict(embed_dim=32, depth=1, num_heads=2),
        settings={"frameskip": 2, "action_dim": 2}, optimizer=OPTIMIZER, warmup_steps=1, **weights,
    )


def _pushed_block_windows(n: int = 12, T: int = 4, size: int = 32, seed: int = 0):
    """An agent (red square) that moves by its action and a block (grey square) that moves only when the agent
    pushes it from the left: the block's motion is what the action does not control directly."""
    g = np.random.default_rng(seed)
    visual = np.zeros((n, T, 3, size, size), np.float32)
    actions = np.zeros((n, T - 1, 4), np.float32)  # frameskip 2 x action_dim 2
    for b in range(n):
        agent = g.uniform(2, 12, 2)
        block = np.array([g.uniform(14, 22), agent[1]])
        for t in range(T):
            ax, ay = agent.astype(int)
            bx, by = block.astype(int)
            visual[b, t, 0, ay : ay + 4, ax : ax + 4] = 1.0
            visual[b, t, :, by : by + 6, bx : bx + 6] = 0.6
            if t < T - 1:
                a = g.normal(0, 1, 4).astype(np.float32)
                a[0::2] = np.abs(a[0::2])  # push right
                actions[b, t] = a
                agent = np.clip(agent + a.reshape(2, 2).sum(0), 0, size - 4)
                if agent[0] + 4 > block[0]:  # contact: the block is pushed along
                    block[0] = min(agent[0] + 4, size - 6)
    return {"visual": torch.from_numpy(visual), "action": torch.from_numpy(actions)}


def _train(module: EncoderPretrainModule, batch, steps: int) -> list[float]:
    opt = module.configure_optimizers()["optimizer"]
    losses = []
    for _ in range(steps):
        out = module.losses(batch)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        module.on_train_batch_end(None, batch, 0)  # the EMA step Lightning runs after each optimizer step
        losses.append(out["loss"].item())
    return losses


@pytest.mark.parametrize("weights", [JEPA, dict(JEPA, tc_weight=1.0, idm_weight=1.0, recon_weight=1.0),
                                     dict(tc_weight=0.0, recon_weight=1.0),
                                     dict(tc_weight=0.0, recon_weight=1.0, recon_blur_sigma=4.0, recon_blur_weight=3.0)])
def test_objective_loss_falls_and_the_encoder_round_trips(tmp_path, weights):
    torch.manual_seed(0)
    module = _module(**weights)
    batch = _pushed_block_windows(n=8)
    losses = _train(module, batch, 25)
    assert np.mean(losses[-5:]) < 0.9 * np.mean(losses[:5]), losses
    path = module.export_encoder(tmp_path / "encoder.pt")
    enc, meta = load_encoder_checkpoint(path, image_size=32, patch_size=8)
    assert meta["objective"]["jepa"] == weights.get("jepa_weight", 0.0)
    assert meta["objective"]["recon"] == weights.get("recon_weight", 0.0)
    x = batch["visual"][:3, 0]
    with torch.no_grad():
        torch.testing.assert_close(enc(x), module.encoder.eval()(x))
    with pytest.raises(ValueError, match="patch_size=8"):
        load_encoder_checkpoint(path, image_size=32, patch_size=4)


def test_jepa_with_vc_does_not_collapse_and_without_it_the_variance_is_lower():
    # after training, every channel's variance over frames (per patch position, averaged) stays above a floor
    batch = _pushed_block_windows(n=8)
    spread = {}
    for name, w in {"vc": JEPA, "none": dict(JEPA, vc_weight=0.0, cov_weight=0.0)}.items():
        torch.manual_seed(0)
        module = _module(**w)
        _train(module, batch, 30)
        with torch.no_grad():
            z = module.encode_windows(batch["visual"]).flatten(0, 1)  # (M, N, D)
        spread[name] = z.std(0)  # (N, D)
    assert spread["vc"].mean() > 0.5, spread["vc"].mean()
    assert (spread["vc"].mean(0) > 0.1).all(), spread["vc"].mean(0)  # no dead channel
    assert spread["vc"].mean() > spread["none"].mean()


def test_untrained_predictor_predicts_no_change_and_the_loss_counts_every_rollout_step():
    torch.manual_seed(0)
    pred = LatentPredictor(8, 4, depth=1, num_heads=2)
    z = torch.randn(3, 16, 8)
    torch.testing.assert_close(pred(z, torch.randn(3, 4)), z)  # zero-initialised residual output
    calls = []
    pred.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))
    B, T = 2, 5
    zz, tgt = torch.randn(B, T, 16, 8), torch.randn(B, T, 16, 8)
    act = torch.randn(B, T - 1, 4)
    jepa_loss(pred, zz, tgt, act, horizon=3)
    assert calls == [B * 4, B * 3, B * 2]  # starts that still have a frame 1, 2, 3 steps ahead
    # at init the rollout is the identity: the loss is the mean of the per-step MSE(z_start, target_{start+k})
    want = torch.stack([((zz[:, : T - k] - tgt[:, k:]) ** 2).mean() for k in (1, 2, 3)]).mean()
    torch.testing.assert_close(jepa_loss(pred, zz, tgt, act, horizon=3), want)
    with pytest.raises(ValueError, match="actions of shape"):
        jepa_loss(pred, zz, tgt, act[:, :2], horizon=1)


def test_ema_update_moves_the_target_by_one_minus_momentum():
    online = nn.Linear(3, 2)
    target = ema_copy(online)
    assert all(not p.requires_grad for p in target.parameters())
    before = target.weight.detach().clone()
    with torch.no_grad():
        online.weight.add_(1.0)
    ema_update(target, online, momentum=0.9)
    torch.testing.assert_close(target.weight, 0.9 * before + 0.1 * online.weight.detach())


def test_vc_loss_on_hand_made_tokens():
    # channel 0 has std 0.5 over the 4 frames at every position, channel 1 is constant (std ~ 0.01 after the
    # 1e-4 floor): the variance hinge is ((1 - 0.5) + (1 - 0.01)) / 2
    z = torch.zeros(4, 3, 2)
    z[:, :, 0] = torch.tensor([-1.0, 1.0, -1.0, 1.0])[:, None] * 0.5 * (3 / 4) ** 0.5
    var, cov = vc_loss(z, target_std=1.0)
    assert float(var) == pytest.approx((0.5 + 0.99) / 2, abs=1e-3)
    assert float(cov) == pytest.approx(0.0, abs=1e-8)  # one varying channel: no off-diagonal covariance
    zc = torch.randn(50, 2, 1).repeat(1, 1, 2)  # two identical channels: maximal covariance
    assert float(vc_loss(zc)[1]) > 0.3
    with pytest.raises(ValueError, match=">= 2 frames"):
        vc_loss(torch.zeros(1, 3, 2))


def test_reconstruction_targets_are_the_tokens_patches():
    img = torch.zeros(1, 3, 32, 32)
    img[0, :, 8:16, 16:24] = 1.0  # patch (row 1, col 2) = token 6 of a 4 x 4 grid
    dec = PatchPixelDecoder(4, 32, 8)
    px = dec.target(img)  # (1, 16, 192), in [-1, 1]
    assert px.shape == (1, 16, 192)
    assert torch.all(px[0, 6] == 1.0) and torch.all(px[0, [0, 5, 7, 10]] == -1.0)
    with torch.no_grad():
        dec.proj.weight.zero_()
        dec.proj.bias.fill_(-1.0)  # predicts an all-black frame: wrong on token 6 only
    err = recon_loss(dec, torch.zeros(1, 16, 4), img)
    assert err.item() == pytest.approx(4.0 / 16)  # (1 - (-1))^2 on one patch of 16


def test_blurred_reconstruction_targets_reach_the_patches_beside_an_object():
    img = torch.zeros(1, 3, 32, 32)
    img[0, :, 8:16, 16:24] = 1.0  # token 6
    moved = torch.zeros(1, 3, 32, 32)
    moved[0, :, 8:16, 8:16] = 1.0  # the same square one patch to the left: token 5
    sharp, blurred = PatchPixelDecoder(4, 32, 8), PatchPixelDecoder(4, 32, 8, blur_sigma=4.0, blur_weight=3.0)
    assert blurred.proj.out_features == 192 + 3
    t, t_moved = blurred.target(img), blurred.target(moved)
    torch.testing.assert_close(t[..., :192], sharp.target(img))  # the raw patch part is unchanged
    # token 7, right of the square, holds none of its pixels but some of its blur -- and less once it moved away
    assert torch.all(t[0, 7, :192] == -1.0) and torch.all(t[0, 7, 192:] > t_moved[0, 7, 192:])
    module = _module(tc_weight=0.0, recon_weight=1.0, recon_blur_sigma=4.0, recon_blur_weight=3.0)
    assert module.pixel_decoder.proj.out_features == 195


def test_settings_are_checked():
    with pytest.raises(ValueError, match="must be > 0"):
        _module(tc_weight=0.0, vc_weight=1.0)
    with pytest.raises(ValueError, match="jepa_horizon"):
        _module(**dict(JEPA, jepa_horizon=0))
    with pytest.raises(ValueError, match="ema_momentum"):
        _module(**dict(JEPA, ema_momentum=1.0))
    module = _module(**JEPA)
    batch = _pushed_block_windows(n=2)
    batch["action"] = batch["action"][..., :2]
    with pytest.raises(ValueError, match="width 4"):
        module.losses(batch)

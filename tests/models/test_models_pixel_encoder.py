"""Encoder kind ``pixels``: raw pixel patches as the observation model, built from the registry and the config
group, refusing settings it cannot honour, and usable by a training stage whose checkpoint rebuilds it."""

import pytest
import torch

from ddpwm import checkpoints as ck
from ddpwm.models.encoders import PixelPatchEncoder, build_encoder


def test_tokens_are_the_patches_pixels_in_token_order():
    enc = build_encoder({"kind": "pixels", "image_size": 8, "patch_size": 4})
    img = torch.zeros(1, 3, 8, 8)
    img[0, :, 4:, :4] = 1.0  # bottom-left patch: token 2 in row-major order
    img[0, 1, 0, 5] = 0.5  # one green pixel of the top-right patch (token 1), row 0, column 1 of that patch
    z = enc(img)  # (1, 4, 48) in [-1, 1]
    assert isinstance(enc, PixelPatchEncoder) and enc.frozen and not list(enc.parameters())
    assert z.shape == (1, 4, 48) and enc.num_patches == 4 and enc.embed_dim == 48
    assert z[0, 2].eq(1.0).all() and z[0, 0].eq(-1.0).all() and z[0, 3].eq(-1.0).all()
    # unfold's channel-major layout: channel 1, row 0, column 1 of the patch is feature 1 * 16 + 0 * 4 + 1
    assert z[0, 1, 17].item() == pytest.approx(0.0) and (z[0, 1] != -1.0).sum().item() == 1


def test_resizes_like_every_encoder_and_keys_the_cache_by_size():
    a = build_encoder({"kind": "pixels", "image_size": 16, "patch_size": 8})
    b = build_encoder({"kind": "pixels", "image_size": 32, "patch_size": 8})
    imgs = torch.randint(0, 255, (2, 3, 40, 40), dtype=torch.uint8)
    assert a(imgs).shape == (2, 4, 192) and b(imgs).shape == (2, 16, 192)
    assert a.name == "pixels-16px-p8" and a.cache_key() != b.cache_key()
    assert a.cache_key() == build_encoder({"kind": "pixels", "image_size": 16, "patch_size": 8}).cache_key()


@pytest.mark.parametrize("bad, match", [({"ckpt": "enc.pt"}, "encoder.ckpt='enc.pt'"),
                                        ({"dtype": "bfloat16"}, "encoder.dtype='bfloat16'"),
                                        ({"image_size": 20}, "image_size=20")])
def test_settings_it_cannot_honour_are_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        build_encoder({"kind": "pixels", "image_size": 16, "patch_size": 8, **bad})


def test_config_group_builds_it(compose_train):
    cfg = compose_train(["experiment=rope_cpu", "encoder=pixels", "encoder.ckpt=null", "encoder.image_size=112"])
    enc = build_encoder(cfg.encoder)
    assert enc.num_patches == 196 and enc.embed_dim == 192


def test_a_stage_trained_on_pixels_rebuilds_them_from_its_checkpoint(cfg_train, train_script, tmp_path):
    cfg, _ = cfg_train("stage=dense", "encoder=pixels", "encoder.image_size=56")
    metrics = train_script.train(cfg)
    assert metrics["val/loss"] == metrics["val/loss"]  # finite
    wm, meta = ck.load_world_model(tmp_path / "smoke" / "dense" / "checkpoints" / "last.ckpt")
    assert meta["encoder"]["cache_key"].startswith("pixels-56px-p8")
    imgs = torch.randint(0, 255, (2, 2, 3, 56, 56), dtype=torch.uint8)
    z = wm.encode(imgs, torch.zeros(2, 2, 2))
    assert z["visual"].shape == (2, 2, 49, 192)
    assert torch.equal(z["visual"][:, 0], PixelPatchEncoder(56, 8)(imgs[:, 0]))


def test_the_blurred_copy_adds_each_patchs_blurred_mean_colour_weighted_per_pixel():
    from ddpwm.models.encoders.pixels import gaussian_blur

    plain = build_encoder({"kind": "pixels", "image_size": 16, "patch_size": 8})
    enc = build_encoder({"kind": "pixels", "image_size": 16, "patch_size": 8, "blur_sigma": 2, "blur_weight": 3})
    img = torch.zeros(1, 3, 16, 16)
    img[0, 0, 2:5, 2:5] = 1.0  # a red square in patch 0
    z = enc(img)  # (1, 4, 195)
    assert enc.embed_dim == 195 and z.shape == (1, 4, 195) and enc.name == "pixels-16px-p8-blur2w3"
    assert torch.equal(z[..., :192], plain(img)) and enc.cache_key() != plain.cache_key()
    x = img * 2 - 1  # the encoder's input normalisation (DINO-WM's, [-1, 1])
    blurred = gaussian_blur(x, 2.0)
    expected = blurred[0, :, :8, 8:].mean((1, 2)) * 3 * 8  # patch 1 (top right): the blur leaks into it
    assert torch.allclose(z[0, 1, 192:], expected, atol=1e-5) and z[0, 1, 192].item() > -24.0
    assert torch.equal(plain(img)[0, 1], torch.full((192,), -1.0))  # ... where the raw pixels saw nothing
    flat = enc(torch.full((1, 3, 16, 16), 0.5))  # a constant frame stays constant: the kernel sums to 1
    assert torch.allclose(flat[..., 192:], torch.zeros(1, 4, 3), atol=1e-5)
    with pytest.raises(ValueError, match="blur_sigma=-1"):
        build_encoder({"kind": "pixels", "image_size": 16, "patch_size": 8, "blur_sigma": -1})

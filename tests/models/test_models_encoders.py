"""DINOv2 encoder: local HF folder, official state dict (key mapping), random init, fail-fast, bf16, registry,
and the refusal of bad or hostile encoder files (encoder.ckpt=, encoder.weights=)."""

import pytest
import torch
from transformers import Dinov2Config, Dinov2Model

from ddpwm.models.encoders import ENCODERS, ObservationEncoder, build_encoder
from ddpwm.models.encoders.dinov2 import VITS14_ARCH, hf_to_official_state_dict, official_to_hf_state_dict

TINY_ARCH = dict(hidden_size=64, num_hidden_layers=2, num_attention_heads=1, mlp_ratio=2, patch_size=14,
                 image_size=56, layerscale_value=1.0, layer_norm_eps=1e-6)


def tiny_hf(seed=0):
    torch.manual_seed(seed)
    model = Dinov2Model(Dinov2Config(**TINY_ARCH)).eval()
    with torch.no_grad():  # non-trivial layer scales and tokens, so a wrong mapping would show
        for name, p in model.named_parameters():
            if "lambda1" in name or "token" in name:
                p.uniform_(0.5, 1.5)
    return model


def reference_tokens(model, images, size):
    x = torch.nn.functional.interpolate(images.float() / 255, size=(size, size), mode="bilinear", antialias=True)
    with torch.no_grad():
        return model(pixel_values=(x - 0.5) / 0.5).last_hidden_state[:, 1:]


@pytest.fixture(scope="module")
def images():
    return torch.randint(0, 256, (2, 3, 70, 70), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))


def test_local_hf_folder(tmp_path, images):
    model = tiny_hf()
    model.save_pretrained(tmp_path / "dinov2-tiny")
    enc = build_encoder({"weights": str(tmp_path / "dinov2-tiny"), "image_size": 56})
    assert (enc.embed_dim, enc.patch_size, enc.num_patches) == (64, 14, 16)
    assert not enc.training and not any(p.requires_grad for p in enc.parameters())
    enc.train()
    assert not enc.training  # frozen: stays in eval mode
    z = enc(images)
    assert z.shape == (2, 16, 64) and z.dtype == torch.float32
    torch.testing.assert_close(z, reference_tokens(model, images, 56))
    torch.testing.assert_close(enc(images.float() / 255), z)  # float in [0, 1] is the same image


def test_official_state_dict_key_mapping(tmp_path, images):
    model = tiny_hf(1)
    official = hf_to_official_state_dict(model)
    expected = {"cls_token", "mask_token", "pos_embed", "patch_embed.proj.weight", "patch_embed.proj.bias",
                "norm.weight", "norm.bias"}
    for i in range(2):
        expected |= {f"blocks.{i}.{n}" for n in ("norm1.weight", "norm1.bias", "attn.qkv.weight", "attn.qkv.bias",
                                                 "attn.proj.weight", "attn.proj.bias", "ls1.gamma", "norm2.weight",
                                                 "norm2.bias", "mlp.fc1.weight", "mlp.fc1.bias", "mlp.fc2.weight",
                                                 "mlp.fc2.bias", "ls2.gamma")}
    assert set(official) == expected  # the names of the official dinov2 vision_transformer
    assert official["blocks.0.attn.qkv.weight"].shape == (3 * 64, 64)
    back = official_to_hf_state_dict(official, model)
    assert set(back) == set(model.state_dict())
    assert all(torch.equal(back[k], v) for k, v in model.state_dict().items())
    path = tmp_path / "dinov2_tiny_pretrain.pth"
    torch.save(official, path)
    enc = build_encoder({"weights": str(path), "image_size": 56})
    assert enc.name == "dinov2-official-dinov2_tiny_pretrain"
    torch.testing.assert_close(enc(images), reference_tokens(model, images, 56))
    chunked = {k.replace("blocks.1.", "blocks.0.1.").replace("blocks.0.norm", "blocks.0.0.norm")
               if k.startswith("blocks.") else k: v for k, v in official.items()}
    assert set(official_to_hf_state_dict(chunked, model)) == set(model.state_dict())  # block_chunks layout
    with pytest.raises(KeyError, match="register_tokens"):
        official_to_hf_state_dict({**official, "register_tokens": torch.zeros(1, 4, 64)}, model)


def test_random_init_is_seeded_and_named(images):
    cfg = {"pretrained": False, "image_size": 56, "arch": TINY_ARCH}
    a, b = build_encoder({**cfg, "seed": 3}), build_encoder({**cfg, "seed": 3})
    c = build_encoder({**cfg, "seed": 4})
    assert a.name == "dinov2-random-init" and a.cache_key().startswith("dinov2-random-init")
    assert a.cache_key() == b.cache_key() != c.cache_key()
    torch.testing.assert_close(a(images), b(images))
    assert build_encoder({**cfg, "seed": 3, "image_size": 42}).cache_key() != a.cache_key()
    # the default random architecture is DINOv2 ViT-S/14
    assert (VITS14_ARCH["hidden_size"], VITS14_ARCH["num_hidden_layers"], VITS14_ARCH["num_attention_heads"],
            VITS14_ARCH["patch_size"]) == (384, 12, 6, 14)


def test_bf16_autocast_path(images):
    cfg = {"pretrained": False, "image_size": 56, "arch": TINY_ARCH}
    f32, bf16 = build_encoder(cfg), build_encoder({**cfg, "dtype": "bfloat16"})
    z32, z16 = f32(images), bf16(images)
    assert z16.dtype == torch.float32 and z16.shape == z32.shape
    cos = torch.nn.functional.cosine_similarity(z16.flatten(1), z32.flatten(1))
    assert (cos > 0.98).all()
    assert bf16.cache_key() != f32.cache_key()


def test_fail_fast_messages(tmp_path):
    with pytest.raises(FileNotFoundError, match="file not found.*pretrained=false"):
        build_encoder({"weights": str(tmp_path / "dinov2_vits14_pretrain.pth")})
    with pytest.raises(FileNotFoundError, match="no such file or folder"):
        build_encoder({"weights": str(tmp_path / "missing" / "folder")})
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="not a loadable HF folder"):
        build_encoder({"weights": str(empty)})
    with pytest.raises(FileNotFoundError, match="offline.*dinov2_vits14_pretrain.pth"):
        build_encoder({"weights": "facebook/dinov2-small"})
    with pytest.raises(ValueError, match="multiple of the patch size"):
        build_encoder({"pretrained": False, "image_size": 50, "arch": TINY_ARCH})
    with pytest.raises(ValueError, match="unknown"):
        build_encoder({"kind": "nope"})
    with pytest.raises(ValueError, match="fields are"):
        build_encoder({"pretrained": False, "nonsense": 1})


def test_registry_accepts_other_kinds():
    class Const(ObservationEncoder):
        name = "const"

        def features(self, x):
            return x.new_ones(x.shape[0], self.num_patches, self.embed_dim)

    ENCODERS["const-test"] = lambda d: Const(d["image_size"], 14, 8, "dino_wm", "float32").freeze()
    try:
        enc = build_encoder({"kind": "const-test", "image_size": 28})
        assert enc(torch.zeros(1, 3, 30, 30, dtype=torch.uint8)).shape == (1, 4, 8)
    finally:
        del ENCODERS["const-test"]


# ---- untrusted encoder files: encoder.ckpt= (our self-supervised encoder) and encoder.weights=*.pth (DINOv2)
class _RunsCodeWhenUnpickled:
    """A pickle payload that would write ``marker`` if the file were loaded with weights_only=False."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return exec, (f"open({self.marker!r}, 'w').write('code ran')",)


def _valid_encoder_file(setting, path):
    """A genuine file of that setting at ``path``: a tiny SSL checkpoint, or tiny official DINOv2 weights."""
    with torch.random.fork_rng(devices=[]):  # leave the global RNG as the other tests expect it
        if setting == "encoder.ckpt":
            from ddpwm.models.encoders.ssl import SSLEncoderConfig, SSLViT, save_encoder_checkpoint

            save_encoder_checkpoint(SSLViT(SSLEncoderConfig(image_size=32, patch_size=8, embed_dim=32, depth=1,
                                                            num_heads=2)), path)
        else:
            torch.save(hf_to_official_state_dict(tiny_hf()), path)


def _build(setting, path):
    with torch.random.fork_rng(devices=[]):
        if setting == "encoder.ckpt":
            return build_encoder({"kind": "pretrained", "ckpt": str(path)})
        return build_encoder({"weights": str(path), "image_size": 56})


def _assert_no_unsafe_advice(msg):
    # ddpwm may say that it never uses weights_only=False; it must not advise it (torch's message does)
    rest = msg.replace("never loads it with weights_only=False", "")
    assert "weights_only=False" not in rest and "weights_only` set to `False`" not in rest, msg
    assert "Re-running" not in msg and "trust the source" not in msg, msg


@pytest.mark.parametrize("setting", ["encoder.ckpt", "encoder.weights"])
@pytest.mark.parametrize("bad", ["hostile", "truncated", "missing"])
def test_bad_encoder_file_is_refused_naming_file_and_setting(tmp_path, setting, bad):
    from ddpwm.utils.io import UnsafeOrBadFile

    path = tmp_path / ("encoder.pt" if setting == "encoder.ckpt" else "dinov2_vits14_pretrain.pth")
    marker = tmp_path / "code_ran.txt"
    if bad == "hostile":  # the format fields of a real file, plus an object whose unpickling runs code
        torch.save({"format": "ddpwm-ssl-encoder", "version": 1, "cls_token": torch.zeros(1),
                    "meta": _RunsCodeWhenUnpickled(marker)}, path)
    elif bad == "truncated":
        _valid_encoder_file(setting, path)
        _build(setting, path)  # the whole file loads
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    expected = FileNotFoundError if bad == "missing" else UnsafeOrBadFile
    with pytest.raises(expected) as err:
        _build(setting, path)
    msg = str(err.value)
    assert str(path) in msg and f"{setting}=" in msg, msg
    _assert_no_unsafe_advice(msg)
    if bad == "hostile":
        assert "refused" in msg and "exec" in msg, msg
        assert not marker.exists()  # its code did not run
        torch.load(path, weights_only=False)  # the premise: an unsafe load would have run it
        assert marker.read_text() == "code ran"
    if bad == "truncated":
        assert "not a readable torch file" in msg, msg


def test_dinov2_weights_of_another_kind_are_named(tmp_path):
    path = tmp_path / "not_dinov2.pth"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, path)
    with pytest.raises(ValueError, match=r"DINOv2 weights \(encoder.weights=\) .*not_dinov2.pth is a torch file but "
                                         r"not an official DINOv2 ViT state dict"):
        build_encoder({"weights": str(path), "image_size": 56})

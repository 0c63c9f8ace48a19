"""Fixtures of the bench/analysis tests: a tiny Wall dataset (56 px), a tiny random DINOv2 (4 x 4 patches of 32)
and self-describing stage checkpoints of tiny random-init models, written in the documented layout."""

from __future__ import annotations

import pytest
import torch

from ddpwm.data.collect import collect
from ddpwm.models import Decoder, DecoderConfig, build_world_model
from ddpwm.models.encoders import ObservationEncoder, build_encoder, register_encoder

# a seeded patch-embedding conv as the frozen encoder: the analyses only need the ObservationEncoder interface,
# and importing transformers' DINOv2 costs tens of seconds on a busy 2-core machine
ENCODER = {"kind": "test_patch_conv", "image_size": 56, "patch_size": 14, "embed_dim": 32, "seed": 0}


class PatchConvEncoder(ObservationEncoder):
    def __init__(self, image_size: int, patch_size: int, embed_dim: int, seed: int):
        super().__init__(image_size, patch_size, embed_dim, "dino_wm", "float32")
        self.name = "test-patch-conv"
        torch.manual_seed(seed)
        self.conv = torch.nn.Conv2d(3, embed_dim, patch_size, stride=patch_size)
        self.freeze()

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x).flatten(2).transpose(1, 2)  # (B, N, D)


@register_encoder("test_patch_conv")
def _build_patch_conv(d: dict) -> PatchConvEncoder:
    return PatchConvEncoder(d["image_size"], d["patch_size"], d["embed_dim"], d["seed"])
SIZES = dict(num_patches=16, visual_dim=32, proprio_dim=2, action_dim=2, proprio_emb_dim=5, action_emb_dim=5,
             num_hist=2)
DDPWM_PARTS = dict(
    fusion=dict(heads=2, dropout=0.0),
    localizer=dict(proj_dim=16, depth=1, heads=2, head_dim=8, dropout=0.0),
    primary=dict(depth=1, heads=2, head_dim=8, mlp_dim=32, dropout=0.0, k_min=4),
    lrm=dict(heads=2),
)
DENSE_PARTS = dict(depth=1, heads=2, head_dim=8, mlp_dim=32, dropout=0.0)


def save_stage(path, stage: str, model: torch.nn.Module, model_cfg: dict, encoder_meta: dict, env_id: str,
               labels: dict | None = None) -> str:
    hp = {
        "stage": stage,
        "model": model_cfg,
        "encoder": encoder_meta,
        "data": {"env_id": env_id, "frameskip": 1, "num_hist": SIZES["num_hist"], "image_size": 56,
                 "action_dim": 2, "env_action_dim": 2, "proprio_dim": 2},
        "stats": {"action_mean": [0.0, 0.0], "action_std": [1.0, 1.0], "proprio_mean": [32.0, 32.0],
                  "proprio_std": [15.0, 15.0]},
        "labels": labels or {"mode": "pixel", "threshold": None},
    }
    torch.save({"hyper_parameters": hp, "state_dict": {f"model.{k}": v for k, v in model.state_dict().items()}}, path)
    return str(path)


def flag_about_half(wm, enc, data, env_id) -> None:
    """Shift the random localizer's output bias so that it flags about half of the patches of real frames
    (a fresh one flags nearly all: its logits are all close to 0)."""
    from ddpwm.data.windows import validation_windows

    meta = {"data": {"env_id": env_id, "frameskip": 1}, "stats": {"action_mean": [0.0, 0.0], "action_std": [1.0, 1.0],
            "proprio_mean": [0.0, 0.0], "proprio_std": [1.0, 1.0]}}
    win = next(validation_windows(data, meta, 3, 16, seed=1, val_fraction=0.5))
    with torch.no_grad():
        wm.attach_encoder(enc)
        z = wm.encode(win["visual"][:, :2], win["proprio"][:, :2])
        logits = wm.localize(wm.fuse(wm.tokens(z, win["action"])))  # (B, N, 4)
        wm.localizer.head[-1].bias -= torch.quantile(logits.reshape(-1, 4), 0.85, dim=0)
        wm.encoder = None


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory):
    """{"data": dataset dir, "ckpt": {stage: path}} for the tiny Wall setup."""
    root = tmp_path_factory.mktemp("bench_world")
    data = root / "data"
    collect("wall", episodes=6, output_dir=data, episode_length=14, env_kwargs={"image_size": 56}, shard_size=6,
            workers=0, seed=0, frameskip=1, progress=False)
    from ddpwm.data import TrajectoryDataset

    env_id = TrajectoryDataset(data).meta["env_id"]
    enc = build_encoder(ENCODER)
    enc_meta = dict(ENCODER, cache_key=enc.cache_key(), name=enc.name)
    torch.manual_seed(0)
    ckpt = {}
    ddpwm = build_world_model("ddpwm", dict(SIZES, use_lrm=True, **DDPWM_PARTS))
    cfg = {"kind": "ddpwm", **ddpwm.cfg.to_dict()}
    flag_about_half(ddpwm, enc, data, env_id)
    for stage in ("localizer", "primary", "lrm"):
        ckpt[stage] = save_stage(root / f"{stage}.ckpt", stage, ddpwm, cfg, enc_meta, env_id)
    torch.manual_seed(1)
    other = build_world_model("ddpwm", dict(SIZES, use_lrm=True, **DDPWM_PARTS))
    # trained on per-patch labels of another threshold: the ground truth must still be the high-precision one's
    ckpt["localizer_patch"] = save_stage(root / "localizer_patch.ckpt", "localizer", other, cfg, enc_meta, env_id,
                                         labels={"mode": "pixel", "threshold": 0.3, "granularity": "patch"})
    dense = build_world_model("dense", dict(SIZES, **DENSE_PARTS))
    ckpt["dense"] = save_stage(root / "dense.ckpt", "dense", dense, {"kind": "dense", **dense.cfg.to_dict()},
                               enc_meta, env_id)
    dec_cfg = DecoderConfig(in_dim=32, channel=16, res_blocks=1, res_channel=8, stages=2)
    ckpt["decoder"] = save_stage(root / "decoder.ckpt", "decoder", Decoder(dec_cfg), dec_cfg.to_dict(), enc_meta, env_id)
    return {"data": str(data), "ckpt": ckpt}

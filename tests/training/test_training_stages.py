"""The dense baseline and pixel-decoder stages run (debug=smoke) and their checkpoints load."""

import torch

from ddpwm import checkpoints as ck


def test_dense_stage_trains_and_plans(cfg_train, train_script, tmp_path):
    cfg, _ = cfg_train("stage=dense")
    metrics = train_script.train(cfg)
    for key in ("val/loss", "val/fg_mse", "val/bg_mse"):
        assert key in metrics and metrics[key] == metrics[key], key
    last = tmp_path / "smoke" / "dense" / "checkpoints" / "last.ckpt"
    wm, meta = ck.load_world_model(last)
    assert wm.kind == meta["kind"] == "dense" and meta["model"]["depth"] == 1  # the smoke dense model
    z = wm.encode(torch.randint(0, 255, (2, 2, 3, 56, 56), dtype=torch.uint8), torch.zeros(2, 2, 2))
    out = wm.rollout(z, torch.zeros(2, 2, 10), hist_actions=torch.zeros(2, 1, 10))
    assert out["visual"].shape == (2, 2, 16, 32)


def test_decoder_stage_trains_and_loads(cfg_train, train_script, tmp_path):
    cfg, _ = cfg_train("stage=decoder", "module.latent_weight=0.5")
    metrics = train_script.train(cfg)
    assert {"val/loss", "val/recon_mse", "val/latent_mse"} <= set(metrics)
    last = tmp_path / "smoke" / "decoder" / "checkpoints" / "last.ckpt"
    decoder, meta = ck.load_decoder(last)
    assert meta["stage"] == "decoder" and meta["model"]["in_dim"] == 32
    img = decoder(torch.randn(3, 16, 32))
    assert img.shape == (3, 3, 16, 16)  # 4 x 4 tokens, one x4 stage
    try:
        ck.load_world_model(last)
    except ck.CheckpointError as e:
        assert "cannot plan" in str(e)
    else:
        raise AssertionError("a decoder checkpoint is not a world model")

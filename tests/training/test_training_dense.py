"""The dense stage's options: the z-scored proprio term (``module.proprio_weight``) and fine-tuning a trained
dense checkpoint (``warm_start``)."""

import pytest
import torch
from hydra.errors import InstantiationException

from ddpwm.checkpoints import CheckpointError
from ddpwm.models.embeddings import tile_tokens


@pytest.fixture(scope="module")
def dense_ckpt(tmp_path_factory, smoke_data_root, compose_train, smoke_overrides, train_script):
    root = tmp_path_factory.mktemp("dense")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DDPWM_CACHE_DIR", str(root / "cache"))
        train_script.train(compose_train(smoke_overrides(root, smoke_data_root, "stage=dense")))
    return root, root / "smoke" / "dense" / "checkpoints" / "last.ckpt"


def test_the_proprio_weight_adds_the_z_scored_proprio_error(dense_ckpt, stage_module_and_batch, smoke_data_root):
    root, _ = dense_ckpt
    m, batch = stage_module_and_batch(root, smoke_data_root, "dense",
                                      "module.proprio_weight=3.0")
    assert m.hparams["proprio_weight"] == 3.0
    loss = m.shared_step(batch, "train")
    with torch.no_grad():  # written out: teacher forcing, token MSE, and the planner's proprio readout
        visual, proprio, action = m.inputs(batch)
        H = m.settings["num_hist"]
        pred = m.model(m.model.embed(visual[:, :H], proprio[:, :H], action[:, :H]))  # (B, H, N, D)
        target = tile_tokens(visual[:, 1 : H + 1], m.model.proprio_encoder(proprio[:, 1 : H + 1]))
        d = target.shape[-1]
        tokens = torch.nn.functional.mse_loss(pred[..., :d], target)
        dv, dp = m.model.visual_dim, m.model.cfg.proprio_emb_dim
        zpred = m.model.proprio_encoder.invert(pred[..., dv : dv + dp].mean(-2))  # (B, H, P)
        term = torch.nn.functional.mse_loss(zpred, proprio[:, 1 : H + 1].float())
    torch.testing.assert_close(m.logged["frame_mse"], tokens)
    torch.testing.assert_close(m.logged["proprio_mse"], term, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(loss, tokens + 3.0 * m.logged["proprio_mse"])
    with pytest.raises((ValueError, InstantiationException), match="proprio_weight must be >= 0"):
        stage_module_and_batch(root, smoke_data_root, "dense", "module.proprio_weight=-1")


def test_warm_start_loads_the_trained_weights_and_refuses_another_architecture(dense_ckpt, stage_module_and_batch,
                                                                               smoke_data_root):
    root, ckpt = dense_ckpt
    fresh, _ = stage_module_and_batch(root, smoke_data_root, "dense")
    warm, _ = stage_module_and_batch(root, smoke_data_root, "dense", f"warm_start={ckpt}")
    trained = {k[len("model."):]: v for k, v in torch.load(ckpt, weights_only=True)["state_dict"].items()
               if k.startswith("model.")}
    state = warm.model.state_dict()
    assert trained.keys() == state.keys()
    assert all(torch.equal(state[k], trained[k]) for k in trained)
    assert not all(torch.equal(fresh.model.state_dict()[k], trained[k]) for k in trained)
    assert warm.hparams["warm_start"] == str(ckpt)
    with pytest.raises((CheckpointError, InstantiationException), match="depth"):
        stage_module_and_batch(root, smoke_data_root, "dense", f"warm_start={ckpt}",
                               "model.dense.depth=2")

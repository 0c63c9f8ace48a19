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


def test_rollout_steps_continue_on_the_models_own_predictions(dense_ckpt, stage_module_and_batch, smoke_data_root):
    root, ckpt = dense_ckpt
    m, batch = stage_module_and_batch(root, smoke_data_root, "dense", "rollout.steps=2", f"warm_start={ckpt}")
    assert m.rollout_steps == 2 and m.hparams["rollout_steps"] == 2
    loss = m.shared_step(batch, "train")
    with torch.no_grad():  # written out: step 2 feeds the predicted frame back as WorldModel.rollout does
        visual, proprio, action = m.inputs(batch)
        H = m.settings["num_hist"]
        assert visual.shape[1] == H + 2  # windows of num_hist + rollout steps frames
        win = m.model.embed(visual[:, :H], proprio[:, :H], action[:, :H])  # (B, H, N, D)
        first = m.model(win)[:, -1]
        nxt = m.model.split(first[..., : m.model.visual_dim + m.model.cfg.proprio_emb_dim])
        fed = tile_tokens(nxt["visual"][:, None], nxt["proprio"][:, None], m.model.action_encoder(action[:, H : H + 1]))
        second = m.model(torch.cat([win, fed], 1)[:, -H:])[:, -1]
        target = tile_tokens(visual[:, H + 1 : H + 2], m.model.proprio_encoder(proprio[:, H + 1 : H + 2]))[:, 0]
        step2 = torch.nn.functional.mse_loss(second[..., : target.shape[-1]], target)
        # the same rollout from the model's own interface (its planning path)
        zs = {"visual": visual[:, :H], "proprio": m.model.proprio_encoder(proprio[:, :H])}
        hist = action[:, : H - 1] if H > 1 else None
        planned = m.model.rollout(zs, action[:, H - 1 : H + 1], hist)
    torch.testing.assert_close(m.logged["loss_step2"], step2, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(planned["visual"][:, 1], second[..., : m.model.visual_dim], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(loss, (m.logged["loss_step1"] + step2) / 2, atol=1e-5, rtol=1e-4)
    with pytest.raises((ValueError, InstantiationException), match="rollout_steps must be an integer >= 1"):
        stage_module_and_batch(root, smoke_data_root, "dense", "module.rollout_steps=0")


def test_relay_positions_aligns_the_current_frame():
    from ddpwm.models.dense import relay_positions

    pos = torch.arange(2 * 3 * 1, dtype=torch.float32).view(6, 1)  # 2 frames of 3 patches: rows 0-2, 3-5
    assert relay_positions(pos, 2, 3).flatten().tolist() == [0, 1, 2, 0, 1, 2, 3, 4, 5]
    assert relay_positions(pos, 2, 1).flatten().tolist() == [3, 4, 5]  # the current frame's
    assert torch.equal(relay_positions(pos, 2, 2), pos)
    with pytest.raises(ValueError, match="not 4 frames"):
        relay_positions(pos, 4, 2)


def test_warm_start_crosses_history_lengths(dense_ckpt, stage_module_and_batch, smoke_data_root):
    """A dense model trained with two frames of history starts one with three (or one): every weight is
    loaded, the position embedding re-laid with the current frame's kept; the rest of the architecture must still
    agree."""
    from ddpwm.models.dense import relay_positions

    root, ckpt = dense_ckpt
    trained = {k[len("model."):]: v for k, v in torch.load(ckpt, weights_only=True)["state_dict"].items()
               if k.startswith("model.")}
    for hist in (3, 1):
        warm, batch = stage_module_and_batch(root, smoke_data_root, "dense", f"warm_start={ckpt}",
                                             f"data.num_hist={hist}")
        state = warm.model.state_dict()
        assert warm.settings["num_hist"] == hist and state["pos"].shape[0] == hist * warm.model.cfg.num_patches
        assert torch.equal(state["pos"], relay_positions(trained["pos"], 2, hist))
        assert all(torch.equal(state[k], v) for k, v in trained.items() if k != "pos")
        assert torch.isfinite(warm.shared_step(batch, "train"))
    with pytest.raises((CheckpointError, InstantiationException), match="depth"):
        stage_module_and_batch(root, smoke_data_root, "dense", f"warm_start={ckpt}", "data.num_hist=3",
                               "model.dense.depth=2")

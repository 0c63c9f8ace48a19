"""Multi-step (rollout) training of the primary and lrm stages (``rollout.steps``): one step is exactly the
one-step loss of teacher forcing; n steps predict n frames, each from the model's own previous predictions, and
the loss of the mean falls on a tiny dataset."""

import csv
import re

import pytest
import torch

from ddpwm import checkpoints as ck
from ddpwm.models.embeddings import tile_tokens
from ddpwm.models.primary import gather_tokens
from ddpwm.training.metrics import masked_mse


@pytest.fixture(scope="module")
def exp(tmp_path_factory, smoke_data_root, compose_train, smoke_overrides, train_script):
    """A smoke localizer and a one-step primary stage (3 epochs of 4 batches each)."""
    root = tmp_path_factory.mktemp("rollout")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DDPWM_CACHE_DIR", str(root / "cache"))
        for stage in ("localizer", "primary"):
            train_script.train(compose_train(smoke_overrides(root, smoke_data_root, f"stage={stage}")))
    return root


def one_step_losses(m, batch):
    """The primary (foreground) and lrm (background) losses of one step with teacher forcing, written out."""
    with torch.no_grad():
        visual, proprio, action = m.inputs(batch)
        H = m.settings["num_hist"]
        tokens = m.model.embed(visual[:, :H], proprio[:, :H], action[:, :H])
        target = tile_tokens(visual[:, 1 : H + 1], m.model.proprio_encoder(proprio[:, 1 : H + 1]))
        hs = m.history_lengths()
        fused = torch.cat([m.model.fuse(tokens[:, :h]) for h in hs])
        current = torch.cat([tokens[:, h - 1] for h in hs])
        tgt = torch.cat([target[:, h - 1] for h in hs])
        mask = m.model.mask(m.model.localize(fused))
        idx, is_fg = m.model.select(mask)
    fg = m.model.primary(fused, idx, is_fg)
    d = tgt.shape[-1]
    primary = masked_mse(fg[..., :d], gather_tokens(tgt, idx), is_fg)
    nxt = m.model.correct_background(fused, fg, idx, is_fg, current)
    return primary, masked_mse(nxt[..., :d], tgt, ~mask)


@pytest.mark.parametrize("stage", ["primary", "lrm"])
def test_one_rollout_step_is_exactly_the_one_step_loss(stage_module_and_batch, stage, exp, smoke_data_root):
    m, batch = stage_module_and_batch(exp, smoke_data_root, stage)
    assert m.rollout_steps == 1 and batch["action"].shape[1] == m.settings["num_hist"]  # windows of h + 1 frames
    torch.manual_seed(0)  # the static padding is drawn from the global RNG
    loss = m.shared_step(batch, "train")
    torch.manual_seed(0)
    expected = one_step_losses(m, batch)[0 if stage == "primary" else 1]
    assert torch.equal(loss, expected), (loss, expected)
    assert not any(k.startswith("loss_step") for k in m.logged) and "rollout_steps" not in m.hparams


@pytest.mark.parametrize("stage", ["primary", "lrm"])
def test_two_rollout_steps_predict_two_frames_from_their_own_predictions(stage_module_and_batch, stage, exp,
                                                                         smoke_data_root):
    m, batch = stage_module_and_batch(exp, smoke_data_root, stage, "rollout.steps=2")
    H = m.settings["num_hist"]
    assert batch["action"].shape[1] == H + 1 and m.hparams["rollout_steps"] == 2  # windows of h + 2 frames
    calls = []
    m.model.primary.register_forward_hook(lambda mod, args, out: calls.append(args[0].shape[0]))
    torch.manual_seed(0)
    loss = m.shared_step(batch, "train")
    B = batch["action"].shape[0]
    assert calls == [H * B, H * B]  # two predicted steps, each for every history length 1..H
    assert {k for k in m.logged if k.startswith("loss_step")} == {"loss_step1", "loss_step2"}
    torch.testing.assert_close(loss, (m.logged["loss_step1"] + m.logged["loss_step2"]) / 2)
    torch.manual_seed(0)
    one = one_step_losses(m, batch)[0 if stage == "primary" else 1]
    torch.testing.assert_close(m.logged["loss_step1"], one)  # step 1 is the teacher-forced step
    # the gradient flows through the fed-back frame unless the rollout is detached
    params = [p for p in m.parameters() if p.requires_grad]
    grads = torch.autograd.grad(m.logged["loss_step2"], params, allow_unused=True)
    m.rollout_detach = True
    torch.manual_seed(0)
    m.shared_step(batch, "train")
    detached = torch.autograd.grad(m.logged["loss_step2"], params, allow_unused=True)
    assert any(g is not None and d is not None and not torch.allclose(g, d) for g, d in zip(grads, detached))
    torch.testing.assert_close(m.logged["loss_step2"].detach(), loss * 2 - m.logged["loss_step1"].detach())


def test_the_localizer_refuses_rollout_steps_and_windows_must_hold_them(stage_module_and_batch, exp, smoke_data_root):
    with pytest.raises(Exception, match="rollout_steps > 1 is for the primary and lrm"):
        stage_module_and_batch(exp, smoke_data_root, "localizer", "+module.rollout_steps=2")
    m, batch = stage_module_and_batch(exp, smoke_data_root, "primary", "rollout.steps=3",
                                "data.num_pred=1")
    with pytest.raises(ValueError, match="num_pred must be >= module.rollout_steps = 3"):
        m.shared_step(batch, "train")


def _epochs(stage_dir, key):
    with open(stage_dir / "csv" / "metrics.csv") as f:
        return [float(r[key]) for r in csv.DictReader(f) if r.get(key)]


@pytest.mark.parametrize("stage, previous", [("primary", "localizer"), ("lrm", "primary")])
def test_rollout_training_lowers_the_loss(stage, previous, exp, compose_train, smoke_overrides, smoke_data_root,
                                          train_script):
    init = ck.best_checkpoint(exp / "smoke" / previous / "checkpoints")
    cfg = compose_train(smoke_overrides(exp, smoke_data_root, f"stage={stage}", "rollout.steps=2",
                                        f"init_from={init}", f"experiment_name=rollout2_{stage}"))
    train_script.train(cfg)
    run = exp / f"rollout2_{stage}" / stage
    val = _epochs(run, "val/loss")
    assert len(val) == 3 and val[-1] < val[0], val
    assert len(_epochs(run, "val/loss_step2")) == 3 and not _epochs(run, "val/loss_step3")
    meta = ck.read_checkpoint(run / "checkpoints" / "last.ckpt")["hyper_parameters"]
    assert meta["rollout_steps"] == 2 and meta["rollout_detach"] is False


def test_warm_start_fine_tunes_the_stage_from_its_own_checkpoint(stage_module_and_batch, exp, smoke_data_root,
                                                                 caplog):
    primary = ck.best_checkpoint(exp / "smoke" / "primary" / "checkpoints")
    trained = ck.model_state(ck.read_checkpoint(primary))
    m, _ = stage_module_and_batch(exp, smoke_data_root, "primary", "rollout.steps=2",
                            f"warm_start={primary}")
    state = m.model.state_dict()
    assert all(torch.equal(state[k], v) for k, v in trained.items() if k.startswith(("primary.", "localizer.")))
    assert m.hparams["warm_start"] == str(primary)
    assert [p.requires_grad for p in m.model.primary.parameters()] and all(
        p.requires_grad for p in m.model.primary.parameters())
    fresh, _ = stage_module_and_batch(exp, smoke_data_root, "primary")
    assert not any(torch.equal(fresh.model.state_dict()[k], v) for k, v in trained.items()
                   if k.startswith("primary.") and v.ndim == 2)  # without it the primary starts afresh
    # a checkpoint of another stage is refused, and so is one of another architecture
    localizer = ck.best_checkpoint(exp / "smoke" / "localizer" / "checkpoints")
    with pytest.raises(Exception, match="checkpoint of stage 'localizer', but stage 'primary'"):
        stage_module_and_batch(exp, smoke_data_root, "primary", f"warm_start={localizer}")
    with pytest.raises(Exception, match="incompatible with this run: model.primary"):
        stage_module_and_batch(exp, smoke_data_root, "primary", f"warm_start={primary}",
                         "model.ddpwm.primary.depth=2")


def test_warm_start_takes_this_stages_modules_from_a_later_stages_checkpoint(stage_module_and_batch, exp,
                                                                               smoke_data_root):
    """A later stage's checkpoint (e.g. a zoo entry) holds the earlier stages' modules: the localizer stage can
    start from a primary checkpoint, and takes only its own modules from it."""
    primary = ck.best_checkpoint(exp / "smoke" / "primary" / "checkpoints")
    trained = ck.model_state(ck.read_checkpoint(primary))
    m, _ = stage_module_and_batch(exp, smoke_data_root, "localizer", f"warm_start={primary}")
    state = m.model.state_dict()
    assert all(torch.equal(state[k], v) for k, v in trained.items()
               if k.startswith(("localizer.", "proprio_encoder.", "action_encoder.")))
    assert not any(torch.equal(state[k], v) for k, v in trained.items() if k.startswith("primary.") and v.ndim == 2)


def test_init_from_takes_the_frozen_stages_from_a_later_stages_checkpoint(stage_module_and_batch, exp,
                                                                         smoke_data_root):
    """``init_from`` may be a later stage's checkpoint (a zoo entry holds every stage): the primary stage then
    loads the localizer from a primary checkpoint as from the localizer's own; an earlier stage's is refused."""
    localizer = ck.best_checkpoint(exp / "smoke" / "localizer" / "checkpoints")
    primary = ck.best_checkpoint(exp / "smoke" / "primary" / "checkpoints")
    assert ck.holds_stage("lrm", "localizer") and ck.holds_stage("primary", "primary")
    assert not ck.holds_stage("localizer", "primary") and not ck.holds_stage("dense", "localizer")
    m, _ = stage_module_and_batch(exp, smoke_data_root, "primary", f"init_from={primary}")
    trained = ck.model_state(ck.read_checkpoint(localizer))
    state = m.model.state_dict()
    assert all(torch.equal(state[k], v) for k, v in trained.items() if k.startswith("localizer."))
    assert m.hparams["init_from"] == str(primary)
    with pytest.raises(Exception, match="checkpoint of stage 'localizer', but stage 'primary'"):
        stage_module_and_batch(exp, smoke_data_root, "lrm", f"init_from={localizer}")


def test_fixed_step_embeddings_are_orthonormal_and_are_not_trained(stage_module_and_batch, exp, smoke_data_root,
                                                                  compose_train, smoke_overrides, train_script):
    """``module.embeddings=fixed``: the localizer stage replaces the action and proprio embeddings (also
    warm-started ones) by seeded maps with unit singular values, keeps them out of training, and the later stages
    load them."""
    names = ("proprio_encoder", "action_encoder")
    primary = ck.best_checkpoint(exp / "smoke" / "primary" / "checkpoints")
    learned = ck.model_state(ck.read_checkpoint(primary))
    m, _ = stage_module_and_batch(exp, smoke_data_root, "localizer", "module.embeddings=fixed",
                                  f"warm_start={primary}", "seed=3")
    for name in names:
        w, old = getattr(m.model, name).proj.weight.detach(), learned[f"{name}.proj.weight"]
        assert not torch.allclose(w, old)
        torch.testing.assert_close(torch.linalg.svdvals(w), torch.ones(min(w.shape)))
        assert not torch.linalg.svdvals(old).min() > 0.99  # the learned one was not orthonormal already
        assert not any(p.requires_grad for p in getattr(m.model, name).parameters())
    assert all(p.requires_grad for p in m.model.localizer.parameters())
    assert m.hparams["embeddings"] == "fixed" and m.hparams["seed"] == 3
    again, _ = stage_module_and_batch(exp, smoke_data_root, "localizer", "module.embeddings=fixed", "seed=3")
    for name in names:  # seeded, whatever the warm start held
        assert torch.equal(getattr(again.model, name).proj.weight, getattr(m.model, name).proj.weight)
    default, _ = stage_module_and_batch(exp, smoke_data_root, "localizer")
    assert all(p.requires_grad for name in names for p in getattr(default.model, name).parameters())
    assert "embeddings" not in default.hparams
    with pytest.raises(Exception, match="module.embeddings must be one of"):
        stage_module_and_batch(exp, smoke_data_root, "localizer", "module.embeddings=frozen")
    # trained: the stage's checkpoint keeps the maps, and the primary stage trained on it loads them unchanged
    for stage, extra in (("localizer", ["module.embeddings=fixed"]), ("primary", [])):
        train_script.train(compose_train(smoke_overrides(exp, smoke_data_root, f"stage={stage}",
                                                         "experiment_name=fixed_embeddings", *extra)))
    states = [ck.model_state(ck.read_checkpoint(ck.best_checkpoint(exp / "fixed_embeddings" / s / "checkpoints")))
              for s in ("localizer", "primary")]
    for name in names:
        w = states[0][f"{name}.proj.weight"]
        torch.testing.assert_close(torch.linalg.svdvals(w), torch.ones(min(w.shape)))
        assert torch.count_nonzero(states[0][f"{name}.proj.bias"]) == 0
        assert torch.equal(states[1][f"{name}.proj.weight"], w)


def test_the_proprio_weight_adds_the_z_scored_proprio_error_of_the_foreground(stage_module_and_batch, exp,
                                                                              smoke_data_root):
    """``module.proprio_weight``: the primary's loss is the token MSE plus the weight times the MSE between the
    predicted and the true proprio in z-scored units; the term's gradient reaches the primary."""
    m, batch = stage_module_and_batch(exp, smoke_data_root, "primary",
                                "module.proprio_weight=2.0")
    assert m.hparams["proprio_weight"] == 2.0
    torch.manual_seed(0)
    loss = m.shared_step(batch, "train")
    torch.manual_seed(0)
    tokens_only = one_step_losses(m, batch)[0]
    torch.testing.assert_close(m.logged["fg_mse"], tokens_only)
    torch.testing.assert_close(loss, tokens_only + 2.0 * m.logged["proprio_mse"])
    with torch.no_grad():  # the true proprio of the targets, z-scored, as the stage's windows hold it
        _, proprio, _ = m.inputs(batch)
        H = m.settings["num_hist"]
        true = torch.cat([proprio[:, h] for h in m.history_lengths()])  # (M, P)
    w = m.windows(batch)
    torch.manual_seed(0)
    out = m.predict_step(w)
    pred = m.model.proprio_encoder.invert(m.model.foreground_proprio(out["fg"], out["is_fg"], w["current"]))
    torch.testing.assert_close(out["logs"]["proprio_mse"], torch.nn.functional.mse_loss(pred, true.float()),
                               atol=1e-4, rtol=1e-4)
    grads = torch.autograd.grad(out["logs"]["proprio_mse"], list(m.model.primary.parameters()), allow_unused=True)
    assert any(g is not None and g.abs().sum() > 0 for g in grads) and H >= 1
    from hydra.errors import InstantiationException

    with pytest.raises((ValueError, InstantiationException), match="proprio_weight must be >= 0"):
        stage_module_and_batch(exp, smoke_data_root, "primary", "module.proprio_weight=-1")


def trained_localizer(exp, name, smoke_data_root, compose_train, smoke_overrides, train_script, *overrides):
    """The best checkpoint of a one-epoch smoke localizer with ``overrides``, trained under ``exp / name``."""
    root = exp / name
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DDPWM_CACHE_DIR", str(exp / "cache"))
        train_script.train(compose_train(smoke_overrides(root, smoke_data_root, "stage=localizer",
                                                         "trainer.max_epochs=1", *overrides)))
    return ck.best_checkpoint(root / "smoke" / "localizer" / "checkpoints")


def test_warm_start_of_the_primary_keeps_it_under_a_localizer_of_another_size(
        stage_module_and_batch, exp, smoke_data_root, compose_train, smoke_overrides, train_script, caplog):
    """The primary (and lrm) warm start agrees with its checkpoint on what it loads; the frozen earlier stages come
    from init_from and may differ in size (e.g. a narrower localizer under a trained primary): the trained primary
    is loaded under the new localizer, with a warning that it was trained on another localizer's masks."""
    primary = ck.best_checkpoint(exp / "smoke" / "primary" / "checkpoints")
    trained = ck.model_state(ck.read_checkpoint(primary))
    narrow = trained_localizer(exp, "narrow", smoke_data_root, compose_train, smoke_overrides, train_script,
                               "model.ddpwm.localizer.proj_dim=8")
    with caplog.at_level("WARNING"):
        m, _ = stage_module_and_batch(exp, smoke_data_root, "primary", f"init_from={narrow}", f"warm_start={primary}",
                                      "model.ddpwm.localizer.proj_dim=8")
    assert m.model.localizer.proj.weight.shape[0] == 8 and m.hparams["model"]["localizer"]["proj_dim"] == 8
    state = m.model.state_dict()
    assert all(torch.equal(state[k], v) for k, v in trained.items() if k.startswith("primary."))
    assert re.search(r"trained with other [a-z_, ]*localizer", caplog.text)
    with pytest.raises(Exception, match="incompatible with this run: model.primary"):  # its own part must agree
        stage_module_and_batch(exp, smoke_data_root, "primary", f"init_from={narrow}", f"warm_start={primary}",
                               "model.ddpwm.localizer.proj_dim=8", "model.ddpwm.primary.depth=2")


def test_warm_start_of_the_primary_and_lrm_crosses_history_lengths(
        stage_module_and_batch, exp, smoke_data_root, compose_train, smoke_overrides, train_script):
    """The primary's and the LRM's weights do not depend on num_hist: a primary trained with two frames of history
    starts one trained with three (under a localizer and fusion trained with three); the localizer stage, whose
    fusion has a temporal embedding per history frame, still refuses a checkpoint of another history."""
    primary = ck.best_checkpoint(exp / "smoke" / "primary" / "checkpoints")
    trained = ck.model_state(ck.read_checkpoint(primary))
    assert ck.read_checkpoint(primary)["hyper_parameters"]["data"]["num_hist"] == 2
    hist3 = trained_localizer(exp, "hist3", smoke_data_root, compose_train, smoke_overrides, train_script,
                              "data.num_hist=3")
    m, _ = stage_module_and_batch(exp, smoke_data_root, "primary", f"init_from={hist3}", f"warm_start={primary}",
                                  "data.num_hist=3")
    assert m.settings["num_hist"] == 3 and m.model.fusion.temporal_pos.shape[0] == 3
    state = m.model.state_dict()
    assert all(torch.equal(state[k], v) for k, v in trained.items() if k.startswith("primary."))
    with pytest.raises(Exception, match="incompatible with this run: num_hist: checkpoint 2, this run 3"):
        stage_module_and_batch(exp, smoke_data_root, "localizer", f"warm_start={primary}", "data.num_hist=3")
    with pytest.raises(Exception, match="incompatible with this run: model.primary"):  # the rest must still agree
        stage_module_and_batch(exp, smoke_data_root, "primary", f"init_from={hist3}", f"warm_start={primary}",
                               "data.num_hist=3", "model.ddpwm.primary.depth=2")


def test_warm_start_of_the_lrm_may_change_its_residual_base(stage_module_and_batch, exp, smoke_data_root,
                                                            compose_train, smoke_overrides, train_script, caplog):
    """The residual base (``lrm.residual``: the current frame's tokens or the fused ones) decides what the LRM's
    update is added to, not its weights: an LRM trained on one base starts a run on the other, with a log line
    that says so; a change of its architecture is still refused."""
    init = f"init_from={ck.best_checkpoint(exp / 'smoke' / 'primary' / 'checkpoints')}"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DDPWM_CACHE_DIR", str(exp / "cache"))
        train_script.train(compose_train(smoke_overrides(exp, smoke_data_root, "stage=lrm", "trainer.max_epochs=1",
                                                         "experiment_name=residual_current", init)))
    lrm = ck.best_checkpoint(exp / "residual_current" / "lrm" / "checkpoints")
    trained = ck.read_checkpoint(lrm)
    assert trained["hyper_parameters"]["model"]["lrm"]["residual"] == "current"
    with caplog.at_level("INFO"):
        m, batch = stage_module_and_batch(exp, smoke_data_root, "lrm", init, f"warm_start={lrm}",
                                          "model.ddpwm.lrm.residual=fused")
    assert m.model.lrm.cfg.residual == "fused" and m.hparams["model"]["lrm"]["residual"] == "fused"
    state, weights = m.model.state_dict(), ck.model_state(trained)
    assert all(torch.equal(state[k], v) for k, v in weights.items() if k.startswith("lrm."))
    assert "model.lrm.residual: checkpoint 'current', this run 'fused'" in caplog.text
    # the same weights on the other base give another background
    same, _ = stage_module_and_batch(exp, smoke_data_root, "lrm", init, f"warm_start={lrm}")
    torch.manual_seed(0)
    fused_loss = m.shared_step(batch, "val")
    torch.manual_seed(0)
    assert not torch.equal(fused_loss, same.shared_step(batch, "val"))
    with pytest.raises(Exception, match="incompatible with this run: model.lrm"):
        stage_module_and_batch(exp, smoke_data_root, "lrm", init, f"warm_start={lrm}", "model.ddpwm.lrm.heads=1")

"""Validation early stopping: the fit stops when the monitored metric stops improving, the module ends with the
best checkpoint's weights, last.ckpt keeps the last state, and finished.json reports the stopping epoch."""

import json

import lightning as L
import torch
from torch.utils.data import DataLoader, TensorDataset

from ddpwm.training.checkpointing import AtomicCheckpointIO, EarlyStoppingToBest, StageCheckpoint


class _Worsening(L.LightningModule):
    """A linear model whose validation loss is the epoch number: epoch 0 is the best there will be."""

    def __init__(self):
        super().__init__()
        self.layer = torch.nn.Linear(4, 1)

    def training_step(self, batch, batch_idx):
        (x,) = batch
        return self.layer(x).pow(2).mean()

    def validation_step(self, batch, batch_idx):
        self.log("val/loss", float(self.current_epoch))

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def fit_worsening(tmp_path, patience: int, max_epochs: int):
    """Fit ``_Worsening`` with the early-stopping and checkpoint callbacks of a stage: (module, stop, trainer)."""
    torch.manual_seed(0)
    data = DataLoader(TensorDataset(torch.randn(32, 4)), batch_size=8)
    module = _Worsening()
    stop = EarlyStoppingToBest(monitor="val/loss", mode="min", patience=patience)
    ckpt = StageCheckpoint(dirpath=tmp_path, monitor="val/loss", mode="min", save_top_k=1, save_last=True,
                           filename="epoch{epoch:03d}", auto_insert_metric_name=False)
    trainer = L.Trainer(max_epochs=max_epochs, callbacks=[stop, ckpt], plugins=[AtomicCheckpointIO()], logger=False,
                        enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0)
    trainer.fit(module, data, data)
    return module, stop, trainer


def test_early_stopping_restores_the_best_weights(tmp_path, caplog):
    caplog.set_level("INFO", logger="ddpwm.training.checkpointing")
    module, stop, trainer = fit_worsening(tmp_path, patience=2, max_epochs=20)
    assert stop.stopped_epoch == 2 and trainer.current_epoch == 3  # epochs 1 and 2 did not improve: stop
    best = torch.load(tmp_path / "epoch000.ckpt", weights_only=True)["state_dict"]
    last = torch.load(tmp_path / "last.ckpt", weights_only=True)
    assert last["epoch"] == 2  # the last state stays in last.ckpt, for resuming
    assert stop.best_path == str(tmp_path / "epoch000.ckpt")
    for name, value in module.state_dict().items():
        assert torch.equal(value, best[name]), name
    assert not torch.equal(last["state_dict"]["layer.weight"], best["layer.weight"])  # it did train on
    assert "stopped early at epoch 2; restored the best weights" in caplog.text


def test_a_fit_that_reaches_its_epoch_limit_says_so_and_still_restores_the_best(tmp_path, caplog):
    caplog.set_level("INFO", logger="ddpwm.training.checkpointing")
    _, stop, _ = fit_worsening(tmp_path, patience=5, max_epochs=2)
    assert stop.stopped_epoch == 0 and stop.best_path == str(tmp_path / "epoch000.ckpt")
    assert "ran to its limit (2 epochs); restored the best weights" in caplog.text
    assert "stopped early" not in caplog.text


def test_the_early_stopping_callbacks_train_a_stage(cfg_train, train_script, tmp_path):
    cfg, _ = cfg_train("stage=localizer", "callbacks=early_stopping", "callbacks.early_stopping.patience=1",
                       "callbacks.early_stopping.min_delta=1000", "trainer.max_epochs=6")
    train_script.train(cfg)
    done = json.loads((tmp_path / "smoke" / "localizer" / "finished.json").read_text())
    # nothing improves by 1000: epoch 1 fails to, and the stage stops there
    assert done["early_stopped_epoch"] == 1 and done["epoch"] == 2
    assert done["best_checkpoint"].startswith("epoch") and done["best_score"] is not None


def test_a_chain_with_early_stopping_starts_each_stage_from_the_previous_best(cfg_train, train_script, tmp_path):
    # ranked by the *highest* validation loss, the best localizer checkpoint is the first epoch's (the loss falls),
    # not the last one: the primary stage must start from that one
    cfg, overrides = cfg_train("stage=all", "callbacks=early_stopping", "callbacks.early_stopping.patience=1",
                               "callbacks.early_stopping.mode=max", "callbacks.model_checkpoint.mode=max",
                               "trainer.max_epochs=4")
    train_script.run(cfg, overrides)
    from ddpwm import checkpoints as ck

    exp = tmp_path / "smoke"
    done = json.loads((exp / "localizer" / "finished.json").read_text())
    assert done["best_checkpoint"].startswith("epoch000") and done["early_stopped_epoch"] == 1
    best = exp / "localizer" / "checkpoints" / done["best_checkpoint"]
    prim = ck.read_checkpoint(exp / "primary" / "checkpoints" / "last.ckpt")
    assert prim["hyper_parameters"]["init_from"] == str(best)
    best_state = ck.read_checkpoint(best)["state_dict"]
    last_state = ck.read_checkpoint(exp / "localizer" / "checkpoints" / "last.ckpt")["state_dict"]
    keys = [k for k in best_state if k.startswith("model.localizer.")]
    assert any(not torch.equal(best_state[k], last_state[k]) for k in keys)  # best and last differ
    for k in keys:  # and the primary stage froze the best one
        assert torch.equal(prim["state_dict"][k], best_state[k]), k

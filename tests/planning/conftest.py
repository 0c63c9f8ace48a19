"""One tiny training run shared by the planning tests: the dense baseline on Wall with debug=smoke and the
scheduled MPC evaluation callback on (its checkpoint is the "tiny checkpoint" of the plan.py tests)."""

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # train.py / plan.py live at the repository root

SMOKE_MPC = [
    "callbacks=mpc_eval",
    "callbacks.mpc_eval.every_n_epochs=1",
    "callbacks.mpc_eval.eval.episodes=2",
    "callbacks.mpc_eval.eval.step_budget=10",
    "callbacks.mpc_eval.planner.num_samples=8",
    "callbacks.mpc_eval.planner.num_elites=2",
    "callbacks.mpc_eval.planner.iterations=1",
    "callbacks.mpc_eval.env_kwargs={image_size:56}",
    "callbacks.progress_bar.refresh_rate=0",
]


def compose(config_name: str, overrides: list[str]):
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    from ddpwm.conf import config_dir

    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        return hydra_compose(config_name=config_name, overrides=overrides)


@pytest.fixture(scope="session")
def smoke_dense_run(tmp_path_factory):
    """Train the tiny dense model for one epoch of two batches with the MPC callback; returns (cfg, metrics)."""
    import train

    root = tmp_path_factory.mktemp("smoke_train")
    cfg = compose("train", ["stage=dense", "debug=smoke", f"paths.output_root={root}", "trainer.max_epochs=1",
                            "trainer.limit_train_batches=2", "trainer.limit_val_batches=1", *SMOKE_MPC])
    metrics = train.train(cfg)
    return cfg, metrics


@pytest.fixture(scope="session")
def smoke_dense_ckpt(smoke_dense_run) -> Path:
    cfg, _ = smoke_dense_run
    path = Path(cfg.paths.output_dir) / "checkpoints" / "last.ckpt"
    assert path.is_file()
    return path


@pytest.fixture(scope="session")
def smoke_decoder_ckpt(smoke_dense_run) -> Path:
    """A tiny decoder stage on the same smoke data and encoder as the dense checkpoint (one epoch of 2 batches)."""
    import train

    dense_cfg, _ = smoke_dense_run
    cfg = compose("train", ["stage=decoder", "debug=smoke", f"paths.output_root={dense_cfg.paths.output_root}",
                            "trainer.max_epochs=1", "trainer.limit_train_batches=2", "trainer.limit_val_batches=1",
                            "callbacks.progress_bar.refresh_rate=0"])
    train.train(cfg)
    path = Path(cfg.paths.output_dir) / "checkpoints" / "last.ckpt"
    assert path.is_file()
    return path

"""Shared test setup: offline, quiet, deterministic."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
os.environ.setdefault("MPLBACKEND", "Agg")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(min(2, os.cpu_count() or 1))


@pytest.fixture(autouse=True)
def _cache_dir(tmp_path_factory, monkeypatch):
    """Every test gets its own feature-cache root, so no test reads another's cache."""
    monkeypatch.setenv("DDPWM_CACHE_DIR", str(tmp_path_factory.mktemp("ddpwm_cache")))


# ---- training configs (lightning-hydra-template style: hydra.compose + open_dict) -----------------------------
import importlib.util  # noqa: E402
from pathlib import Path  # noqa: E402

from ddpwm.conf import config_dir  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
CONF_DIR = config_dir()


def _compose(config_name, overrides=()):
    """The composed ``ddpwm/conf/<config_name>.yaml`` under ``overrides`` (Hydra's global state cleared first)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    import ddpwm.utils.config  # noqa: F401  (registers ${abspath:...})

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(config_name=config_name, overrides=list(overrides))


def _compose_train(overrides=()):
    """The composed ``train.yaml`` (train.py) under ``overrides``."""
    return _compose("train", overrides)


def _compose_pretrain(overrides=()):
    """The composed ``pretrain.yaml`` (pretrain.py) under ``overrides``."""
    return _compose("pretrain", overrides)


def _smoke_overrides(output_root, smoke_data_root, *extra):
    """Overrides of a ``debug=smoke`` training run writing under ``output_root``, sharing one smoke dataset."""
    return ["debug=smoke", f"paths.output_root={output_root}", f"smoke_data.root={smoke_data_root}", *extra]


def _stage_module_and_batch(output_root, smoke_data_root, stage, *extra):
    """A smoke run's stage module (loading the previous stages under ``output_root``) and one training batch; its
    logged values are collected in ``module.logged`` instead of going to a trainer."""
    import hydra
    from omegaconf import open_dict

    from ddpwm.training.smoke_data import ensure_smoke_dataset

    cfg = _compose_train(_smoke_overrides(output_root, smoke_data_root, f"stage={stage}", *extra))
    with open_dict(cfg):
        cfg.data.data_dir = str(ensure_smoke_dataset(cfg))
    dm = hydra.utils.instantiate(cfg.data)
    dm.setup("fit")
    module = hydra.utils.instantiate(cfg.module)
    module.logged = {}
    module.log_metrics = lambda split, values, batch_size: module.logged.update(values)
    module.log_mask = lambda *args: None
    return module, next(iter(dm.train_dataloader()))


# Test modules take these as fixtures: ``from conftest import ...`` is ambiguous with several conftest.py files.
@pytest.fixture(scope="session")
def compose_train():
    """``compose_train(overrides) -> DictConfig`` of ``train.yaml``."""
    return _compose_train


@pytest.fixture(scope="session")
def compose_pretrain():
    """``compose_pretrain(overrides) -> DictConfig`` of ``pretrain.yaml``."""
    return _compose_pretrain


@pytest.fixture(scope="session")
def smoke_overrides():
    """``smoke_overrides(output_root, smoke_data_root, *extra) -> list[str]`` of a ``debug=smoke`` run."""
    return _smoke_overrides


@pytest.fixture(scope="session")
def stage_module_and_batch():
    """``stage_module_and_batch(output_root, smoke_data_root, stage, *extra) -> (module, batch)``: a smoke stage's
    module with its logged values in ``module.logged``, and one training batch."""
    return _stage_module_and_batch


@pytest.fixture(scope="session")
def repo_root():
    return REPO_ROOT


@pytest.fixture(scope="session")
def train_script():
    """``train.py`` of the repository, imported as a module (it is a script, not part of the package)."""
    spec = importlib.util.spec_from_file_location("ddpwm_train_script", REPO_ROOT / "train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def smoke_data_root(tmp_path_factory):
    """One folder for the tiny self-made datasets of smoke runs, shared by the session's tests."""
    return tmp_path_factory.mktemp("smoke_data")


def _smoke_config_factory(compose, tmp_path, smoke_data_root):
    def make(*extra, output_root=None):
        overrides = _smoke_overrides(output_root or tmp_path, smoke_data_root, *extra)
        return compose(overrides), overrides

    return make


@pytest.fixture
def cfg_train(tmp_path, smoke_data_root):
    """A factory: ``cfg_train(*overrides) -> (cfg, overrides)`` of a smoke run under this test's tmp_path."""
    return _smoke_config_factory(_compose_train, tmp_path, smoke_data_root)


@pytest.fixture
def cfg_pretrain(tmp_path, smoke_data_root):
    """``cfg_pretrain(*overrides) -> (cfg, overrides)`` of a smoke encoder pretraining under this test's tmp_path."""
    return _smoke_config_factory(_compose_pretrain, tmp_path, smoke_data_root)


@pytest.fixture(scope="session")
def smoke_ssl_chain(tmp_path_factory, smoke_data_root, train_script):
    """A tiny trained DDP-WM chain (``stage=all debug=smoke``, one epoch of two batches per stage) on a tiny
    self-supervised encoder file (``encoder=ssl``, 56 px, 4 x 4 patches): the experiment folder, with
    ``encoder/encoder.pt`` and ``{localizer,primary,lrm}/checkpoints``. Its checkpoints plan on Wall at 56 px."""
    from ddpwm.models.encoders.ssl import SSLEncoderConfig, SSLViT, save_encoder_checkpoint

    root = tmp_path_factory.mktemp("ssl_chain")
    torch.manual_seed(0)
    encoder = root / "smoke" / "encoder" / "encoder.pt"
    save_encoder_checkpoint(SSLViT(SSLEncoderConfig(image_size=56, patch_size=14, embed_dim=16, depth=1,
                                                    num_heads=2)), encoder)
    overrides = _smoke_overrides(root, smoke_data_root, "stage=all", "encoder=ssl", f"encoder.ckpt={encoder}",
                                 "encoder.image_size=56", "encoder.patch_size=14", "trainer.max_epochs=1",
                                 "trainer.limit_train_batches=2", "trainer.limit_val_batches=1")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DDPWM_CACHE_DIR", str(root / "cache"))
        train_script.run(_compose_train(overrides), overrides)
    return root / "smoke"

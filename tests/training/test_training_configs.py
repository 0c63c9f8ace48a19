"""Every experiment config composes with every stage (compose and resolve only, no training)."""

from pathlib import Path

import hydra
import pytest
from omegaconf import OmegaConf

from ddpwm.conf import config_dir

CONF_DIR = config_dir()

EXPERIMENTS = sorted(p.stem for p in (CONF_DIR / "experiment").glob("*.yaml"))
STAGES = ("localizer", "primary", "lrm", "dense", "decoder", "all")
MODULES = {"localizer": "LocalizerModule", "primary": "PrimaryModule", "lrm": "LRMModule", "dense": "DenseModule",
           "decoder": "DecoderModule"}


def test_every_task_has_a_paper_and_a_cpu_experiment():
    tasks = {"pusht", "pointmaze", "wall", "rope", "granular"}
    assert tasks | {f"{t}_cpu" for t in tasks} <= set(EXPERIMENTS)


def check_composed(cfg, experiment, stage):
    resolved = OmegaConf.to_container(cfg, resolve=True)
    assert resolved["paths"]["output_dir"].endswith(f"{cfg.experiment_name}/{stage}")
    assert cfg.env.name == experiment.removesuffix("_cpu") and cfg.module.settings.env_id == cfg.env.id
    assert resolved["optimizer"] == {"_target_": "torch.optim.AdamW", "_partial_": True, "lr": 7e-4,
                                     "weight_decay": 0.01}
    assert resolved["scheduler"] is None  # constant learning rate
    if stage == "all":
        assert list(cfg.stage.chain) == ["localizer", "primary", "lrm"]
        return
    assert cfg.module._target_.endswith(MODULES[stage])
    hydra.utils.get_class(cfg.module._target_)  # importable
    assert cfg.model.kind == {"dense": "dense", "decoder": "decoder"}.get(stage, "ddpwm")
    if experiment.endswith("_cpu"):
        # no DINOv2 weights on a CPU machine: the random stand-in or our self-supervised encoder
        assert cfg.data.use_cache and cfg.encoder.image_size <= 112
        assert cfg.encoder.kind in ("random", "pretrained") and not cfg.encoder.get("pretrained", False)
    else:
        assert cfg.data.batch_size == 64 and cfg.trainer.max_epochs == 100
        assert cfg.encoder.image_size == 196 and cfg.encoder.pretrained is True


# Composition costs ~0.5-2 s here, so every experiment is composed once and every stage with one experiment.
@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_every_experiment_composes(experiment, compose_train):
    check_composed(compose_train([f"experiment={experiment}"]), experiment, "localizer")


@pytest.mark.parametrize("stage", ["primary", "lrm", "dense", "decoder", "all"])
def test_every_stage_composes_with_an_experiment(stage, compose_train):
    check_composed(compose_train(["experiment=pusht", f"stage={stage}"]), "pusht", stage)


def test_cpu_experiment_composes_with_the_dense_baseline(compose_train):
    check_composed(compose_train(["experiment=pusht_cpu", "stage=dense"]), "pusht_cpu", "dense")


def test_experiment_model_scale_sizes_each_model_kind(compose_train):
    # conf/model_scale/<experiment>_<model>.yaml: one experiment, a size per model kind
    ddpwm = compose_train(["experiment=wall_cpu", "stage=primary"])
    assert (ddpwm.model.primary.depth, ddpwm.model.primary.k_min, ddpwm.model.localizer.proj_dim) == (3, 8, 64)
    assert ddpwm.encoder.kind == "pretrained" and ddpwm.encoder.ckpt.endswith("wall_cpu/encoder/encoder.pt")
    dense = compose_train(["experiment=wall_cpu", "stage=dense"]).model
    assert (dense.kind, dense.depth, dense.heads, dense.mlp_dim) == ("dense", 3, 4, 512)
    assert compose_train(["experiment=wall", "stage=dense"]).model.depth == 6  # no scale file: paper size
    # the encoder stage's own settings win over the scale's: no feature cache of the encoder it is training
    enc = compose_train(["experiment=wall_cpu", "stage=encoder"])
    assert enc.data.use_cache is False and enc.data.batch_size == 16 and enc.encoder.image_size == 64


def test_paper_model_dims(compose_train):
    cfg = compose_train(["experiment=pusht", "stage=localizer"])
    loc, prim = cfg.model.localizer, cfg.model.primary
    assert (loc.proj_dim, loc.depth, loc.mlp_ratio) == (192, 6, 4.0)
    assert (prim.depth, prim.heads, prim.head_dim, prim.mlp_dim, prim.k_min) == (6, 16, 64, 2048, 32)
    assert cfg.module.pos_weight == 10.0 and cfg.module.history == "all"
    assert (cfg.data.num_hist, cfg.data.frameskip) == (3, 5)
    dense = compose_train(["experiment=pusht", "stage=dense"]).model
    assert (dense.depth, dense.heads, dense.head_dim, dense.mlp_dim) == (6, 16, 64, 2048)


@pytest.mark.parametrize("stage", ["localizer", "dense", "decoder"])
def test_smoke_shrinks_every_model_kind(stage, compose_train):
    cfg = compose_train(["debug=smoke", f"stage={stage}"])
    assert cfg.data.data_dir is None and cfg.smoke_data.env == "wall" and cfg.trainer.limit_train_batches == 4
    if stage in ("localizer", "primary", "lrm"):
        assert cfg.model.primary.depth == 1 and cfg.model.localizer.depth == 1
    elif stage == "dense":
        assert cfg.model.depth == 1
    elif stage == "decoder":
        assert cfg.model.stages == 1


@pytest.mark.parametrize(
    "logger, trainer", [("csv", "cpu"), ("tensorboard", "default"), ("mlflow", "ddp"), ("many", "default")]
)
def test_logger_and_trainer_groups_compose(logger, trainer, compose_train):
    cfg = compose_train([f"logger={logger}", f"trainer={trainer}"])
    targets = [node._target_ for node in cfg.logger.values()]
    assert targets and all(t.startswith(("lightning.pytorch.loggers.", "ddpwm.utils.loggers.")) for t in targets)
    if "mlflow" in logger or logger == "many":
        assert cfg.logger.mlflow.tracking_uri.startswith("sqlite:///")
    assert cfg.trainer._target_ == "lightning.pytorch.Trainer"
    if trainer == "ddp":
        assert cfg.trainer.strategy == "ddp" and cfg.trainer.devices == 2


def test_callbacks_checkpoint_top_k_and_last(compose_train):
    cfg = compose_train([])
    ckpt = cfg.callbacks.model_checkpoint
    assert ckpt.save_top_k == 3 and ckpt.save_last and ckpt.monitor == "val/loss"
    assert not compose_train(["callbacks=none"]).get("callbacks")


def test_cpu_experiments_bound_the_encoder_stage_by_steps_not_their_epochs(compose_train):
    # conf/stage_scale/encoder_cpu.yaml: an experiment's max_epochs is for the world-model stages; the encoder's
    # budget is max_steps (Rope's small dataset would otherwise stop it after 3 epochs = 36 steps)
    for task in ("rope", "pusht", "wall"):
        enc = compose_train([f"experiment={task}_cpu", "stage=encoder"])
        assert enc.trainer.max_epochs == -1 and enc.trainer.max_steps == 800
        loc = compose_train([f"experiment={task}_cpu", "stage=localizer"])
        assert loc.trainer.max_epochs == compose_train([f"experiment={task}_cpu", "stage=dense"]).trainer.max_epochs > 0
    assert compose_train(["experiment=rope_cpu", "stage=encoder", "trainer.max_epochs=2"]).trainer.max_epochs == 2
    assert compose_train(["stage=encoder", "env=rope"]).trainer.max_epochs == 100  # no scale: the stage's own


def test_stage_env_sets_the_pointmaze_encoder_stage_only(compose_train):
    # conf/stage_env/encoder_pointmaze.yaml: frames one env step apart and the warmed-up multi-frame sparse term
    # for stage=encoder on PointMaze (also via its CPU experiment); other stages and tasks keep their settings
    for overrides in (["stage=encoder", "env=pointmaze"], ["experiment=pointmaze_cpu", "stage=encoder"]):
        cfg = compose_train(overrides)
        m = cfg.module
        assert cfg.data.frameskip == 1 and cfg.module.settings.frameskip == 1 and cfg.trainer.max_steps == 800
        assert (m.sparse_weight, m.sparse_start_step, m.sparse_ramp_steps, m.sparse_max_offset) == (2.0, 400, 200, 5)
    wall = compose_train(["stage=encoder", "env=wall"])
    assert wall.data.frameskip == wall.env.frameskip == 5
    assert (wall.module.sparse_weight, wall.module.sparse_start_step, wall.module.sparse_max_offset) == (1.0, 0, 1)
    localizer = compose_train(["stage=localizer", "env=pointmaze"])
    assert localizer.data.frameskip == 5 and "sparse_weight" not in localizer.module
    assert compose_train(["stage=encoder", "env=pointmaze", "data.frameskip=2"]).data.frameskip == 2  # CLI wins

"""Every experiment config composes with every stage and with pretraining (compose and resolve only, no training)."""

import dataclasses

import hydra
import pytest
from omegaconf import OmegaConf

from ddpwm.conf import config_dir
from ddpwm.models.ddpwm import DDPWMConfig

CONF_DIR = config_dir()

EXPERIMENTS = sorted(p.stem for p in (CONF_DIR / "experiment").glob("*.yaml"))
STAGES = ("localizer", "primary", "lrm", "dense", "decoder", "all")
GROUPS = sorted(p.name for p in CONF_DIR.iterdir() if p.is_dir() and any(p.glob("*.yaml")))


def task_of(experiment):
    """The env an experiment selects: <task> and <task>_cpu; ``cpu`` alone keeps the default task (pusht)."""
    return "pusht" if experiment == "cpu" else experiment.removesuffix("_cpu")


def is_cpu(experiment):
    return experiment == "cpu" or experiment.endswith("_cpu")
MODULES = {"localizer": "LocalizerModule", "primary": "PrimaryModule", "lrm": "LRMModule", "dense": "DenseModule",
           "decoder": "DecoderModule"}


def test_every_task_has_a_paper_and_a_cpu_experiment():
    tasks = {"pusht", "pointmaze", "wall", "rope", "granular"}
    assert tasks | {f"{t}_cpu" for t in tasks} <= set(EXPERIMENTS)


def check_composed(cfg, experiment, stage):
    resolved = OmegaConf.to_container(cfg, resolve=True)
    assert resolved["paths"]["output_dir"].endswith(f"{cfg.experiment_name}/{stage}")
    assert cfg.env.name == task_of(experiment) and cfg.module.settings.env_id == cfg.env.id
    assert resolved["optimizer"] == {"_target_": "torch.optim.AdamW", "_partial_": True, "lr": 7e-4,
                                     "weight_decay": 0.01}
    assert resolved["scheduler"] is None  # constant learning rate
    if stage == "all":
        assert list(cfg.stage.chain) == ["localizer", "primary", "lrm"]
        return
    assert cfg.module._target_.endswith(MODULES[stage])
    hydra.utils.get_class(cfg.module._target_)  # importable
    assert cfg.module.model.kind == {"dense": "dense", "decoder": "decoder"}.get(stage, "ddpwm")
    if is_cpu(experiment):
        # no DINOv2 weights on a CPU machine: the random stand-in or our self-supervised encoder
        assert cfg.data.use_cache and cfg.encoder.image_size <= 112
        assert cfg.encoder.kind in ("random", "ssl") and not cfg.encoder.get("pretrained", False)
    else:
        assert cfg.data.batch_size == 64 and cfg.trainer.max_epochs == 100
        assert cfg.encoder.image_size == 196 and cfg.encoder.pretrained is True


@pytest.mark.parametrize("stage", STAGES)
@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_every_experiment_composes_with_every_stage(experiment, stage, compose_train):
    check_composed(compose_train([f"experiment={experiment}", f"stage={stage}"]), experiment, stage)


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_every_experiment_composes_for_pretraining(experiment, compose_pretrain, compose_train):
    cfg = compose_pretrain([f"experiment={experiment}"])
    resolved = OmegaConf.to_container(cfg, resolve=True)
    assert resolved["paths"]["output_dir"].endswith(f"{cfg.experiment_name}/encoder")
    assert cfg.env.name == task_of(experiment) and cfg.module.settings.env_id == cfg.env.id
    assert cfg.module._target_.endswith("EncoderPretrainModule") and "model" not in cfg.module
    hydra.utils.get_class(cfg.module._target_)
    assert cfg.encoder.kind == "ssl" and "init_from" not in cfg
    # pretraining's own settings, whatever the experiment sets for the world-model stages
    assert (cfg.data.batch_size, cfg.data.use_cache, cfg.data.num_pred) == (16, False, 5)
    assert resolved["optimizer"]["lr"] == 2e-3 and cfg.trainer.max_steps == 800
    if is_cpu(experiment):  # where train.py experiment=<task>_cpu reads it
        train = compose_train([f"experiment={experiment}"])
        assert train.encoder.ckpt == f"{resolved['paths']['output_dir']}/encoder.pt"
        assert cfg.encoder.image_size == train.encoder.image_size == 64 and cfg.torch_threads == 1


def test_no_group_is_chosen_by_a_composed_name():
    # every default is a plain option (or null): a setting's source is one file away from the defaults list
    for name in ("train", "pretrain", "plan", "collect", "landscape"):
        for entry in OmegaConf.load(CONF_DIR / f"{name}.yaml").get("defaults", []):
            assert "${" not in str(entry), (name, entry)
    for path in CONF_DIR.glob("*/*.yaml"):
        for entry in OmegaConf.load(path).get("defaults", []) or []:
            assert "${" not in str(entry) and "optional" not in str(entry), (path, entry)


def test_every_group_is_described_in_the_readme(repo_root):
    readme = (repo_root / "README.md").read_text()
    config_part = readme[readme.index("## Configuration"):]
    for group in GROUPS:
        assert f"| `{group}` |" in config_part, group
    assert len(GROUPS) <= 12, GROUPS  # about ten: the bound, with eval shared by plan.py and the callback


def test_cpu_experiments_size_each_model_kind(compose_train, compose_pretrain):
    # conf/experiment/cpu.yaml: one experiment, a size per model kind (model.ddpwm / model.dense / model.decoder)
    ddpwm = compose_train(["experiment=wall_cpu", "stage=primary"])
    model = ddpwm.module.model
    assert (model.primary.depth, model.primary.k_min, model.localizer.proj_dim) == (3, 8, 64)
    assert ddpwm.encoder.kind == "ssl" and ddpwm.encoder.ckpt.endswith("wall_cpu/encoder/encoder.pt")
    dense = compose_train(["experiment=wall_cpu", "stage=dense"]).module.model
    assert (dense.kind, dense.depth, dense.heads, dense.mlp_dim) == ("dense", 3, 4, 512)
    assert compose_train(["experiment=wall", "stage=dense"]).module.model.depth == 6  # paper size
    # pretraining's own settings win over the CPU scale's: no feature cache of the encoder it is training
    enc = compose_pretrain(["experiment=wall_cpu"])
    assert enc.data.use_cache is False and enc.data.batch_size == 16 and enc.encoder.image_size == 64


def test_paper_model_dims(compose_train):
    cfg = compose_train(["experiment=pusht", "stage=localizer"])
    loc, prim = cfg.module.model.localizer, cfg.module.model.primary
    assert (loc.proj_dim, loc.depth, loc.mlp_ratio) == (192, 6, 4.0)
    assert (prim.depth, prim.heads, prim.head_dim, prim.mlp_dim, prim.k_min) == (6, 16, 64, 2048, 32)
    assert cfg.module.pos_weight == 10.0 and cfg.module.history == "all"
    assert (cfg.data.num_hist, cfg.data.frameskip) == (3, 5)
    dense = compose_train(["experiment=pusht", "stage=dense"]).module.model
    assert (dense.depth, dense.heads, dense.head_dim, dense.mlp_dim) == (6, 16, 64, 2048)


def test_every_ddpwm_part_setting_is_in_the_config(compose_train):
    # each field of a part's dataclass can be overridden from the command line without Hydra's "+"
    model = compose_train(["experiment=pusht_cpu", "stage=localizer", "model.ddpwm.fusion.head_dim=32"]).module.model
    for part in ("fusion", "localizer", "primary", "lrm"):
        fields = {f.name for f in dataclasses.fields(type(getattr(DDPWMConfig(), part)))}
        assert fields <= set(model[part]), (part, fields - set(model[part]))
    assert model.fusion.head_dim == 32 and model.lrm.head_dim is None


@pytest.mark.parametrize("stage", ["localizer", "dense", "decoder"])
def test_smoke_shrinks_every_model_kind(stage, compose_train):
    cfg = compose_train(["debug=smoke", f"stage={stage}"])
    assert cfg.data.data_dir is None and cfg.smoke_data.env == "wall" and cfg.trainer.limit_train_batches == 4
    model = cfg.module.model
    if stage in ("localizer", "primary", "lrm"):
        assert model.primary.depth == 1 and model.localizer.depth == 1
    elif stage == "dense":
        assert model.depth == 1
    elif stage == "decoder":
        assert model.stages == 1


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


def test_experiments_bound_pretraining_by_steps_not_their_epochs(compose_train, compose_pretrain):
    # an experiment's max_epochs is for the world-model stages; pretraining's budget is max_steps (Rope's small
    # dataset would otherwise stop it after 3 epochs = 36 steps)
    for task in ("rope", "pusht", "wall"):
        enc = compose_pretrain([f"experiment={task}_cpu"])
        assert enc.trainer.max_epochs == -1 and enc.trainer.max_steps == 800
        loc = compose_train([f"experiment={task}_cpu", "stage=localizer"])
        assert loc.trainer.max_epochs == compose_train([f"experiment={task}_cpu", "stage=dense"]).trainer.max_epochs > 0
    assert compose_pretrain(["experiment=rope_cpu", "trainer.max_epochs=2"]).trainer.max_epochs == 2
    # without an experiment: pretrain.yaml's own (train.py stage=encoder had 100 epochs here; max_steps bounds it)
    assert compose_pretrain(["env=rope"]).trainer.max_epochs == -1
    assert compose_pretrain(["experiment=rope"]).trainer.max_epochs == -1


def test_env_pretrain_settings_apply_to_pointmaze_pretraining_only(compose_train, compose_pretrain):
    # conf/env/pointmaze.yaml `pretrain:`: frames one env step apart and the warmed-up multi-frame sparse term
    # for pretraining on PointMaze (also via its CPU experiment); the world-model stages and other tasks keep theirs
    for overrides in (["env=pointmaze"], ["experiment=pointmaze_cpu"]):
        cfg = compose_pretrain(overrides)
        m = cfg.module
        assert cfg.data.frameskip == 1 and cfg.module.settings.frameskip == 1 and cfg.trainer.max_steps == 800
        assert (m.sparse_weight, m.sparse_start_step, m.sparse_ramp_steps, m.sparse_max_offset) == (2.0, 400, 200, 5)
    wall = compose_pretrain(["env=wall"])
    assert wall.data.frameskip == wall.env.frameskip == 5
    assert (wall.module.sparse_weight, wall.module.sparse_start_step, wall.module.sparse_max_offset) == (1.0, 0, 1)
    localizer = compose_train(["stage=localizer", "env=pointmaze"])
    assert localizer.data.frameskip == 5 and "sparse_weight" not in localizer.module
    assert compose_pretrain(["env=pointmaze", "data.frameskip=2"]).data.frameskip == 2  # CLI wins


@pytest.mark.parametrize("experiment", [e for e in EXPERIMENTS if is_cpu(e)])
def test_cpu_experiments_train_each_stage_to_convergence_with_early_stopping(experiment, compose_train,
                                                                              compose_pretrain):
    for stage in ("localizer", "primary", "lrm", "dense", "decoder"):
        cfg = compose_train([f"experiment={experiment}", f"stage={stage}"])
        stop, ckpt = cfg.callbacks.early_stopping, cfg.callbacks.model_checkpoint
        assert stop._target_.endswith("EarlyStoppingToBest")
        # it stops on, and restores the best of, the metric the checkpoints rank by
        assert stop.monitor == ckpt.monitor == cfg.stage.monitor and stop.mode == ckpt.mode == "min"
        assert stop.patience >= 3 and cfg.trainer.max_epochs >= 50, (stage, stop.patience, cfg.trainer.max_epochs)
    # pretraining keeps its step budget, without early stopping
    enc = compose_pretrain([f"experiment={experiment}"])
    assert enc.callbacks.get("early_stopping") is None and enc.trainer.max_steps == 800
    assert compose_train([f"experiment={experiment.removesuffix('_cpu')}" if experiment != "cpu" else
                          "experiment=pusht"]).callbacks.get("early_stopping") is None  # the paper scale: 100 epochs


def test_each_model_kind_has_a_settable_learning_rate(cfg_train):
    def lr_of(*overrides):
        cfg, _ = cfg_train(*overrides)
        module = hydra.utils.instantiate(cfg.module)
        opt = module.configure_optimizers()
        opt = opt["optimizer"] if isinstance(opt, dict) else opt
        assert {g["lr"] for g in opt.param_groups} == {module.hparams.optimizer["lr"]}  # the checkpoint records it
        return module.hparams.optimizer["lr"]

    smoke_lr = 1e-2  # debug=smoke's optimizer.lr: every kind's default
    assert lr_of("stage=dense") == lr_of("stage=decoder") == lr_of("stage=localizer") == smoke_lr
    # DINO-WM's: predictor 5e-4, decoder 3e-4, each only for its own kind
    assert lr_of("stage=dense", "lr.dense=5e-4", "lr.decoder=3e-4") == 5e-4
    assert lr_of("stage=decoder", "lr.dense=5e-4", "lr.decoder=3e-4") == 3e-4
    assert lr_of("stage=localizer", "lr.dense=5e-4", "lr.decoder=3e-4") == smoke_lr
    assert lr_of("stage=localizer", "lr.ddpwm=2e-4") == 2e-4


def test_rollout_steps_reach_the_primary_and_lrm_stages_of_a_chain(compose_train):
    for stage in ("primary", "lrm"):
        cfg = compose_train([f"stage={stage}", "rollout.steps=3"])
        assert cfg.module.rollout_steps == 3 and cfg.data.num_pred == 3 and cfg.module.rollout_detach is False
        assert compose_train([f"stage={stage}"]).module.rollout_steps == 1  # the default: one step ahead
    loc = compose_train(["stage=localizer", "rollout.steps=3"])  # stage=all composes every stage with it
    assert "rollout_steps" not in loc.module and loc.data.num_pred == 1

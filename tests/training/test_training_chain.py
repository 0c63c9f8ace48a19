"""The DDP-WM chain localizer -> primary -> lrm on a tiny config: a short real run, self-describing checkpoints,
frozen earlier stages, planner loading, and refusal of incompatible checkpoints."""

import csv

import hydra
import pytest
import torch

from ddpwm import checkpoints as ck
from ddpwm.training.base import StageModule

STAGES = ("localizer", "primary", "lrm")
#: per stage, the set of (model child, training mode) pairs seen in the chain run's training steps
TRAINING_MODES: dict[str, set[tuple[str, bool]]] = {}


@pytest.fixture(scope="module")
def chain(tmp_path_factory, smoke_data_root, train_script, compose_train, smoke_overrides):
    """``train.py stage=all debug=smoke`` (3 epochs of 4 steps per stage), run once for this module's tests;
    every training step's modes of the model's parts are recorded in ``TRAINING_MODES``."""
    root = tmp_path_factory.mktemp("chain")
    overrides = smoke_overrides(root, smoke_data_root, "stage=all")
    step = StageModule.training_step

    def recording_step(self, batch, batch_idx):
        modes = TRAINING_MODES.setdefault(self.stage, set())
        modes.update((name, m.training) for name, m in self.model.named_children())
        return step(self, batch, batch_idx)

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DDPWM_CACHE_DIR", str(root / "cache"))
        mp.setattr(StageModule, "training_step", recording_step)
        metrics = train_script.run(compose_train(overrides), overrides)
    return root / "smoke", metrics


def epoch_values(stage_dir, key):
    with open(stage_dir / "csv" / "metrics.csv") as f:
        return [float(r[key]) for r in csv.DictReader(f) if r.get(key)]


def test_chain_runs_every_stage_and_the_loss_falls(chain):
    exp, metrics = chain
    for stage in STAGES:
        assert (exp / stage / "checkpoints" / "last.ckpt").is_file()
        assert (exp / stage / "config.yaml").is_file()
        assert f"{stage}/val/loss" in metrics
        val = epoch_values(exp / stage, "val/loss")
        assert len(val) == 3, val
        assert all(v == v for v in val), val  # finite
    # the trained stages learn: validation loss after the last epoch below the first epoch's
    for stage in STAGES:
        val = epoch_values(exp / stage, "val/loss")
        assert val[-1] < val[0], (stage, val)
    # mask metrics and the changed-token count are logged
    for key in ("val/mask_iou", "val/mask_precision", "val/mask_recall", "val/mask_f1", "val/k", "val/changed"):
        assert epoch_values(exp / "localizer", key), key
    for key in ("val/fg_mse", "val/bg_mse"):
        assert epoch_values(exp / "primary", key) and epoch_values(exp / "lrm", key), key


def test_checkpoints_describe_themselves(chain):
    exp, _ = chain
    meta = ck.read_checkpoint(exp / "lrm" / "checkpoints" / "last.ckpt")["hyper_parameters"]
    assert meta["stage"] == "lrm"
    assert meta["data"] == {"env_id": "ddpwm/Wall-v0", "frameskip": 5, "num_hist": 2, "image_size": 56,
                            "action_dim": 10, "env_action_dim": 2, "proprio_dim": 2}
    assert meta["model"]["kind"] == "ddpwm" and meta["model"]["num_patches"] == 16
    assert meta["encoder"]["cache_key"].startswith("dinov2-random-init")
    assert len(meta["stats"]["action_mean"]) == 2 and len(meta["stats"]["proprio_std"]) == 2
    # each stage names the checkpoint it started from: the best of the previous stage in this experiment
    assert meta["init_from"].startswith(str(exp / "primary" / "checkpoints"))
    prim = ck.read_checkpoint(exp / "primary" / "checkpoints" / "last.ckpt")["hyper_parameters"]
    assert prim["init_from"] == str(ck.best_checkpoint(exp / "localizer" / "checkpoints"))
    state = ck.read_checkpoint(exp / "lrm" / "checkpoints" / "last.ckpt")["state_dict"]
    assert not any(k.startswith(ck.ENCODER_PREFIX) for k in state), "the frozen encoder is not stored"


def test_earlier_stages_stay_frozen(chain):
    exp, _ = chain
    loc = ck.read_checkpoint(ck.best_checkpoint(exp / "localizer" / "checkpoints"))["state_dict"]
    prim_path = ck.read_checkpoint(exp / "lrm" / "checkpoints" / "last.ckpt")["hyper_parameters"]["init_from"]
    prim = ck.read_checkpoint(prim_path)["state_dict"]
    lrm = ck.read_checkpoint(exp / "lrm" / "checkpoints" / "last.ckpt")["state_dict"]
    frozen1 = [k for k in loc if k.startswith(("model.fusion.", "model.localizer.", "model.action_encoder."))]
    assert frozen1
    for k in frozen1:
        assert torch.equal(loc[k], prim[k]) and torch.equal(loc[k], lrm[k]), k
    for k in [k for k in prim if k.startswith("model.primary.")]:
        assert torch.equal(prim[k], lrm[k]), k
    # and the stage's own module did train
    assert any(not torch.equal(prim[k], lrm[k]) for k in prim if k.startswith("model.lrm."))


def test_frozen_stages_run_in_eval_mode_while_a_stage_trains(chain):
    """Dropout is off in the frozen parts during fit (Lightning keeps each submodule's mode as built), so a stage
    trains on the earlier stages' outputs as they are at inference; the part it trains is in training mode."""
    assert set(TRAINING_MODES) == set(STAGES)
    trains = {"fusion": "localizer", "localizer": "localizer", "primary": "primary", "lrm": "lrm"}
    for stage, modes in TRAINING_MODES.items():
        mode = dict(modes)
        assert len(mode) == len(modes), f"a part switched mode within stage {stage}: {sorted(modes)}"
        for part, its_stage in trains.items():
            if part in mode:
                assert mode[part] is (stage == its_stage), (stage, part, mode[part])
        assert {"fusion", "localizer", "primary"} <= set(mode), sorted(mode)


def test_load_world_model_for_planning(chain):
    exp, _ = chain
    wm, meta = ck.load_world_model(exp / "lrm" / "checkpoints" / "last.ckpt")
    assert wm.kind == meta["kind"] == "ddpwm" and not wm.training
    images = torch.randint(0, 255, (2, 2, 3, 56, 56), dtype=torch.uint8)
    z = wm.encode(images, torch.zeros(2, 2, 2))
    out = wm.rollout(z, torch.zeros(2, 3, 10), hist_actions=torch.zeros(2, 1, 10))
    assert out["visual"].shape == (2, 3, 16, 32) and torch.isfinite(out["visual"]).all()
    naive, meta = ck.load_world_model(exp / "primary" / "checkpoints" / "last.ckpt", attach_encoder=False)
    assert naive.kind == "naive_sparse" and naive.lrm is None
    with pytest.raises(ck.CheckpointError, match="cannot plan"):
        ck.load_world_model(exp / "localizer" / "checkpoints" / "last.ckpt")


def _instantiate_module(compose_train, overrides):
    with pytest.raises(hydra.errors.InstantiationException) as e:
        hydra.utils.instantiate(compose_train(overrides).module)
    assert isinstance(e.value.__cause__, ck.CheckpointError), e.value
    return str(e.value.__cause__)


@pytest.mark.parametrize(
    "override, setting",
    [
        ("data.frameskip=4", "frameskip"),
        ("data.num_hist=1", "num_hist"),
        ("encoder.image_size=28", "image_size"),
        ("encoder.seed=1", "encoder"),
        ("env.action_dim=3", "action_dim"),
        ("model.ddpwm.localizer.depth=2", "model.localizer.depth"),  # the checkpoint names its own model config
    ],
)
def test_incompatible_previous_stage_is_refused(chain, smoke_data_root, tmp_path, override, setting, compose_train,
                                                smoke_overrides):
    exp, _ = chain
    best = ck.best_checkpoint(exp / "localizer" / "checkpoints")
    overrides = smoke_overrides(tmp_path, smoke_data_root, "stage=primary", f"init_from={best}", override)
    msg = _instantiate_module(compose_train, overrides)
    assert setting in msg and "incompatible" in msg, msg


def test_wrong_stage_or_missing_previous_stage_is_refused(chain, smoke_data_root, tmp_path, compose_train,
                                                         smoke_overrides):
    exp, _ = chain
    loc = ck.best_checkpoint(exp / "localizer" / "checkpoints")
    msg = _instantiate_module(compose_train, smoke_overrides(tmp_path, smoke_data_root, "stage=lrm", f"init_from={loc}"))
    assert "stage 'localizer'" in msg and "'primary' is needed" in msg
    msg = _instantiate_module(compose_train, smoke_overrides(tmp_path, smoke_data_root, "stage=primary"))  # fresh experiment
    assert "needs a trained 'localizer' stage" in msg
    bad = tmp_path / "not_a.ckpt"
    bad.write_bytes(b"garbage")
    msg = _instantiate_module(compose_train, smoke_overrides(tmp_path, smoke_data_root, "stage=primary", f"init_from={bad}"))
    assert "not a readable torch file" in msg and str(bad) in msg

"""The model zoo (ddpwm.zoo): an entry made from a tiny trained checkpoint holds weights only, loads with
weights_only=True from its own folder (encoder included) and plans; float16 round-trips; over 5 MB is refused."""

import json
import shutil
from pathlib import Path

import pytest
import torch
from conftest import compose

from ddpwm import checkpoints as ck
from ddpwm import zoo


def _rollout(model, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 255, (3, 1, 3, 56, 56), dtype=torch.uint8, generator=g)
    z = model.encode(images, torch.randn(3, 1, 2, generator=g))
    torch.manual_seed(seed)  # the sparse models' static padding
    return model.rollout(z, torch.randn(3, 2, 10, generator=g))["visual"]


def test_a_zoo_entry_loads_weights_only_from_its_folder_and_plans(smoke_ssl_chain, tmp_path):
    made = zoo.export(smoke_ssl_chain / "lrm", "ddpwm", root=tmp_path / "made")
    assert made == tmp_path / "made" / "wall" / "ddpwm"
    entry = tmp_path / "clone" / "zoo" / "wall" / "ddpwm"  # as on a fresh clone: the folder alone
    shutil.copytree(made, entry)
    assert sorted(p.name for p in entry.iterdir()) == ["config.yaml", "encoder.pt", "metrics.json", "model.ckpt"]
    raw = torch.load(entry / "model.ckpt", weights_only=True)
    assert set(raw) == {"state_dict", "hyper_parameters"}  # no optimizer state, no loops
    assert all(k.startswith("model.") for k in raw["state_dict"])
    hp = raw["hyper_parameters"]
    assert hp["stage"] == "lrm" and hp["encoder"]["ckpt"] == "encoder.pt" and hp["init_from"] is None
    metrics = json.loads((entry / "metrics.json").read_text())
    assert metrics["training"]["finished"]["stage"] == "lrm" and "val/loss" in metrics["training"]["validation"]
    src = ck.read_checkpoint(ck.best_checkpoint(smoke_ssl_chain / "lrm" / "checkpoints"))
    assert metrics["training"]["validation"]["epoch"] == src["epoch"]
    assert metrics["export"]["dtype"] == hp["zoo"]["dtype"] and metrics["export"]["size_mb"] < 5
    assert set(metrics["files"]) == {"config.yaml", "encoder.pt", "model.ckpt"}
    assert zoo.check_entry(entry)["kind"] == "ddpwm"
    import os
    umask = os.umask(0)
    os.umask(umask)
    assert (made.stat().st_mode & 0o777) == 0o777 & ~umask  # a folder like any other, not mkdtemp's private one

    import plan

    cfg = compose("plan", [f"ckpt={entry}", "eval.episodes=1", "eval.step_budget=5", "planner.num_samples=8",
                           "planner.num_elites=2", "planner.iterations=1", "eval.progress=false",
                           "eval.record_videos=0"])
    res = plan.plan(cfg, tmp_path / "plan")  # task and image size from the entry
    assert res["model_kind"] == "ddpwm" and res["episodes"] == 1 and res["data"]["image_size"] == 56
    assert res["encoder_cache_key"] == hp["encoder"]["cache_key"]

    # the encoder is read from the entry: an altered copy there is refused as another encoder
    data = bytearray((entry / "encoder.pt").read_bytes())
    data[-3] ^= 0xFF
    (entry / "encoder.pt").write_bytes(bytes(data))
    with pytest.raises(ck.CheckpointError, match="not the one it was trained on"):
        ck.load_world_model(entry)


def test_float16_round_trip(smoke_ssl_chain, tmp_path):
    src = ck.best_checkpoint(smoke_ssl_chain / "lrm" / "checkpoints")
    original, _ = ck.load_world_model(src)
    half = zoo.export(src, "half", root=tmp_path, dtype="float16")
    full = zoo.export(src, "full", root=tmp_path, dtype="float32")
    auto = zoo.export(src, "auto", root=tmp_path)
    stored = torch.load(half / "model.ckpt", weights_only=True)["state_dict"]
    assert {v.dtype for v in stored.values() if v.is_floating_point()} == {torch.float16}
    m16, meta16 = ck.load_world_model(half)
    m32, _ = ck.load_world_model(full)
    assert meta16["zoo"]["dtype"] == "float16"
    for (name, p), p16, p32 in zip(original.state_dict().items(), m16.state_dict().values(),
                                   m32.state_dict().values()):
        assert p16.dtype == p.dtype  # computed in float32 after loading
        assert torch.equal(p16, p.half().to(p.dtype)), name  # exactly the rounded weights
        assert torch.equal(p32, p), name  # float32: exactly the trained ones
    torch.testing.assert_close(_rollout(m32), _rollout(original), rtol=0, atol=0)
    torch.testing.assert_close(_rollout(m16), _rollout(original), rtol=0, atol=2e-2)
    check = json.loads((half / "metrics.json").read_text())["export"]["fp16_check"]
    assert set(check) >= {"lossless", "elites_same", "best_same", "max_cost_diff", "max_rel_cost_diff"}
    assert json.loads((full / "metrics.json").read_text())["export"]["fp16_check"] is None
    # auto keeps float16 exactly when the check finds it lossless for planning
    auto_meta = json.loads((auto / "metrics.json").read_text())["export"]
    assert auto_meta["dtype"] == ("float16" if auto_meta["fp16_check"]["lossless"] else "float32")
    assert (half / "model.ckpt").stat().st_size < 0.7 * (full / "model.ckpt").stat().st_size


def test_an_entry_over_the_limit_is_refused_and_leaves_nothing(smoke_ssl_chain, tmp_path):
    with pytest.raises(zoo.ZooError, match=r"would be .* MB \(.*model\.ckpt .* MB.*over the 0\.05 MB limit"):
        zoo.export(smoke_ssl_chain / "lrm", "big", root=tmp_path, max_mb=0.05)
    assert list((tmp_path / "wall").iterdir()) == []  # no entry, no temp folder
    with pytest.raises(SystemExit, match="over the 0.05 MB limit"):
        zoo.main(["export", str(smoke_ssl_chain / "lrm"), "--name", "big", "--root", str(tmp_path), "--max-mb", "0.05"])


def test_names_in_use_are_refused_unless_forced_and_each_kind_exports(smoke_ssl_chain, smoke_dense_ckpt, tmp_path):
    naive = zoo.export(smoke_ssl_chain / "primary" / "checkpoints" / "last.ckpt", "wall/naive", root=tmp_path)
    model, meta = ck.load_world_model(naive)
    assert model.kind == "naive_sparse" and not any(".lrm." in k or k.startswith("model.lrm")
                                                    for k in torch.load(naive / "model.ckpt", weights_only=True)["state_dict"])
    with pytest.raises(zoo.ZooError, match="exists"):
        zoo.export(smoke_ssl_chain / "primary", "wall/naive", root=tmp_path)
    zoo.export(smoke_ssl_chain / "primary", "wall/naive", root=tmp_path, force=True, dtype="float32")
    assert json.loads((naive / "metrics.json").read_text())["export"]["dtype"] == "float32"
    assert [p.name for p in (tmp_path / "wall").iterdir()] == ["naive"]  # the old one removed, no leftovers
    dense = zoo.export(smoke_dense_ckpt, "dense", root=tmp_path)  # a seeded random encoder: nothing to copy
    assert not (dense / "encoder.pt").exists() and ck.load_world_model(dense)[0].kind == "dense"
    with pytest.raises(ck.CheckpointError, match="cannot plan"):
        zoo.export(smoke_ssl_chain / "localizer", "loc", root=tmp_path)


COMMITTED = sorted(p.parent for p in (Path(__file__).resolve().parents[2] / "zoo").glob("*/*/model.ckpt"))


@pytest.mark.parametrize("entry", COMMITTED, ids=[f"{p.parent.name}/{p.name}" for p in COMMITTED])
def test_each_committed_entry_loads_weights_only_and_plans_an_episode(entry, tmp_path):
    """What a fresh clone ships: every ``zoo/<task>/<name>`` verifies its files, loads with weights_only and plans
    one episode of its task at its image size (the table rows come from the full command in zoo/README.md)."""
    assert set(torch.load(entry / "model.ckpt", weights_only=True)) == {"state_dict", "hyper_parameters"}
    info = zoo.check_entry(entry)
    import plan

    cfg = compose("plan", [f"ckpt={entry}", "eval.episodes=1", "eval.step_budget=5", "eval.n_exec=1",
                           "planner.num_samples=8", "planner.num_elites=2", "planner.iterations=1",
                           "eval.progress=false", "eval.record_videos=0"])
    res = plan.plan(cfg, tmp_path / "plan")
    assert res["model_kind"] == info["kind"] and res["episodes"] == 1
    assert res["encoder_cache_key"] == ck.read_checkpoint(entry / "model.ckpt")["hyper_parameters"]["encoder"]["cache_key"]


def test_the_training_outcome_is_the_exported_checkpoints_epoch(tmp_path):
    """An entry exported from the best checkpoint, restored before the run's end, carries that epoch's validation,
    not the log's last; a resumed run's repeated epoch counts once (its last row); no match: the last row."""
    run = tmp_path / "run"
    (run / "csv").mkdir(parents=True)
    (run / "csv" / "metrics.csv").write_text(
        "epoch,step,train/loss,val/loss\n0,9,0.9,\n0,10,,0.50\n1,20,,0.40\n1,20,,0.30\n2,30,,0.45\n")
    assert zoo._training_outcome(run, 1)["validation"] == {"epoch": 1.0, "val/loss": 0.30}
    assert zoo._training_outcome(run, None)["validation"] == {"epoch": 2.0, "val/loss": 0.45}
    assert zoo._training_outcome(run, 7)["validation"]["epoch"] == 2.0
    assert "finished" not in zoo._training_outcome(run)

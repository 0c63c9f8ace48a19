"""Each analysis command runs end to end on tiny random-init checkpoints and a tiny Wall dataset and writes its
figure/table into the run folder."""

import json

import numpy as np
import pytest
import torch

from ddpwm.analysis import ablation, bg_pca, cost_landscape, embedding_probe, mask_quality, openloop
from ddpwm.checkpoints import CheckpointError, load_ddpwm_checkpoint
from ddpwm.data.split import split_episodes
from ddpwm.data.windows import validation_windows


def test_validation_windows_are_seeded_and_normalised(tiny_world):
    _, meta = load_ddpwm_checkpoint(tiny_world["ckpt"]["lrm"], need="lrm", attach_encoder=False)
    a = list(validation_windows(tiny_world["data"], meta, 4, 10, seed=3, batch_size=4))
    b = list(validation_windows(tiny_world["data"], meta, 4, 10, seed=3, batch_size=4))
    assert [x["visual"].shape for x in a] == [(4, 4, 3, 56, 56), (4, 4, 3, 56, 56), (2, 4, 3, 56, 56)]
    assert all(torch.equal(x["visual"], y["visual"]) for x, y in zip(a, b))
    _, val = split_episodes(6, 0.1, 42)
    assert set(torch.cat([x["episode"] for x in a]).tolist()) <= set(val.tolist())
    w = a[0]
    assert w["action"].shape == (4, 3, 2)
    # proprio is z-scored with the checkpoint's stats: the Wall dot's position in [0, 64] px -> about [-2, 2]
    assert w["proprio"].abs().max() < 3
    # episodes=(a, b): windows from those episode positions instead of the validation split
    c = list(validation_windows(tiny_world["data"], meta, 4, 10, seed=3, batch_size=4, episodes=(0, 2)))
    assert set(torch.cat([x["episode"] for x in c]).tolist()) <= {0, 1}
    with pytest.raises(ValueError, match=r"episodes=\(3, 9\): expected a range a:b with 0 <= a < b <= 6"):
        next(validation_windows(tiny_world["data"], meta, 4, 10, episodes=(3, 9)))


def test_stage_too_early_is_refused(tiny_world):
    with pytest.raises(CheckpointError, match="stage 'lrm' or later"):
        load_ddpwm_checkpoint(tiny_world["ckpt"]["localizer"], need="lrm")


def test_mask_quality(tiny_world, tmp_path):
    c = tiny_world["ckpt"]
    res = mask_quality.main(["--hp", c["lrm"], "--patch", c["localizer_patch"], "--data", tiny_world["data"],
                             "--out", str(tmp_path), "--samples", "8"])
    for r in res["results"].values():
        assert 0.0 <= r["mask_iou"] <= 1.0 and 0.0 <= r["mask_precision"] <= 1.0 and 0.0 <= r["mask_recall"] <= 1.0
    hp = res["results"]["High-Precision"]
    assert 0 < hp["mean_changed"] < 16  # the fixture's localizer flags some patches, not all
    assert "IoU" in (tmp_path / "mask_quality.md").read_text()
    assert json.loads((tmp_path / "mask_quality.json").read_text())["samples"] == 8
    # the ground truth is the high-precision localizer's sub-patch labels, though the patch-level one comes first
    assert res["results"]["Patch-level"]["trained_labels"]["granularity"] == "patch"
    assert res["ground_truth_labels"] == {"mode": "pixel", "threshold": None, "granularity": "subpatch"}


def test_embedding_probe(tiny_world, tmp_path):
    c = tiny_world["ckpt"]
    out = tmp_path / "probe.json"
    res = embedding_probe.main(["--ckpt", f"ddpwm={c['lrm']}", "--ckpt", f"dense={c['dense']}",
                                "--data", tiny_world["data"], "--samples", "200", "--json", str(out)])
    base = res["baselines"]
    for m in res["models"].values():
        assert len(m["mse_by_rank"]) == len(m["action_embedding_singular_values"]) == 2  # the Wall dot's 2-d action
        # all of the embedding's directions are the whole action, rotated: the same least-squares fit
        assert m["mse_by_rank"][-1] == pytest.approx(base["proprio_and_action"], rel=1e-6, abs=1e-12)
        assert all(len(v) == 2 for v in m["mse_by_rank"])
    # the dot moves by its action: the action explains what the current position alone cannot
    assert sum(base["proprio_and_action"]) < 0.5 * sum(base["proprio_only"])
    assert json.loads(out.read_text())["samples"] == res["samples"] == 200
    assert "leading 1 of the action embedding" in (tmp_path / "probe.md").read_text()
    with pytest.raises(ValueError, match="too few"):
        embedding_probe.probe({"dense": c["dense"]}, tiny_world["data"], samples=8)


def test_openloop(tiny_world, tmp_path):
    c = tiny_world["ckpt"]
    res = openloop.main(["--ckpt", f"dense={c['dense']}", "--ckpt", f"naive_sparse={c['primary']}",
                         "--ckpt", f"ddpwm={c['lrm']}", "--decoder", c["decoder"], "--data", tiny_world["data"],
                         "--out", str(tmp_path), "--samples", "6", "--steps", "3"])
    kinds = {n: r["kind"] for n, r in res["results"].items()}
    assert kinds == {"dense": "dense", "naive_sparse": "naive_sparse", "ddpwm": "ddpwm"}
    for r in res["results"].values():
        assert 0 <= r["error_pixels_mean"] <= 64 * 64
        assert len(r["latent_mse"]) == 3 and all(v > 0 for v in r["latent_mse"])
        assert len(r["latent_mse_stderr"]) == 3 and all(0 < e < v for e, v in zip(r["latent_mse_stderr"],
                                                                                  r["latent_mse"]))
        assert len(r["proprio_mse"]) == 3 and all(v > 0 for v in r["proprio_mse"])
        by_dim = r["proprio_mse_by_dim"]  # (steps, P): its mean over the dims is proprio_mse
        assert len(by_dim) == 3 and all(len(d) == 2 for d in by_dim)
        assert [sum(d) / 2 for d in by_dim] == pytest.approx(r["proprio_mse"], rel=1e-5)
        sv = r["proprio_embedding_singular_values"]
        assert len(sv) == 2 and sv == sorted(sv, reverse=True) and sv[-1] > 0  # the tiny world's 2-d proprio
        sa = r["action_embedding_singular_values"]
        assert len(sa) == 2 and sa == sorted(sa, reverse=True) and sa[-1] > 0  # the tiny world's 2-d action
    # naive sparse copies the background, DDP-WM corrects it: same foreground, so their token errors differ
    assert res["results"]["naive_sparse"]["latent_mse"] != res["results"]["ddpwm"]["latent_mse"]
    assert res["decoder_output_px"] == 64
    assert (tmp_path / "openloop.md").is_file() and res["episodes"] == "validation split"
    part = openloop.main(["--ckpt", f"ddpwm={c['lrm']}", "--data", tiny_world["data"], "--out", str(tmp_path / "p"),
                          "--samples", "6", "--steps", "3", "--episodes", "0:3"])
    assert part["episodes"] == [0, 3] and part["results"]["ddpwm"]["latent_mse"] != res["results"]["ddpwm"]["latent_mse"]
    # without a decoder: the same windows, the same token errors, no pixel figures
    tok = openloop.main(["--ckpt", f"naive_sparse={c['primary']}", "--ckpt", f"ddpwm={c['lrm']}",
                         "--data", tiny_world["data"], "--out", str(tmp_path / "tokens"), "--samples", "6", "--steps", "3"])
    for name in ("naive_sparse", "ddpwm"):
        assert tok["results"][name]["error_pixels_mean"] is None
        assert tok["results"][name]["latent_mse"] == pytest.approx(res["results"][name]["latent_mse"], rel=1e-5)
        assert tok["results"][name]["proprio_mse"] == pytest.approx(res["results"][name]["proprio_mse"], rel=1e-5)
    assert tok["decoder"] is None and tok["decoder_floor"] is None
    assert "token MSE only" in (tmp_path / "tokens" / "openloop.md").read_text()


def test_error_pixels_counts_threshold_exceedances():
    target = torch.zeros(1, 3, 4, 4)
    decoded = target.clone()
    decoded[0, 1, 0, :3] = 0.5  # |error| 0.25 in [0, 1] units on 3 pixels
    assert openloop.error_pixels(decoded, target, 0.1).tolist() == [3]
    assert openloop.error_pixels(decoded, target, 0.3).tolist() == [0]


def test_cost_landscape(tiny_world, tmp_path):
    c = tiny_world["ckpt"]
    res = cost_landscape.main(["--ckpt", f"naive_sparse={c['primary']}", "--ckpt", f"ddpwm={c['lrm']}",
                               "--data", tiny_world["data"], "--out", str(tmp_path), "--windows", "1", "--grid", "5",
                               "--horizon", "2", "--cost-mask"])
    for r in res["models"].values():
        assert np.asarray(r["grid_2d"]).shape == (5, 5)
        assert np.isfinite(np.asarray(r["grid_2d"])).all()
        assert r["summary"]["tv_ratio"] >= 1.0
    for name in ("landscape_1d.png", "landscape_2d.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"


def test_cost_landscape_measures_the_proprio_term_where_the_planner_does(tiny_world, tmp_path):
    c = tiny_world["ckpt"]

    def grid(*extra):
        res = cost_landscape.main(["--ckpt", f"ddpwm={c['lrm']}", "--data", tiny_world["data"], "--out",
                                   str(tmp_path), "--windows", "1", "--grid", "3", "--horizon", "2", *extra])
        assert res["settings"]["proprio_space"] == ("zscore" if "zscore" in extra else "embedding")
        return np.asarray(res["models"]["ddpwm"]["grid_2d"])

    # without the proprio term the two spaces give the same landscape; with it, each its own
    np.testing.assert_allclose(grid("--alpha", "0"), grid("--alpha", "0", "--proprio-space", "zscore"), rtol=1e-6)
    assert not np.allclose(grid("--alpha", "1"), grid("--alpha", "1", "--proprio-space", "zscore"))


def test_roughness_measures():
    assert cost_landscape.tv_ratio(np.array([3.0, 2.0, 1.0, 2.0, 3.0])) == pytest.approx(1.0)
    assert cost_landscape.tv_ratio(np.array([3.0, 1.0, 2.0, 1.0, 3.0])) == pytest.approx(6.0 / 4.0)
    x = np.linspace(-1, 1, 7)
    bowl = x[:, None] ** 2 + x[None] ** 2
    assert cost_landscape.local_minima(bowl) == 1
    egg = np.cos(6 * x)[:, None] + np.cos(6 * x)[None]
    assert cost_landscape.local_minima(egg) > 1


def test_bg_pca(tiny_world, tmp_path):
    res = bg_pca.main(["--ckpt", tiny_world["ckpt"]["lrm"], "--data", tiny_world["data"], "--out", str(tmp_path),
                       "--samples", "8", "--components", "10"])
    assert res["vectors"] > 1 and res["dim"] == 32
    for curve in res["curves"].values():
        assert all(a <= b + 1e-9 for a, b in zip(curve, curve[1:])) and curve[-1] <= 1 + 1e-9
    assert (tmp_path / "bg_pca.png").read_bytes()[:4] == b"\x89PNG"


def test_explained_variance_of_rank_two_data():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(200, 2, generator=g) @ torch.randn(2, 16, generator=g)
    cum = bg_pca.explained_variance(x)
    assert cum[1] == pytest.approx(1.0) and cum[0] < 1.0
    assert bg_pca.components_for(cum, 0.99) <= 2


def test_ablation(tiny_world, tmp_path):
    c = tiny_world["ckpt"]
    res = ablation.main(["--ddpwm", c["lrm"], "--naive", c["primary"], "--out", str(tmp_path), "--episodes", "1",
                         "--step-budget", "2", "--horizon", "2", "--samples", "6", "--elites", "2",
                         "--iterations", "1", "--batch-episodes", "1", "--env-kwargs", '{"image_size": 56}'])
    assert [(r["lrm"], r["cost_mask"]) for r in res["rows"]] == [(True, True), (True, False), (False, True),
                                                                 (False, False)]
    for r in res["rows"]:
        assert 0.0 <= r["metrics"]["success_rate"] <= 1.0 and r["metrics"]["episodes"] == 1
        assert r["settings"]["cost_mask"]["enabled"] == r["cost_mask"]
    assert "cost mask" in (tmp_path / "ablation.md").read_text()


def test_trained_localizer_counts(tiny_world):
    from ddpwm.bench.throughput import k_distribution, localizer_counts

    counts = localizer_counts(tiny_world["ckpt"]["localizer"], tiny_world["data"], samples=8, seed=0)
    assert counts.shape == (8,) and ((counts >= 0) & (counts <= 16)).all() and counts.max() > 0
    assert k_distribution(counts, batch=4, k_min=4)["k_batch"]["p50"] >= 4


def test_bg_pca_of_encoders_without_a_world_model(tiny_world, tmp_path):
    from ddpwm.models.encoders.ssl import SSLEncoderConfig, SSLViT, save_encoder_checkpoint

    ckpt = save_encoder_checkpoint(SSLViT(SSLEncoderConfig(image_size=56, patch_size=14, embed_dim=16, depth=1,
                                                           num_heads=2)), tmp_path / "enc.pt")
    res = bg_pca.main(["--encoder", f"trained={ckpt}", "--encoder", "untrained=random", "--data", tiny_world["data"],
                       "--out", str(tmp_path / "pca"), "--samples", "12", "--frameskip", "2", "--components", "8",
                       "--record", str(tmp_path / "bg_pca.json"), "--record-seed", "3"])
    assert set(res["curves"]) == {"trained", "untrained"} and res["mode"] == "encoder"
    for curve in res["curves"].values():
        assert all(a <= b + 1e-9 for a, b in zip(curve, curve[1:])) and 0 < curve[-1] <= 1 + 1e-9
    assert "components for 90 %" in (tmp_path / "pca" / "bg_pca.md").read_text()
    records = {r["encoder"]: r for r in json.loads((tmp_path / "bg_pca.json").read_text())}
    assert records["trained"]["task"] == "wall" and records["trained"]["seed"] == 3
    assert records["untrained"]["seed"] is None  # an untrained encoder has no pretraining seed
    assert records["trained"]["c90"] <= records["trained"]["c95"] <= records["trained"]["c99"] <= 16
    with pytest.raises(SystemExit):
        bg_pca.main(["--data", tiny_world["data"], "--out", str(tmp_path)])  # neither --ckpt nor --encoder


def test_encoder_updates_keep_only_the_patches_whose_pixels_did_not_change():
    from ddpwm.models.encoders import PixelPatchEncoder
    from ddpwm.models.encoders.ssl import changed_patches

    before = torch.zeros(2, 3, 32, 32, dtype=torch.uint8)
    after = before.clone()
    after[0, :, :8, :8] = 255  # one patch of 16 changes in the first pair, none in the second
    enc = PixelPatchEncoder(32, 8)
    upd = bg_pca.encoder_updates(enc, before, after)
    assert upd.shape == (15 + 16, 192)
    assert int((~changed_patches(before, after, 32, 8, 0.02)).sum()) == 31
    assert torch.all(upd == 0)  # pixel tokens of unchanged patches do not move


def test_named_paths_refuses_an_option_without_name_and_path_or_a_name_twice(capsys):
    import argparse

    from ddpwm.analysis.common import named_paths

    ap = argparse.ArgumentParser()
    assert named_paths(ap, ["a=x/y.ckpt", "b=p=q"]) == {"a": "x/y.ckpt", "b": "p=q"}
    for bad in ("x.ckpt", "=x.ckpt", "a="):
        with pytest.raises(SystemExit):
            named_paths(ap, [bad], "--run")
        assert f"--run expects NAME=PATH, got {bad!r}" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # one name for two paths: the first would be lost
        named_paths(ap, ["a=x.ckpt", "a=y.ckpt"], "--encoder")
    assert "--encoder 'a' given twice" in capsys.readouterr().err


def test_analyses_refuse_checkpoints_of_another_task():
    from ddpwm.analysis.common import same_task

    wall = {"data": {"env_id": "ddpwm/Wall-v0", "frameskip": 5}}
    assert same_task({"a": wall, "b": dict(wall)}, {"a": "a.ckpt", "b": "b.ckpt"}) is wall
    other = {"data": {"env_id": "ddpwm/Wall-v0", "frameskip": 1}}
    with pytest.raises(ValueError, match=r"checkpoint b \(b.ckpt\) is of ddpwm/Wall-v0 / frameskip 1, the first of"):
        same_task({"a": wall, "b": other}, {"a": "a.ckpt", "b": "b.ckpt"})

"""The cost-landscape measurement: hand-made cases for each metric and the command end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from scipy.stats import spearmanr

from ddpwm.analysis import landscape as ls
from ddpwm.conf import config_dir
from ddpwm.models.encoders.ssl import SSLEncoderConfig, SSLViT, save_encoder_checkpoint


def test_rank_correlation_matches_scipy_on_known_numbers():
    cost = np.array([0.1, 0.2, 0.3, 0.5, 0.4])
    dist = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    # ranks (1, 2, 3, 5, 4) vs (1, 2, 3, 4, 5): 1 - 6 * sum d^2 / (n (n^2 - 1)) = 1 - 6 * 2 / 120 = 0.9
    assert ls.rank_correlation(cost, dist) == pytest.approx(0.9)
    rng = np.random.default_rng(0)
    c, d = rng.normal(size=50), rng.normal(size=50)
    assert ls.rank_correlation(c, d) == pytest.approx(spearmanr(c, d).statistic)
    assert np.isnan(ls.rank_correlation(np.ones(5), dist))  # a flat cost carries no ranking


def test_pair_costs_zero_for_identical_tokens_and_mse_otherwise():
    z = torch.randn(3, 4, 5)
    assert np.all(ls.pair_costs(z, z.clone()) == 0)
    other = z + 2.0
    np.testing.assert_allclose(ls.pair_costs(z, other), np.full(3, 4.0), rtol=1e-6)


def test_flat_share_counts_far_pairs_without_a_cost_drop():
    dist = np.array([1.0, 20.0, 30.0, 40.0])
    cost = np.array([1.0, 1.0, 2.0, 3.0])
    closer = np.array([0.5, 1.0, 1.0, 2.999])  # far pairs: drop 0, 50 %, 0.03 %
    assert ls.flat_share(cost, closer, dist, far=10.0, eps=0.01) == pytest.approx(2 / 3)
    assert np.isnan(ls.flat_share(cost, closer, dist, far=100.0, eps=0.01))


def test_change_energy_share():
    z0 = torch.zeros(2, 4, 3)
    z1 = z0.clone()
    z1[0, 1] = 1.0  # all of transition 0's change in patch 1
    z1[1] = 1.0  # transition 1: the same change everywhere
    moved = torch.tensor([[False, True, False, False], [True, False, False, False]])
    share, frac = ls.change_energy_share(z0, z1, moved)
    assert share == pytest.approx((1.0 + 0.25) / 2) and frac == pytest.approx(2 / 8)


def test_same_state_rendered_twice_costs_zero():
    cfg = OmegaConf.load(config_dir() / "env" / "wall.yaml")
    probe = ls.TaskProbe(cfg, image_size=32, seed=0)
    states = probe.sample_states(np.random.default_rng(0), 3)
    frames = probe.render_states(np.concatenate([states, states[:1]]))
    enc = SSLViT(SSLEncoderConfig(image_size=32, patch_size=8, embed_dim=32, depth=1, num_heads=2)).freeze()
    z = ls.encode(enc, frames, batch_size=2)
    assert ls.pair_costs(z[3:], z[:1])[0] == 0.0
    assert ls.pair_costs(z[1:2], z[:1])[0] > 0.0


def test_landscape_command_end_to_end(tmp_path, capsys):
    ckpt = save_encoder_checkpoint(
        SSLViT(SSLEncoderConfig(image_size=32, patch_size=8, embed_dim=32, depth=1, num_heads=2)), tmp_path / "e.pt"
    )
    out = tmp_path / "landscape.json"
    result = ls.main([
        "env=wall", "encoder=ssl", f"ckpt={ckpt}", "encoder.image_size=32", "baselines=[pixels]",
        "pixels.image_size=32", "image_size=32", "num_states=16", "num_pairs=40", "num_probes=8",
        "num_transitions=4", f"output={out}", f"record={tmp_path / 'results' / 'landscape.json'}", "record_seed=2",
        "record_minutes=4.5",
    ])
    saved = json.loads(out.read_text())
    assert saved["env"] == "wall" and set(saved["encoders"]) == {"pixels", "ssl"}  # labelled by the group option
    # the results records: one per encoder, the baselines without seed or pretraining time
    records = {r["encoder"]: r for r in json.loads((tmp_path / "results" / "landscape.json").read_text())}
    ssl_name = result["encoders"]["ssl"]["encoder"]
    assert set(records) == {"pixels", ssl_name}
    assert records[ssl_name]["seed"] == 2 and records[ssl_name]["minutes"] == 4.5
    assert records["pixels"]["seed"] is None and records["pixels"]["minutes"] is None
    assert records[ssl_name]["spearman"] == pytest.approx(result["encoders"]["ssl"]["spearman"])
    assert records[ssl_name]["flat_far"] == pytest.approx(result["encoders"]["ssl"]["flat_share"])
    for row in result["encoders"].values():
        assert row["cost_identical"] == 0.0
        assert -1.0 <= row["spearman"] <= 1.0 and 0.0 <= row["flat_share"] <= 1.0
        assert 0.0 < row["changed_patch_frac"] < 1.0
    # raw pixels change only where the pixels changed (up to changes below the threshold)
    assert result["encoders"]["pixels"]["change_share"] > 0.95
    assert "spearman" in capsys.readouterr().out


def test_baselines_alone_and_the_objective_named_in_the_records(tmp_path):
    # `~encoder`: only the baselines are measured; record_encoder names an encoder whose shape name is shared
    out, rec = tmp_path / "landscape.json", tmp_path / "results.json"
    small = ["env=wall", "image_size=32", "num_states=16", "num_pairs=40", "num_probes=8", "num_transitions=4",
             "pixels.image_size=32", f"output={out}", f"record={rec}"]
    result = ls.main([*small, "~encoder", "baselines=[pixels]", "+tasks.wall.parts={x: [0], y: [1]}"])
    assert set(result["encoders"]) == {"pixels"}
    parts = result["encoders"]["pixels"]["spearman_parts"]  # the cost against each part's distance alone
    assert set(parts) == {"x", "y"} and all(-1.0 <= v <= 1.0 for v in parts.values())
    # each part's own distance against the total's: positive (a part's move moves the whole), below 1 with two
    bound = result["distance"]["parts_spearman"]
    assert set(bound) == {"x", "y"} and all(0.0 < v < 1.0 for v in bound.values())
    ckpt = save_encoder_checkpoint(
        SSLViT(SSLEncoderConfig(image_size=32, patch_size=8, embed_dim=32, depth=1, num_heads=2)), tmp_path / "e.pt"
    )
    ls.main([*small, "encoder=ssl", f"ckpt={ckpt}", "encoder.image_size=32", "baselines=[]", "record_seed=0",
             "record_encoder=ssl-jepa-32px"])
    names = sorted(r["encoder"] for r in json.loads(rec.read_text()))
    assert names == ["pixels", "ssl-jepa-32px"]
    # a pixels variant selected beside the pixels baseline: both measured, the baseline's row left as it was
    pixels_row = next(r for r in json.loads(rec.read_text()) if r["encoder"] == "pixels")
    result = ls.main([*small, "encoder=pixels", "encoder.image_size=32", "encoder.blur_sigma=4", "baselines=[pixels]"])
    assert set(result["encoders"]) == {"pixels", "pixels*"}
    assert result["encoders"]["pixels*"]["encoder"] == "pixels-32px-p8-blur4w1"
    rows = {r["encoder"]: r for r in json.loads(rec.read_text())}
    assert rows["pixels"] == pixels_row and rows["pixels-32px-p8-blur4w1"]["seed"] is None


def test_landscape_on_rope_scores_against_the_chamfer_distance(tmp_path):
    # the deformable tasks: the true distance is env.eval_state's Chamfer distance of the particle sets, and the
    # probe one step closer moves the particles part of the way to the goal's
    out = tmp_path / "rope.json"
    result = ls.main([
        "env=rope", "~encoder", "baselines=[pixels]", "pixels.image_size=32", "image_size=32",
        "num_states=8", "num_pairs=24", "num_probes=6", "num_transitions=2", f"output={out}",
    ])
    assert result["settings"]["task"]["distance"] == "chamfer"
    assert 0.0 < result["distance"]["min"] < result["distance"]["max"]
    px = result["encoders"]["pixels"]
    assert px["cost_identical"] == 0.0 and -1.0 <= px["spearman"] <= 1.0
    # pixels of a moved rope against its goal: farther shapes overlap less, so the ranks agree
    assert px["spearman"] > 0.3
    assert 0.0 <= px["flat_share"] <= 1.0 or np.isnan(px["flat_share"])


def test_the_planning_cost_adds_the_z_scored_proprio(tmp_path, cfg_train):
    """alpha=A stats_data=DIR also scores the oracle planner's cost MSE(z) + A x MSE(proprio): alpha 0 is the visual
    cost itself; a large alpha orders Wall's pairs by the agent's position, which is its proprio."""
    from ddpwm.training.smoke_data import ensure_smoke_dataset

    data = ensure_smoke_dataset(cfg_train()[0])
    small = ["env=wall", "image_size=32", "num_states=16", "num_pairs=40", "num_probes=8", "num_transitions=4",
             "pixels.image_size=32", f"output={tmp_path / 'l.json'}", "~encoder", "baselines=[pixels]"]
    with pytest.raises(ValueError, match="alpha=... needs stats_data=DIR"):
        ls.main([*small, "alpha=1"])
    zero = ls.main([*small, "alpha=0", f"stats_data={data}"])["encoders"]["pixels"]
    assert zero["planning"]["alpha"] == 0.0 and zero["planning"]["spearman"] == zero["spearman"]
    big = ls.main([*small, "alpha=1000", f"stats_data={data}"])["encoders"]["pixels"]
    assert big["planning"]["spearman"] > 0.9 > big["spearman"]
    task = ls.main([*small, "alpha=task", f"stats_data={data}"])["encoders"]["pixels"]
    assert task["planning"]["alpha"] == 1.0  # env.planner.alpha of wall
    assert "planning" not in ls.main(small)["encoders"]["pixels"]

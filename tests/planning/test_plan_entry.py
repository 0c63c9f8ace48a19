"""plan.py end to end on a tiny checkpoint, and its refusals of checkpoints that cannot plan or do not fit."""

import json

import pytest
import torch
from conftest import compose

PLAN_SMALL = ["episodes=2", "step_budget=10", "planner.num_samples=8", "planner.num_elites=2",
              "planner.iterations=1", "env.kwargs.img_size=56", "progress=false", "record_videos=1"]


def run_plan(ckpt, out_dir, extra=()):
    import plan

    cfg = compose("plan", [f"ckpt={ckpt}", "env=wall", *PLAN_SMALL, *extra])
    return plan.plan(cfg, out_dir)


def test_plan_writes_results_and_video(smoke_dense_ckpt, tmp_path):
    res = run_plan(smoke_dense_ckpt, tmp_path)
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["success_rate"] == res["success_rate"] and 0.0 <= saved["success_rate"] <= 1.0
    assert saved["model_kind"] == "dense" and saved["encoder"] == "dinov2-random-init"
    assert saved["settings"]["step_budget_env_steps"] == 10 and saved["settings"]["planner"]["num_samples"] == 8
    assert saved["settings"]["cost_mask"]["enabled"] is True
    assert [e["index"] for e in saved["episodes_detail"]] == [0, 1]
    assert all(e["env_steps"] <= 10 for e in saved["episodes_detail"])
    assert saved["decision_times"] and saved["decision_time_s"] > 0
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 0
    # no temp files left behind by the atomic writes
    assert not [p for p in tmp_path.rglob(".*") if p.is_file()]


def test_plan_rejects_a_checkpoint_that_cannot_plan(smoke_dense_ckpt, tmp_path):
    ckpt = torch.load(smoke_dense_ckpt, map_location="cpu", weights_only=True)
    ckpt["hyper_parameters"]["stage"] = "localizer"
    bad = tmp_path / "localizer.ckpt"
    torch.save(ckpt, bad)
    with pytest.raises(ValueError, match="cannot plan"):
        run_plan(bad, tmp_path / "out")


def test_plan_rejects_another_env_or_action_dim(smoke_dense_ckpt, tmp_path):
    import plan

    cfg = compose("plan", [f"ckpt={smoke_dense_ckpt}", "env=pointmaze", *PLAN_SMALL])
    with pytest.raises(ValueError, match=r"trained on ddpwm/Wall-v0, but env=pointmaze"):
        plan.plan(cfg, tmp_path)
    with pytest.raises(ValueError, match=r"action_dim 10, but wall with its frameskip 5 needs 5 x 3 = 15"):
        run_plan(smoke_dense_ckpt, tmp_path, ["env.action_dim=3"])


def test_video_shows_decoded_imagined_rollout(smoke_dense_ckpt):
    from ddpwm.models.decoder import Decoder, DecoderConfig
    from ddpwm.planning import CEMPlanner, MPCEvaluator
    from ddpwm.planning.evaluate import decoder_fn
    from ddpwm.training.checkpoints import load_world_model

    model, meta = load_world_model(smoke_dense_ckpt)
    torch.manual_seed(0)
    decoder = Decoder(DecoderConfig(in_dim=model.visual_dim, channel=8, res_blocks=1, res_channel=4)).eval()
    ev = MPCEvaluator("wall", CEMPlanner(horizon=5, num_samples=4, num_elites=2, iterations=1), meta["stats"],
                      frameskip=5, episodes=1, step_budget=10, record_videos=1, env_kwargs={"img_size": 56},
                      decoder=decoder_fn(decoder), progress=False)
    frames = ev.run(model)["video_frames"][0]
    assert len(frames) == 11  # the start frame and one per env step
    assert all(f.shape == (56, 3 * 56, 3) for f in frames)  # real | goal | imagined
    assert frames[0][:, 112:].max() == 0 and frames[1][:, 112:].max() > 0  # imagined panel filled once planned


def test_plan_with_the_gradient_planner(smoke_dense_ckpt, tmp_path):
    import plan

    cfg = compose("plan", [f"ckpt={smoke_dense_ckpt}", "env=wall", "planner=gradient", "planner.num_samples=2",
                           "planner.iterations=2", "episodes=1", "step_budget=5", "env.kwargs.img_size=56",
                           "progress=false", "record_videos=0"])
    res = plan.plan(cfg, tmp_path)
    assert res["settings"]["planner"]["type"] == "GradientPlanner"
    assert res["episodes_detail"][0]["env_steps"] == 5

"""plan.py end to end on a tiny checkpoint, and its refusals of checkpoints that cannot plan or do not fit."""

import json

import pytest
import torch
from conftest import compose

PLAN_SMALL = ["episodes=2", "step_budget=10", "planner.num_samples=8", "planner.num_elites=2",
              "planner.iterations=1", "env.kwargs.image_size=56", "progress=false", "record_videos=1"]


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
    from ddpwm.checkpoints import load_world_model
    from ddpwm.models.decoder import Decoder, DecoderConfig
    from ddpwm.planning import CEMPlanner, MPCEvaluator
    from ddpwm.planning.evaluate import decoder_fn

    model, meta = load_world_model(smoke_dense_ckpt)
    torch.manual_seed(0)
    decoder = Decoder(DecoderConfig(in_dim=model.visual_dim, channel=8, res_blocks=1, res_channel=4)).eval()
    ev = MPCEvaluator("wall", CEMPlanner(horizon=5, num_samples=4, num_elites=2, iterations=1), meta["stats"],
                      frameskip=5, episodes=1, step_budget=10, record_videos=1, env_kwargs={"image_size": 56},
                      decoder=decoder_fn(decoder), progress=False)
    frames = ev.run(model)["video_frames"][0]
    assert len(frames) == 11  # the start frame and one per env step
    assert all(f.shape == (56, 3 * 56, 3) for f in frames)  # real | goal | imagined
    assert frames[0][:, 112:].max() == 0 and frames[1][:, 112:].max() > 0  # imagined panel filled once planned


def test_plan_with_the_gradient_planner(smoke_dense_ckpt, tmp_path):
    import plan

    cfg = compose("plan", [f"ckpt={smoke_dense_ckpt}", "env=wall", "planner=gradient", "planner.num_samples=2",
                           "planner.iterations=2", "episodes=1", "step_budget=5", "env.kwargs.image_size=56",
                           "progress=false", "record_videos=0"])
    res = plan.plan(cfg, tmp_path)
    assert res["settings"]["planner"]["type"] == "GradientPlanner"
    assert res["episodes_detail"][0]["env_steps"] == 5


# ---- plan inputs are checked before the checkpoint is read (NEVER_READ does not exist: reaching it fails)
NEVER_READ = "/nonexistent/never_read.ckpt"


def plan_with(env, *extra, ckpt=NEVER_READ, tmp=None):
    import plan

    cfg = compose("plan", [f"ckpt={ckpt}", f"env={env}", "progress=false", "record_videos=0",
                           "env.kwargs.image_size=56", *extra])
    return plan.plan(cfg, tmp)


@pytest.mark.parametrize("setting,value,default", [
    ("episodes", "0", r"env.eval_episodes = 50"), ("episodes", "-3", r"env.eval_episodes = 50"),
    ("episodes", "2.5", r"env.eval_episodes = 50"),
    ("step_budget", "0", r"env.planner.step_budget = 50"), ("step_budget", "-1", r"env.planner.step_budget = 50"),
])
def test_plan_refuses_zero_or_negative_counts(tmp_path, setting, value, default):
    """0 is not "unset": it used to run the task's default (50 episodes / 50 steps) without a word."""
    with pytest.raises(ValueError, match=rf"^{setting}={value} is invalid: {setting} must be an integer >= 1, or null "
                                         rf"for the task's default \({default}\)$"):
        plan_with("wall", f"{setting}={value}", tmp=tmp_path)


def test_null_counts_are_the_tasks_defaults(smoke_dense_ckpt, tmp_path):
    res = plan_with("wall", "episodes=null", "step_budget=null", "env.eval_episodes=1", "env.planner.step_budget=5",
                    "planner.num_samples=4", "planner.num_elites=2", "planner.iterations=1",
                    ckpt=smoke_dense_ckpt, tmp=tmp_path)
    assert res["episodes"] == 1 and res["settings"]["episodes"] == 1
    assert res["settings"]["step_budget_env_steps"] == 5 and res["episodes_detail"][0]["env_steps"] <= 5


def test_plan_refuses_a_dataset_its_task_does_not_use(tmp_path):
    """Wall's goals come from env.sample_start_goal: a dataset= would be ignored, so it is an error instead."""
    with pytest.raises(ValueError, match=r"dataset=/nonexistent was given \(and that path does not exist\), but "
                                         r"env=wall does not use a dataset: its goals come from env.sample_start_goal"):
        plan_with("wall", "dataset=/nonexistent", tmp=tmp_path)
    with pytest.raises(ValueError, match=rf"dataset={tmp_path} was given, but env=pointmaze does not use a dataset"):
        plan_with("pointmaze", f"dataset={tmp_path}", tmp=tmp_path)


def test_plan_refuses_a_goal_dataset_that_is_not_one(tmp_path):
    from ddpwm.data.collect import collect

    with pytest.raises(FileNotFoundError, match=r"dataset=/nonexistent/pusht_val: dataset folder "
                                                r"/nonexistent/pusht_val does not exist"):
        plan_with("pusht", "dataset=/nonexistent/pusht_val", tmp=tmp_path)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match=rf"dataset={empty}: dataset folder {empty} holds no \*.mcap shards"):
        plan_with("pusht", f"dataset={empty}", tmp=tmp_path)
    a_file = tmp_path / "episodes.txt"
    a_file.write_text("x")
    with pytest.raises(NotADirectoryError, match=rf"dataset={a_file}: {a_file} is a file, not a dataset folder"):
        plan_with("pusht", f"dataset={a_file}", tmp=tmp_path)
    wall_data = tmp_path / "wall_data"
    collect(env="wall", episodes=1, output_dir=wall_data, episode_length=5, env_kwargs={"image_size": 16},
            workers=0, seed=0, progress=False)
    with pytest.raises(ValueError, match=rf"dataset={wall_data} holds ddpwm/Wall-v0 episodes, but env=pusht"):
        plan_with("pusht", f"dataset={wall_data}", tmp=tmp_path)


def test_resolve_run_settings_opens_a_goal_dataset_of_the_task(tmp_path):
    from ddpwm.data.collect import collect
    from ddpwm.planning.evaluate import resolve_run_settings

    collect(env="pusht", episodes=1, output_dir=tmp_path, episode_length=5, env_kwargs={"image_size": 16},
            workers=0, seed=0, progress=False)
    env = {"name": "pusht", "id": "ddpwm/PushT-v0", "goal_horizon": 5, "eval_episodes": 50,
           "planner": {"step_budget": 50}}
    run = resolve_run_settings(env, None, 7, str(tmp_path))
    assert (run["episodes"], run["step_budget"], len(run["dataset"])) == (50, 7, 1)
    assert resolve_run_settings(env)["dataset"] is None

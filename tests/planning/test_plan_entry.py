"""plan.py end to end on a tiny checkpoint, and its refusals of checkpoints that cannot plan or do not fit."""

import json

import pytest
import torch
from conftest import compose

PLAN_SMALL = ["eval.episodes=2", "eval.step_budget=10", "planner.num_samples=8", "planner.num_elites=2",
              "planner.iterations=1", "env.kwargs.image_size=56", "eval.progress=false", "eval.record_videos=1"]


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


def test_an_interrupted_plan_resumes_in_its_folder(smoke_dense_ckpt, tmp_path):
    """A second plan.py into the same folder plans only the episodes its progress.json lacks (here: none), and
    another checkpoint there is refused rather than mixed in."""
    first = run_plan(smoke_dense_ckpt, tmp_path, ["eval.record_videos=0"])
    progress = json.loads((tmp_path / "progress.json").read_text())
    assert [e["index"] for e in progress["episodes"]] == [0, 1]
    assert progress["key"]["checkpoint"] == str(smoke_dense_ckpt.resolve())
    again = run_plan(smoke_dense_ckpt, tmp_path, ["eval.record_videos=0"])
    assert again["episodes_detail"] == first["episodes_detail"]
    assert again["decision_times"] == first["decision_times"]  # nothing planned again
    other = tmp_path / "other.ckpt"
    other.write_bytes(smoke_dense_ckpt.read_bytes() + b"\0")  # another file: another sha256
    with pytest.raises(ValueError, match=r"another evaluation: checkpoint: progress.json"):
        run_plan(other, tmp_path, ["eval.record_videos=0"])
    fresh = run_plan(smoke_dense_ckpt, tmp_path, ["eval.record_videos=0", "resume=false"])
    assert fresh["decision_times"] != first["decision_times"]


def test_plan_takes_the_cem_options_and_records_them(smoke_dense_ckpt, tmp_path):
    run_plan(smoke_dense_ckpt, tmp_path, ["planner.return_best=true", "planner.keep_elites=1", "eval.record_videos=0"])
    planner = json.loads((tmp_path / "results.json").read_text())["settings"]["planner"]
    assert planner["return_best"] is True and planner["keep_elites"] == 1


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
    from ddpwm.planning import CEMPlanner, EvalConfig, MPCEvaluator
    from ddpwm.planning.evaluate import decoder_fn

    model, meta = load_world_model(smoke_dense_ckpt)
    torch.manual_seed(0)
    decoder = Decoder(DecoderConfig(in_dim=model.visual_dim, channel=8, res_blocks=1, res_channel=4)).eval()
    settings = EvalConfig.default(episodes=1, step_budget=10, alpha=1.0, record_videos=1, max_rollout_batch=None,
                                  progress=False)
    ev = MPCEvaluator("wall", CEMPlanner(horizon=5, num_samples=4, num_elites=2, iterations=1), meta["stats"], 5,
                      settings, env_kwargs={"image_size": 56}, decoder=decoder_fn(decoder))
    frames = ev.run(model)["video_frames"][0]
    assert len(frames) == 11  # the start frame and one per env step
    assert all(f.shape == (280, 3 * 280, 3) for f in frames)  # real | goal | imagined, 56 px upscaled x 5
    assert frames[0][:, 560:].max() == 0 and frames[1][:, 560:].max() > 0  # imagined panel filled once planned


def test_plan_with_the_gradient_planner(smoke_dense_ckpt, tmp_path):
    import plan

    cfg = compose("plan", [f"ckpt={smoke_dense_ckpt}", "env=wall", "planner=gradient", "planner.num_samples=2",
                           "planner.iterations=2", "eval.episodes=1", "eval.step_budget=5", "env.kwargs.image_size=56",
                           "eval.progress=false", "eval.record_videos=0"])
    res = plan.plan(cfg, tmp_path)
    assert res["settings"]["planner"]["type"] == "GradientPlanner"
    assert res["episodes_detail"][0]["env_steps"] == 5


# ---- plan inputs are checked before the checkpoint is read (NEVER_READ does not exist: reaching it fails)
NEVER_READ = "/nonexistent/never_read.ckpt"


def plan_with(env, *extra, ckpt=NEVER_READ, tmp=None):
    import plan

    cfg = compose("plan", [f"ckpt={ckpt}", f"env={env}", "eval.progress=false", "eval.record_videos=0",
                           "env.kwargs.image_size=56", *extra])
    return plan.plan(cfg, tmp)


@pytest.mark.parametrize("setting,value,default", [
    ("eval.episodes", "0", r"env.eval_episodes = 50"), ("eval.episodes", "-3", r"env.eval_episodes = 50"),
    ("eval.episodes", "2.5", r"env.eval_episodes = 50"),
    ("eval.step_budget", "0", r"env.planner.step_budget = 50"),
    ("eval.step_budget", "-1", r"env.planner.step_budget = 50"),
])
def test_plan_refuses_zero_or_negative_counts(tmp_path, setting, value, default):
    """0 is not "unset": it used to run the task's default (50 episodes / 50 steps) without a word."""
    with pytest.raises(ValueError, match=rf"^{setting}={value} is invalid: {setting} must be an integer >= 1, or null "
                                         rf"for the task's default \({default}\)$"):
        plan_with("wall", f"{setting}={value}", tmp=tmp_path)


def test_null_counts_are_the_tasks_defaults(smoke_dense_ckpt, tmp_path):
    res = plan_with("wall", "eval.episodes=null", "eval.step_budget=null", "env.eval_episodes=1",
                    "env.planner.step_budget=5",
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
    from ddpwm.planning.config import EvalConfig
    from ddpwm.planning.evaluate import resolve_run_settings

    collect(env="pusht", episodes=1, output_dir=tmp_path, episode_length=5, env_kwargs={"image_size": 16},
            workers=0, seed=0, progress=False)
    env = {"name": "pusht", "id": "ddpwm/PushT-v0", "goal_horizon": 5, "eval_episodes": 50,
           "planner": {"step_budget": 50, "alpha": 1.0}}
    settings = EvalConfig.default()
    run = resolve_run_settings(env, settings.replace(step_budget=7), str(tmp_path))
    assert (run["config"].episodes, run["config"].step_budget, len(run["dataset"])) == (50, 7, 1)
    assert resolve_run_settings(env, settings)["dataset"] is None


# ---- the task from the checkpoint, renamed keys, the videos' panels, the command line itself
SMALL_NO_ENV = ["eval.episodes=1", "eval.step_budget=5", "planner.num_samples=4", "planner.num_elites=2",
                "planner.iterations=1", "eval.progress=false"]


def test_plan_without_env_takes_the_task_and_image_size_from_the_checkpoint(smoke_dense_ckpt, tmp_path):
    import plan

    res = plan.plan(compose("plan", [f"ckpt={smoke_dense_ckpt}", "eval.record_videos=0", *SMALL_NO_ENV]),
                    tmp_path / "auto")
    assert res["settings"]["env_id"] == "ddpwm/Wall-v0" and res["settings"]["env_kwargs"]["image_size"] == 56
    # the same run as naming the task and the size by hand: same episodes, same actions
    named = plan.plan(compose("plan", [f"ckpt={smoke_dense_ckpt}", "env=wall", "env.kwargs.image_size=56",
                                       "eval.record_videos=0", *SMALL_NO_ENV]), tmp_path / "named")
    assert res["episodes_detail"] == named["episodes_detail"] and res["settings"] == named["settings"]


def test_plan_refuses_the_old_keys_naming_the_new(smoke_dense_ckpt, tmp_path):
    import plan

    with pytest.raises(ValueError, match=r"history was renamed eval.context_frames \(the observed frames given to "
                                         r"the model at plan time"):
        plan.plan(compose("plan", [f"ckpt={smoke_dense_ckpt}", "+history=2", *SMALL_NO_ENV]), tmp_path)
    with pytest.raises(ValueError, match=r"eval.history was renamed eval.context_frames"):
        plan.plan(compose("plan", [f"ckpt={smoke_dense_ckpt}", "+eval.history=2", *SMALL_NO_ENV]), tmp_path)
    assert plan.renamed(["episodes=50"]) == ("plan.py: episodes is now eval.episodes (the evaluation settings are "
                                             "the eval node, ddpwm/conf/eval/default.yaml)")
    assert "cost_mask.enabled is now eval.cost_mask.enabled" in plan.renamed(["cost_mask.enabled=false"])
    assert plan.renamed(["eval.episodes=50", "env=wall", "hydra.run.dir=x"]) is None


def test_video_panels_are_large_and_the_decoder_adds_the_imagined_frames(smoke_dense_ckpt, smoke_decoder_ckpt,
                                                                         tmp_path):
    import cv2

    res = run_plan(smoke_dense_ckpt, tmp_path, [f"decoder_ckpt={smoke_decoder_ckpt}"])
    assert res["decoder_checkpoint"] == str(smoke_decoder_ckpt) and len(res["videos"]) == 1
    cap = cv2.VideoCapture(res["videos"][0])
    frames = []
    while (got := cap.read())[0]:
        frames.append(got[1])
    cap.release()
    assert len(frames) == 11 and all(f.shape == (280, 3 * 280, 3) for f in frames)  # 56 px panels x 5, 3 panels
    # real | goal | imagined: black before the first plan, the decoded predicted frame from then on
    assert frames[0][:, 560:].mean() < 5 and frames[1][:, 560:].mean() > 20
    without = run_plan(smoke_dense_ckpt, tmp_path / "plain")
    cap = cv2.VideoCapture(without["videos"][0])
    ok, frame = cap.read()
    assert ok and frame.shape == (280, 2 * 280, 3)  # real | goal


def test_plan_command_line_without_env(smoke_dense_ckpt, tmp_path):
    """``python plan.py ckpt=PATH``: no env=, the run folder named after the checkpoint's task; the old
    ``history=`` stops before Hydra with the new name."""
    import os
    import subprocess
    import sys

    from conftest import ROOT

    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, str(ROOT / "plan.py"), f"ckpt={smoke_dense_ckpt}", "eval.record_videos=1", *SMALL_NO_ENV]
    done = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    results = list((tmp_path / "outputs" / "plan" / "wall").glob("*/results.json"))
    assert len(results) == 1 and json.loads(results[0].read_text())["settings"]["env_id"] == "ddpwm/Wall-v0"
    assert list(results[0].parent.glob("videos/*.mp4"))
    old = subprocess.run(cmd[:3] + ["history=2"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert old.returncode != 0 and "history was renamed eval.context_frames" in old.stderr


def test_the_cost_mask_normalisation_reaches_the_planner(smoke_dense_ckpt, tmp_path, monkeypatch):
    """``eval.cost_mask.norm=all`` (Eq. 4 as written) is what the planner's cost uses, and is recorded."""
    from ddpwm.planning import rollout

    seen = []
    real = rollout.goal_cost
    monkeypatch.setattr(rollout, "goal_cost", lambda *a: seen.append(a[-1]) or real(*a))
    run_plan(smoke_dense_ckpt, tmp_path, ["eval.cost_mask.norm=all", "eval.episodes=1"])
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["settings"]["cost_mask"]["norm"] == "all" and seen and set(seen) == {"all"}
    from hydra.errors import InstantiationException

    with pytest.raises((ValueError, InstantiationException), match="eval.cost_mask.norm must be 'all'"):
        run_plan(smoke_dense_ckpt, tmp_path / "bad", ["eval.cost_mask.norm=sum"])


def test_the_proprio_space_reaches_the_planner(smoke_dense_ckpt, tmp_path, monkeypatch):
    """``eval.proprio_space=zscore``: the goal cost sees the z-scored proprio (P dims, not the embedding's Dp), and
    the setting is recorded; another value is refused naming the setting."""
    from ddpwm.planning import rollout

    dims = []
    real = rollout.goal_cost
    monkeypatch.setattr(rollout, "goal_cost", lambda *a: dims.append(a[0]["proprio"].shape[-1]) or real(*a))
    run_plan(smoke_dense_ckpt, tmp_path, ["eval.proprio_space=zscore", "eval.episodes=1"])
    saved = json.loads((tmp_path / "results.json").read_text())
    from ddpwm.checkpoints import load_world_model

    cfg = load_world_model(smoke_dense_ckpt, attach_encoder=False)[0].cfg
    assert cfg.proprio_dim != cfg.proprio_emb_dim
    assert saved["settings"]["proprio_space"] == "zscore" and dims and set(dims) == {cfg.proprio_dim}
    from hydra.errors import InstantiationException

    with pytest.raises((ValueError, InstantiationException), match="eval.proprio_space='raw' is invalid"):
        run_plan(smoke_dense_ckpt, tmp_path / "bad", ["eval.proprio_space=raw"])
    dims.clear()
    run_plan(smoke_dense_ckpt, tmp_path / "dims", ["eval.proprio_space=zscore", "eval.proprio_dims=[1]",
                                                   "eval.episodes=1"])
    saved = json.loads((tmp_path / "dims" / "results.json").read_text())
    assert saved["settings"]["proprio_dims"] == [1] and set(dims) == {1}
    with pytest.raises((ValueError, InstantiationException), match="needs eval.proprio_space=zscore"):
        run_plan(smoke_dense_ckpt, tmp_path / "bad_dims", ["eval.proprio_dims=[0]"])


def test_plan_adds_its_record(smoke_dense_ckpt, tmp_path):
    record = tmp_path / "results" / "planning.json"
    with pytest.raises(ValueError, match="needs record_setting=<name>"):
        run_plan(smoke_dense_ckpt, tmp_path / "refused", [f"record={record}", "record_seed=3"])
    assert not record.exists()
    res = run_plan(smoke_dense_ckpt, tmp_path / "run", [f"record={record}", "record_seed=3", "record_setting=tiny"])
    [row] = json.loads(record.read_text())
    assert row["task"] == "wall" and row["model"] == "dense" and row["seed"] == 3 and row["setting"] == "tiny"
    assert row["episodes"] == len(res["episodes_detail"]) == 2
    assert row["successes"] == sum(e["success"] for e in res["episodes_detail"])
    assert row["decision_s"] == pytest.approx(res["decision_time_s"]) and row["final_distance"] >= 0
    assert row["k"] is None and res["changed_mean"] is None  # a dense model flags no patches
    assert row["variant"] is None
    run_plan(smoke_dense_ckpt, tmp_path / "variant", [f"record={record}", "record_seed=3", "record_setting=tiny",
                                                      "record_variant=lr5e-4", "eval.record_videos=0"])
    rows = json.loads(record.read_text())  # a variant of the model: its own row beside the default's
    assert [r["variant"] for r in rows] == [None, "lr5e-4"] and rows[0] == row


def test_a_sparse_models_record_carries_the_patches_its_localizer_flagged(smoke_ssl_chain, tmp_path):
    record = tmp_path / "planning.json"
    res = run_plan(smoke_ssl_chain / "lrm" / "checkpoints" / "last.ckpt", tmp_path / "run",
                   [f"record={record}", "record_setting=tiny", "eval.record_videos=0"])
    [row] = json.loads(record.read_text())
    assert row["model"] == "ddpwm" and row["seed"] is None
    # every predicted frame of the run: per decision, its episodes x 8 samples x 5 steps (one CEM iteration)
    assert res["predictions"] == sum(d["episodes"] for d in res["decision_times"]) * 8 * 5
    assert row["k"] == pytest.approx(res["changed_mean"]) and 0 <= row["k"] <= 16  # of 4 x 4 patches
    assert row["k"] <= res["k_mean"] and res["k_mean"] >= 4  # k = max(k_min = 4, the batch's most flagged)


def test_goal_horizon_gives_the_checkpoints_task_data_goals(smoke_dense_run, smoke_dense_ckpt, tmp_path):
    """Wall's goals come from env.sample_start_goal; goal_horizon=N replays N model steps of dataset= instead, on
    the env plan.py takes from the checkpoint (no env= needed)."""
    import plan
    from ddpwm.training.smoke_data import ensure_smoke_dataset

    data = ensure_smoke_dataset(smoke_dense_run[0])
    small = [p for p in PLAN_SMALL if not p.startswith("env.")] + ["eval.episodes=1", "eval.record_videos=0"]
    with pytest.raises(ValueError, match="or give goal_horizon=N"):
        plan.plan(compose("plan", [f"ckpt={smoke_dense_ckpt}", f"dataset={data}", *small]), tmp_path / "a")
    res = plan.plan(compose("plan", [f"ckpt={smoke_dense_ckpt}", f"dataset={data}", "goal_horizon=1", *small]),
                    tmp_path / "b")
    saved = json.loads((tmp_path / "b" / "results.json").read_text())
    assert saved["goal_dataset"] == str(data) and res["episodes"] == 1

"""An imported model plans: plan.py runs one Wall episode with each converted checkpoint."""

import json

import pytest



def compose(config_name, overrides):
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    from ddpwm.conf import config_dir

    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        return hydra_compose(config_name=config_name, overrides=overrides)


@pytest.mark.parametrize("which,kind", [("dino_import", "dense"), ("ddp_import", "ddpwm")])
def test_an_imported_model_plans_one_wall_episode(request, tmp_path, which, kind):
    import plan

    imported = request.getfixturevalue(which)
    extra = [f"decoder_ckpt={imported['decoder']}"] if "decoder" in imported else []
    cfg = compose("plan", [f"ckpt={imported['model']}", "env=wall", "eval.episodes=1", "eval.step_budget=10",
                           "planner.num_samples=8", "planner.num_elites=2", "planner.iterations=1",
                           "env.kwargs.image_size=56", "eval.progress=false", "eval.record_videos=1", *extra])
    res = plan.plan(cfg, tmp_path)
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["model_kind"] == kind and saved["encoder"] == "dinov2-random-init"
    assert len(saved["episodes_detail"]) == 1 and 0 < saved["episodes_detail"][0]["env_steps"] <= 10
    assert 0.0 <= res["success_rate"] <= 1.0
    assert list((tmp_path / "videos").glob("*.mp4"))

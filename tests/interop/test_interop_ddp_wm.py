"""Official DDP-WM -> ddpwm: the imported model (the official-compatible variant) reproduces DDP_Predictor's
inference at batch 1 and DDPVWorldModel.rollout (fixtures made by running their code); each option of the
variant is needed."""

import pytest
import torch
from conftest import DDP_CKPT, DDP_ENCODER, TOL, max_err

from ddpwm.interop import ImportRefused, import_checkpoint
from ddpwm.checkpoints import load_world_model

CASES = ("few", "many")  # fewer changed patches than k_min = 32 (noise padding) / more (k = the count)


@pytest.fixture(scope="module")
def ddp(ddp_import):
    return load_world_model(ddp_import["model"])


def _step(model, io, case, h):
    z = model.embed(io[f"{case}_visual"], io[f"{case}_proprio"], io[f"{case}_action"])
    torch.manual_seed(int(io[f"{case}_h{h}_seed"]))  # their padding draw: torch.rand(B, N) of the global RNG
    with torch.no_grad():
        return model.step(z[:, -h:])


def test_import_writes_a_self_describing_ddpwm_checkpoint(ddp_import, ddp):
    model, meta = ddp
    assert ddp_import["kind"] == "ddpwm" and meta["stage"] == "lrm" and "decoder" not in ddp_import
    m = meta["model"]
    assert m["fusion"] == {"heads": 2, "dropout": 0.1, "include_current": False, "head_dim": None, "norm": "post",
                           "temporal_index": "start"}
    assert m["lrm"]["heads"] == 3 and m["lrm"]["residual"] == "fused" and m["lrm"]["key_pos"] is True
    assert m["primary"]["pad_as_foreground"] is True and m["primary"]["k_min"] == 32
    assert m["localizer"]["head_act"] == "relu" and m["localizer"]["head_hidden"] == 16
    assert meta["data"]["num_hist"] == 3 and meta["data"]["env_id"] == "ddpwm/Wall-v0"


def test_tokens_of_their_encoders(ddp, ddp_io):
    model, _ = ddp
    for case in CASES:
        z = model.embed(ddp_io[f"{case}_visual"], ddp_io[f"{case}_proprio"], ddp_io[f"{case}_action"])
        assert max_err(z, ddp_io[f"{case}_tokens"]) <= TOL


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("h", [1, 2, 3])
def test_ddp_predictor_inference_at_batch_1(ddp, ddp_io, case, h):
    model, _ = ddp
    out = _step(model, ddp_io, case, h)
    assert max_err(out["logits"], ddp_io[f"{case}_h{h}_logits"]) <= TOL
    selected = torch.zeros_like(ddp_io[f"{case}_h{h}_mask"])
    selected[0, out["idx"][0]] = True
    assert torch.equal(selected, ddp_io[f"{case}_h{h}_mask"])  # the same k patches (changed + the same padding)
    assert max_err(out["next"], ddp_io[f"{case}_h{h}_out"][:, 0]) <= TOL


def test_the_fixtures_cover_padding_and_a_larger_k(ddp, ddp_io):
    model, _ = ddp
    assert int(ddp_io["few_changed_full_window"]) < 32 < int(ddp_io["many_changed_full_window"])
    assert _step(model, ddp_io, "many", 3)["idx"].shape[1] > 32
    assert _step(model, ddp_io, "few", 3)["idx"].shape[1] == 32


def test_rollout_matches_their_world_model(ddp, ddp_io):
    """From one observed frame the window grows 1 -> 2 -> 3 -> 3 (fusion off, then partial and full history)."""
    model, _ = ddp
    z0 = model.encode_tokens(ddp_io["rollout_visual_in"], ddp_io["rollout_proprio_in"])
    torch.manual_seed(int(ddp_io["rollout_seed"]))
    with torch.no_grad():
        out = model.rollout(z0, ddp_io["rollout_action_in"])
    assert max_err(out["visual"], ddp_io["rollout_visual_out"][:, 1:]) <= TOL
    assert max_err(out["proprio"], ddp_io["rollout_proprio_out"][:, 1:]) <= TOL


@pytest.mark.parametrize("part,key,value", [
    ("localizer", "head_act", "gelu"),
    ("primary", "pad_as_foreground", False),
    ("lrm", "key_pos", False),
    ("lrm", "residual", "current"),
])
def test_each_option_of_the_compatible_variant_is_needed(ddp, ddp_io, part, key, value):
    """ddpwm's own choice in place of the release's changes the prediction (the weights stay the same).
    (fusion.temporal_index is not among them: with num_hist 3 a partial window has one history frame, whose
    temporal embedding shifts all keys alike and cancels in the softmax; it matters from num_hist 4 on.)"""
    from ddpwm.models.presets import build_world_model

    model, meta = ddp
    d = model.cfg.to_dict()
    d[part][key] = value
    other = build_world_model("ddpwm", d).eval()
    other.load_state_dict(model.state_dict(), strict=False)
    errs = [max_err(_step(other, ddp_io, c, 3)["next"], ddp_io[f"{c}_h3_out"][:, 0]) for c in CASES]
    assert max(errs) > 1e-3


def test_refuses_what_cannot_predict_or_does_not_fit(tmp_path):
    payload = torch.load(DDP_CKPT, weights_only=True)
    loc_only = dict(payload, predictor={k: v for k, v in payload["predictor"].items()
                                        if k.startswith(("history_fusion.", "localizer."))})
    path = tmp_path / "checkpoints" / "model_latest.pth"
    path.parent.mkdir()
    torch.save(loc_only, path)
    with pytest.raises(ImportRefused, match=r"'localization' stage checkpoint"):
        import_checkpoint("ddp_wm", path, tmp_path / "x.ckpt", config=False, env="wall", encoder=DDP_ENCODER)
    torch.save(payload["predictor"], path)  # a bare DDP_Predictor state dict: no action/proprio encoders
    with pytest.raises(ImportRefused, match=r"bare DDP_Predictor state dict.*--encoders"):
        import_checkpoint("ddp_wm", path, tmp_path / "x.ckpt", config=False, env="wall", encoder=DDP_ENCODER)
    res = import_checkpoint("ddp_wm", path, tmp_path / "x.ckpt", config=False, env="wall", encoder=DDP_ENCODER,
                            encoders=DDP_CKPT, fusion_heads=2, lrm_heads=3)
    assert res["kind"] == "ddpwm"
    with pytest.raises(ImportRefused, match=r"fusion heads 5 do not divide the token width 24"):
        import_checkpoint("ddp_wm", DDP_CKPT, tmp_path / "y.ckpt", encoder=DDP_ENCODER, fusion_heads=5)


def test_a_primary_stage_file_imports_as_naive_sparse(tmp_path):
    payload = torch.load(DDP_CKPT, weights_only=True)
    payload["predictor"] = {k: v for k, v in payload["predictor"].items() if not k.startswith("lrm.")}
    path = tmp_path / "checkpoints" / "model_latest.pth"
    path.parent.mkdir()
    torch.save(payload, path)
    (tmp_path / "hydra.yaml").write_text((DDP_CKPT.parents[1] / "hydra.yaml").read_text())
    res = import_checkpoint("ddp_wm", path, tmp_path / "x.ckpt", encoder=DDP_ENCODER)
    model, meta = load_world_model(res["model"], attach_encoder=False)
    assert res["kind"] == "naive_sparse" and meta["stage"] == "primary" and model.lrm is None
    assert any("naive sparse" in n for n in res["notes"])


def test_the_analyses_loader_accepts_it(ddp_import, ddp, ddp_io):
    from ddpwm.checkpoints import load_ddpwm_checkpoint

    model, meta = load_ddpwm_checkpoint(ddp_import["model"], need="primary", attach_encoder=False)
    assert meta["stage"] == "lrm" and model.cfg.primary.pad_as_foreground
    out = _step(model, ddp_io, "many", 3)
    assert max_err(out["next"], ddp_io["many_h3_out"][:, 0]) <= 1e-4

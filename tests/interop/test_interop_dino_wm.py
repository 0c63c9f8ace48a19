"""DINO-WM -> ddpwm: the imported dense model and decoder reproduce the reference's outputs (fixtures made by
running their code, tests/interop/fixtures/README.md), and the import refuses what it cannot map."""

import pytest
import torch
from conftest import DINO_CKPT, DINO_ENCODER, TOL, max_err

from ddpwm.interop import ImportRefused, import_checkpoint
from ddpwm.checkpoints import load_decoder, load_world_model


@pytest.fixture(scope="module")
def dense(dino_import):
    return load_world_model(dino_import["model"])


def test_import_writes_a_self_describing_dense_checkpoint(dino_import, dense):
    model, meta = dense
    assert dino_import["kind"] == "dense" and meta["kind"] == "dense" and meta["stage"] == "dense"
    assert meta["data"] == {"env_id": "ddpwm/Wall-v0", "frameskip": 5, "num_hist": 3, "image_size": 56,
                            "action_dim": 10, "env_action_dim": 2, "proprio_dim": 2}
    assert meta["encoder"]["name"] == "dinov2-random-init" and meta["encoder"]["cache_key"]
    assert meta["model"]["heads"] == 2 and meta["model"]["head_dim"] == 8 and meta["model"]["depth"] == 2
    assert meta["model"]["token_feedback"] is True and meta["stats"]["proprio_mean"] == [32.0, 32.0]
    assert meta["interop"]["source"] == "dino_wm" and len(meta["interop"]["sha256"]) == 64
    assert model.encoder is not None  # the encoder named as usual, rebuilt and checked by its cache_key
    _, dmeta = load_decoder(dino_import["decoder"])
    assert dmeta["stage"] == "decoder" and dmeta["encoder"]["cache_key"] == meta["encoder"]["cache_key"]


@pytest.mark.parametrize("T", [1, 2, 3])
def test_vit_predictor_forward_with_frame_causal_mask(dense, dino_io, T):
    model, _ = dense
    x = dino_io[f"vit_in_T{T}"]  # (B, T * N, D) as their predict() gives it
    B, N, D = x.shape[0], model.cfg.num_patches, model.token_dim
    with torch.no_grad():
        y = model(x.view(B, T, N, D)).reshape(B, T * N, D)
    assert max_err(y, dino_io[f"vit_out_T{T}"]) <= TOL


def test_proprio_and_action_encoders(dense, dino_io):
    model, _ = dense
    with torch.no_grad():
        assert max_err(model.proprio_encoder(dino_io["proprio_in"]), dino_io["proprio_out"]) <= TOL
        assert max_err(model.action_encoder(dino_io["action_in"]), dino_io["action_out"]) <= TOL


def test_decoder(dino_import, dino_io):
    decoder, _ = load_decoder(dino_import["decoder"])
    z = dino_io["decoder_in"]  # (b, t, N, Dv) -> their VQVAE gives (b * t, 3, H, W)
    with torch.no_grad():
        img = decoder(z.flatten(0, 1))
    assert max_err(img, dino_io["decoder_out"]) <= TOL


@pytest.mark.parametrize("n_obs", [1, 3])
def test_rollout_matches_their_world_model(dense, dino_io, n_obs):
    """VWorldModel.rollout: predicted frames fed back whole; from 1 frame the window grows to num_hist."""
    model, _ = dense
    k = f"rollout_n{n_obs}"
    act = dino_io[f"{k}_action_in"]  # (B, n_obs + H, A): their act_0 then the future actions
    z0 = model.encode_tokens(dino_io[f"{k}_visual_in"], dino_io[f"{k}_proprio_in"])
    with torch.no_grad():
        out = model.rollout(z0, act[:, n_obs - 1 :], act[:, : n_obs - 1] if n_obs > 1 else None)
    # theirs returns the observed frames, then H + 1 predictions (the last one from the final action)
    assert max_err(out["visual"], dino_io[f"{k}_visual_out"][:, n_obs:]) <= TOL
    assert max_err(out["proprio"], dino_io[f"{k}_proprio_out"][:, n_obs:]) <= TOL


def test_without_token_feedback_the_rollout_differs(dense, dino_io):
    """The option matters: ddpwm's default (mean proprio, re-tiled) is not the reference's rollout."""
    from ddpwm.models.presets import build_world_model

    model, _ = dense
    other = build_world_model("dense", {**model.cfg.to_dict(), "token_feedback": False}).eval()
    other.load_state_dict(model.state_dict(), strict=False)
    k = "rollout_n3"
    act = dino_io[f"{k}_action_in"]
    with torch.no_grad():
        out = other.rollout(other.encode_tokens(dino_io[f"{k}_visual_in"], dino_io[f"{k}_proprio_in"]),
                            act[:, 2:], act[:, :2])
    assert max_err(out["visual"], dino_io[f"{k}_visual_out"][:, 3:]) > 1e-3


def test_pickled_modules_are_read_as_records_without_their_code(dino_import):
    import sys

    from ddpwm.interop.dino_wm import load

    payload = load(DINO_CKPT)
    assert "models" not in sys.modules and "models.vit" not in sys.modules  # their package never imported
    assert payload["predictor"].type_name == "models.vit.ViTPredictor"
    assert payload["predictor_optimizer"].opaque  # accelerate's AcceleratedOptimizer: dropped
    assert set(payload["predictor"].state_dict()) >= {"pos_embedding", "transformer.norm.weight"}


def test_refuses_a_token_layout_ddpwm_does_not_have(tmp_path):
    cfg = tmp_path / "hydra.yaml"
    cfg.write_text("env: {name: wall}\nframeskip: 5\nnum_hist: 3\nconcat_dim: 0\nnum_action_repeat: 7\n")
    with pytest.raises(ImportRefused, match=r"concat_dim=0 .*num_action_repeat=7"):
        import_checkpoint("dino_wm", DINO_CKPT, tmp_path / "x.ckpt", config=cfg, encoder=DINO_ENCODER)
    assert not (tmp_path / "x.ckpt").exists()


def test_refuses_an_encoder_or_task_that_does_not_fit(tmp_path):
    with pytest.raises(ImportRefused, match=r"encoder gives 384-d patch tokens, the model's visual part is 16"):
        import_checkpoint("dino_wm", DINO_CKPT, tmp_path / "x.ckpt",
                          encoder={"pretrained": False, "image_size": 56, "arch": {"num_hidden_layers": 1}})
    with pytest.raises(ImportRefused, match=r"does not fit task pusht: .*proprio encoder takes 2 inputs, pusht's"):
        import_checkpoint("dino_wm", DINO_CKPT, tmp_path / "x.ckpt", env="pusht", encoder=DINO_ENCODER)
    with pytest.raises(ImportRefused, match=r"the task is unknown: give --env"):
        import_checkpoint("dino_wm", DINO_CKPT, tmp_path / "x.ckpt", config=False, encoder=DINO_ENCODER)


def test_without_a_run_config_the_flags_give_the_task(tmp_path):
    res = import_checkpoint("dino_wm", DINO_CKPT, tmp_path / "x.ckpt", config=False, env="wall",
                            encoder=DINO_ENCODER)
    _, meta = load_world_model(res["model"], attach_encoder=False)
    assert meta["data"]["frameskip"] == 5 and meta["data"]["num_hist"] == 3  # from the action encoder / mask
    assert meta["stats"] is None  # loads, but plan.py refuses it without --stats


def test_the_command_line(tmp_path, stats_file, capsys):
    from ddpwm.interop.__main__ import main

    out = tmp_path / "w.ckpt"
    res = main(["--from", "dino_wm", "--ckpt", str(DINO_CKPT), "--out", str(out), "--stats", str(stats_file),
                "--encoder", "pretrained=false", "image_size=56",
                "arch={hidden_size: 16, num_hidden_layers: 1, num_attention_heads: 2, mlp_ratio: 2}"])
    assert out.is_file() and (tmp_path / "w.decoder.ckpt").is_file() and res["kind"] == "dense"
    with pytest.raises(SystemExit) as e:
        main(["--from", "dino_wm", "--ckpt", str(DINO_CKPT), "--out", str(out), "--env", "pusht",
              "--encoder", "pretrained=false", "image_size=56",
              "arch={hidden_size: 16, num_hidden_layers: 1, num_attention_heads: 2, mlp_ratio: 2}"])
    assert e.value.code == 2 and "refused: " in capsys.readouterr().err

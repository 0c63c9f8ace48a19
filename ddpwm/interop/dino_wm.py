"""DINO-WM checkpoints (github.com/gaoyuezhou/dino_wm) -> the ddpwm dense model and decoder.

Their ``train.py`` saves ``checkpoints/model_latest.pth`` = ``{"epoch", "predictor": ViTPredictor,
"predictor_optimizer", "decoder": VQVAE, "decoder_optimizer", "action_encoder", "proprio_encoder":
ProprioceptiveEmbedding}`` as pickled modules (read here by :mod:`ddpwm.interop.safe_load`, without their code and
without running anything from the file); the same entries as state dicts are read too.

Mapping (exact, checked by ``tests/interop`` against their code):
- ``ViTPredictor`` (pre-LN ViT, frame-causal block mask, learned position embedding over frames x patches,
  final LN) -> ``DenseWM``: ``pos_embedding[0]`` -> ``pos``; per layer ``norm, to_qkv (no bias), to_out.0`` ->
  ``ln1, attn.qkv (bias 0), attn.proj``, ``net.0, net.1, net.4`` -> ``ln2, mlp.fc1, mlp.fc2``; heads and head
  width from the pickled ``Attention`` (``heads``, ``scale``); the pickled mask is checked to be the frame-causal
  one of (frames, patches).
- ``ProprioceptiveEmbedding`` (``Conv1d(in, emb, k=1)``) -> ``StepEmbedding`` (Linear).
- ``VQVAE(quantize=False)`` (``upsample_b`` then ``dec``, each conv + res blocks + two x2 transposed convs) ->
  ``Decoder`` with 2 stages (``blocks.*`` -> ``stages.{0,1}.body.*``, res block ``conv.1 / conv.3`` -> ``conv1 /
  conv2``); the quantiser's buffers are unused with quantize off and dropped.
- Token layout ``[visual | proprio | action]`` with ``concat_dim=1``, ``num_*_repeat=1`` (their defaults).
- Rollout: ``token_feedback=True`` (predicted frames fed back whole, proprio read from patch 0), as their
  ``VWorldModel.rollout`` / ``separate_emb``.

Refused (with the reason): ``concat_dim=0`` (proprio/action as extra tokens), repeats > 1, a tubelet size > 1,
a quantising decoder, other decoder or predictor classes, a pickled encoder (fine-tuned DINOv2).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from ddpwm.interop.common import (
    Imported,
    ImportRefused,
    cfg_get,
    prefixed,
    step_embedding,
    take,
    vit_weights,
)
from ddpwm.interop.safe_load import Captured, load_reference_file

#: the module classes of a DINO-WM checkpoint (their ``models/`` package), read as records
DINO_WM_CLASSES = frozenset({
    "models.vit.ViTPredictor", "models.vit.Transformer", "models.vit.Attention", "models.vit.FeedForward",
    "models.proprio.ProprioceptiveEmbedding", "models.vqvae.VQVAE", "models.vqvae.Quantize",
    "models.vqvae.Decoder", "models.vqvae.ResBlock",
})
#: every record type a ViTPredictor may contain
_VIT_PARTS = {"models.vit.ViTPredictor", "models.vit.Transformer", "models.vit.Attention", "models.vit.FeedForward",
              "torch.nn.modules.container.ModuleList", "torch.nn.modules.container.Sequential",
              "torch.nn.modules.normalization.LayerNorm", "torch.nn.modules.linear.Linear",
              "torch.nn.modules.linear.Identity", "torch.nn.modules.activation.Softmax",
              "torch.nn.modules.activation.GELU", "torch.nn.modules.dropout.Dropout"}
_DECODER_PARTS = {"models.vqvae.VQVAE", "models.vqvae.Quantize", "models.vqvae.Decoder", "models.vqvae.ResBlock",
                  "torch.nn.modules.container.Sequential", "torch.nn.modules.conv.Conv2d",
                  "torch.nn.modules.conv.ConvTranspose2d", "torch.nn.modules.activation.ReLU"}


def load(path: str | Path, what: str = "DINO-WM checkpoint") -> Any:
    """Read a DINO-WM file (pickled modules or state dicts) without running anything from it."""
    return load_reference_file(path, DINO_WM_CLASSES, what=what)


def _check_parts(rec: Captured, allowed: set, what: str) -> None:
    bad = sorted({r.type_name for _, r in rec.walk() if r.type_name not in allowed})
    if bad:
        raise ImportRefused(f"the {what} contains modules the importer does not know: {bad}")


def _module_state(obj: Any, cls: str, what: str) -> tuple[dict[str, torch.Tensor], Captured | None]:
    if isinstance(obj, Captured):
        if obj.type_name != cls:
            raise ImportRefused(f"the {what} is a {obj.type_name}, expected {cls}")
        return obj.state_dict(), obj
    if isinstance(obj, dict) and obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        return dict(obj), None
    raise ImportRefused(f"the {what} is neither a pickled {cls} nor a state dict (got {type(obj).__name__})")


def frame_causal(num_frames: int, num_patches: int) -> torch.Tensor:
    from ddpwm.models.dense import frame_causal_mask

    return frame_causal_mask(num_frames, num_patches).float()


def convert_predictor(payload: dict, run_cfg: dict, visual_dim: int | None) -> Imported:
    """The ViTPredictor and the two step encoders of a checkpoint dict -> ``Imported`` (a dense model)."""
    from ddpwm.models.dense import DenseConfig

    notes: list[str] = []
    for key in ("predictor", "action_encoder", "proprio_encoder"):
        if key not in payload:
            raise ImportRefused(f"the checkpoint has no {key!r} entry (keys {sorted(payload)}); a DINO-WM"
                                f" model_latest.pth of a run with a predictor is needed")
    if "encoder" in payload:
        raise ImportRefused("the checkpoint holds a trained encoder (train_encoder=True); only frozen DINOv2 "
                            "encoders are supported")
    problems = []
    if cfg_get(run_cfg, "concat_dim", 1) != 1:
        problems.append("concat_dim=0 (proprio and action as two extra tokens; ddpwm tiles them onto every patch)")
    for k in ("num_action_repeat", "num_proprio_repeat"):
        if cfg_get(run_cfg, k, 1) != 1:
            problems.append(f"{k}={cfg_get(run_cfg, k)} (ddpwm tiles each embedding once)")
    if problems:
        raise ImportRefused("the run's token layout differs from ddpwm's: " + "; ".join(problems))

    sd, rec = _module_state(payload["predictor"], "models.vit.ViTPredictor", "predictor")
    used: set = set()
    pos = take(sd, used, "pos_embedding")  # (1, frames x patches, D)
    body, size = vit_weights(sd, "", used)
    left = sorted(set(sd) - used)
    if left:
        raise ImportRefused(f"the predictor has weights the importer does not map: {left[:8]}")
    D, L = pos.shape[2], pos.shape[1]
    if rec is not None:
        _check_parts(rec, _VIT_PARTS, "predictor")
        attn = rec.child("transformer", "layers", "0", "0")
        heads = int(attn.attr("heads"))
        dim_head = int(round(float(attn.attr("scale")) ** -2))
        mask = attn.attr("bias", None)
    else:
        heads = int(cfg_get(run_cfg, "predictor.heads", 16))
        dim_head = int(cfg_get(run_cfg, "predictor.dim_head", 64))
        mask = None
        notes.append(f"predictor from a state dict: heads {heads} x {dim_head} from the run config/defaults")
    if heads * dim_head != size["inner"]:
        raise ImportRefused(f"the predictor's attention is {size['inner']} wide, not heads {heads} x {dim_head}")

    # frames and patches: from the pickled mask (its block size), else the run config's image size
    if isinstance(mask, torch.Tensor):
        m = mask.detach().float().reshape(mask.shape[-2], mask.shape[-1])
        N = int(m[0].sum())
        if N <= 0 or L % N:
            raise ImportRefused(f"the predictor's attention mask {tuple(mask.shape)} is not a frame-causal block mask")
        F = L // N
        if m.shape != (L, L) or not torch.equal(m, frame_causal(F, N)):
            raise ImportRefused("the predictor's attention mask is not the frame-causal block mask of "
                                f"{F} frames x {N} patches")
        notes.append(f"frame-causal mask checked: {F} frames x {N} patches")
    else:
        img = cfg_get(run_cfg, "img_size")
        nh = cfg_get(run_cfg, "num_hist")
        if img is not None:
            N = (int(img) // 16) ** 2  # their decoder scale 16 -> the patch grid
        elif nh is not None:
            N = L // int(nh)
        else:
            raise ImportRefused("frames and patches of the predictor are unknown: give the run config (hydra.yaml)")
        if L % N:
            raise ImportRefused(f"position embedding of {L} tokens is not frames x {N} patches")
        F = L // N

    a_sd, a_rec = _module_state(payload["action_encoder"], "models.proprio.ProprioceptiveEmbedding", "action encoder")
    p_sd, p_rec = _module_state(payload["proprio_encoder"], "models.proprio.ProprioceptiveEmbedding",
                                "proprio encoder")
    a_w, a_in, ae = step_embedding(a_sd, "action encoder")
    p_w, p_in, pe = step_embedding(p_sd, "proprio encoder")
    Dv = D - pe - ae
    if visual_dim is not None and Dv != visual_dim:
        raise ImportRefused(f"the predictor's tokens are {D} wide = {Dv} visual + {pe} proprio + {ae} action, but the "
                            f"encoder gives {visual_dim}-d tokens (or the run used num_*_repeat > 1 / concat_dim=0)")
    cfg = DenseConfig(num_patches=N, visual_dim=Dv, proprio_dim=p_in, action_dim=a_in, proprio_emb_dim=pe,
                      action_emb_dim=ae, num_hist=F, depth=size["depth"], heads=heads, head_dim=dim_head,
                      mlp_dim=size["mlp"], dropout=float(cfg_get(run_cfg, "predictor.dropout", 0.1)),
                      token_feedback=True)
    state = {"pos": pos[0], **prefixed("vit.", body), **prefixed("action_encoder.", a_w),
             **prefixed("proprio_encoder.", p_w)}
    notes += ["ViT qkv has no bias in DINO-WM: ours is set to 0",
              "token_feedback: rollouts feed predicted frames back whole and read proprio from patch 0, as "
              "VWorldModel.rollout / separate_emb"]
    return Imported(kind="dense", config=cfg, state=state, proprio_dim=p_in, action_dim=a_in, num_hist=F,
                    notes=notes)


def convert_decoder(obj: Any) -> tuple[Any, dict[str, torch.Tensor]]:
    """A DINO-WM ``VQVAE`` (quantize off) -> (``DecoderConfig``, ``Decoder`` state dict)."""
    from ddpwm.models.decoder import DecoderConfig

    if isinstance(obj, dict) and "decoder" in obj and not all(isinstance(v, torch.Tensor) for v in obj.values()):
        obj = obj["decoder"]
    if isinstance(obj, Captured) and obj.type_name != "models.vqvae.VQVAE":
        raise ImportRefused(f"the decoder is a {obj.type_name}; only models.vqvae.VQVAE is supported")
    sd, rec = _module_state(obj, "models.vqvae.VQVAE", "decoder")
    if rec is not None:
        _check_parts(rec, _DECODER_PARTS, "decoder")
        if rec.attr("quantize", False):
            raise ImportRefused("the decoder quantises (VQVAE quantize=True); ddpwm's decoder has no codebook")
    used = {k for k in sd if k.startswith("quantize_b.")}
    out: dict[str, torch.Tensor] = {}
    sizes = []
    for s, name in enumerate(("upsample_b", "dec")):
        b = f"{name}.blocks."
        n_res = 0
        while f"{b}{1 + n_res}.conv.1.weight" in sd:
            n_res += 1
        o = f"stages.{s}.body."
        out[o + "0.weight"], out[o + "0.bias"] = take(sd, used, b + "0.weight"), take(sd, used, b + "0.bias")
        for i in range(1, n_res + 1):
            for src, dst in (("conv.1", "conv1"), ("conv.3", "conv2")):
                for t in ("weight", "bias"):
                    out[f"{o}{i}.{dst}.{t}"] = take(sd, used, f"{b}{i}.{src}.{t}")
        for i in (n_res + 2, n_res + 4):
            for t in ("weight", "bias"):
                out[f"{o}{i}.{t}"] = take(sd, used, f"{b}{i}.{t}")
        conv0 = out[o + "0.weight"]
        res_ch = out[f"{o}1.conv1.weight"].shape[0] if n_res else 1
        sizes.append((conv0.shape[1], conv0.shape[0], n_res, res_ch, out[f"{o}{n_res + 4}.weight"].shape[1]))
    left = sorted(set(sd) - used)
    if left:
        raise ImportRefused(f"the decoder has weights the importer does not map: {left[:8]}")
    (in0, ch0, nr0, rc0, out0), (in1, ch1, nr1, rc1, out1) = sizes
    if not (in0 == in1 == out0 and ch0 == ch1 and nr0 == nr1 and rc0 == rc1 and out1 == 3):
        raise ImportRefused(f"the decoder's two stages differ in shape ({sizes}); expected VQVAE(emb_dim -> 3)")
    return DecoderConfig(in_dim=in0, channel=ch0, res_blocks=nr0, res_channel=rc0, stages=2), out

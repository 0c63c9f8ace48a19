"""The frozen DINOv2 observation encoder (kind ``dinov2``): images -> patch tokens (B, N, D).

The default encoder: DINOv2 ViT-S/14 through ``transformers.Dinov2Model`` (timm cannot be used with this project's
CPU torch). Images are resized to ``image_size`` (196 px -> 14 x 14 = 196 patches, as DINO-WM) and normalised with
DINO-WM's (0.5, 0.5) by default; the output is the final-LayerNorm patch tokens without CLS
(DINOv2's ``x_norm_patchtokens``).

Weights (``weights``): a hub id (``facebook/dinov2-small``, read from the local HF cache only unless
``allow_download``), a local HF-format folder (``save_pretrained``), or the official ``dinov2_vits14_pretrain.pth``
state dict, whose keys are mapped to the HF names. ``pretrained=false`` builds the same architecture with seeded
random weights, named "dinov2-random-init" everywhere (``arch`` may shrink it for tests and smoke runs): the
stand-in where the pretrained weights are not available (``ddpwm/conf/encoder/random.yaml``).
"""

from __future__ import annotations

import dataclasses
import os
import re
from dataclasses import dataclass, field

import torch

from ddpwm.models.encoders.base import ObservationEncoder, register_encoder
from ddpwm.utils.io import safe_torch_load

OFFICIAL_VITS14_URL = "https://dl.fbaipublicfiles.com/dinov2/dinov2_vits14/dinov2_vits14_pretrain.pth"
#: what ``encoder.weights=*.pth`` is, in the messages about a bad file
WEIGHTS_WHAT = "DINOv2 weights (encoder.weights=)"
HOW_TO_PROVIDE = (
    "Provide DINOv2 weights in one of these ways: (1) encoder.weights=/path/to/dinov2_vits14_pretrain.pth "
    f"(the official state dict, {OFFICIAL_VITS14_URL}); (2) encoder.weights=/path/to/folder holding an HF "
    "save_pretrained copy of facebook/dinov2-small (config.json + model.safetensors); (3) a hub id already in the "
    "local HF cache (HF_HOME), or encoder.allow_download=true on a machine with internet; or (4) "
    "encoder.pretrained=false for seeded random weights (named dinov2-random-init in every result)."
)


@dataclass
class DinoV2Config:
    kind: str = "dinov2"
    weights: str = "facebook/dinov2-small"  # hub id | local HF folder | official .pth state dict
    pretrained: bool = True
    image_size: int = 196
    normalize: str = "dino_wm"
    dtype: str = "float32"  # "bfloat16": autocast (about 3x faster on CPU)
    seed: int = 0  # for pretrained=false
    allow_download: bool = False
    arch: dict = field(default_factory=dict)  # Dinov2Config overrides for pretrained=false (e.g. tiny test models)


# ViT-S/14 as released (dinov2_vits14): 12 layers, 6 heads of 64, MLP ratio 4, layer scale, 518 px pos-emb.
VITS14_ARCH = dict(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, mlp_ratio=4, patch_size=14,
                   image_size=518, layerscale_value=1.0, layer_norm_eps=1e-6)


def _hf_attention_names(model) -> tuple[str, str, str, str]:
    """The q/k/v/out projection names of the installed transformers' Dinov2 attention (they changed in v5)."""
    keys = model.state_dict().keys()
    if "encoder.layer.0.attention.q_proj.weight" in keys:
        return "attention.q_proj", "attention.k_proj", "attention.v_proj", "attention.o_proj"
    return ("attention.attention.query", "attention.attention.key", "attention.attention.value",
            "attention.output.dense")


_BLOCK = re.compile(r"^blocks\.(?:\d+\.)?(\d+)\.(.+)$")  # blocks.{i}. or chunked blocks.{c}.{i}.
_SIMPLE = {
    "cls_token": "embeddings.cls_token",
    "mask_token": "embeddings.mask_token",
    "pos_embed": "embeddings.position_embeddings",
    "patch_embed.proj.weight": "embeddings.patch_embeddings.projection.weight",
    "patch_embed.proj.bias": "embeddings.patch_embeddings.projection.bias",
    "norm.weight": "layernorm.weight",
    "norm.bias": "layernorm.bias",
}
_BLOCK_SIMPLE = {  # official block suffix -> HF layer suffix (attention handled apart)
    "norm1.weight": "norm1.weight", "norm1.bias": "norm1.bias",
    "norm2.weight": "norm2.weight", "norm2.bias": "norm2.bias",
    "ls1.gamma": "layer_scale1.lambda1", "ls2.gamma": "layer_scale2.lambda1",
    "mlp.fc1.weight": "mlp.fc1.weight", "mlp.fc1.bias": "mlp.fc1.bias",
    "mlp.fc2.weight": "mlp.fc2.weight", "mlp.fc2.bias": "mlp.fc2.bias",
}


def official_to_hf_state_dict(sd: dict, model) -> dict:
    """Map an official DINOv2 state dict (``blocks.i.attn.qkv`` ...) to the HF names of ``model``."""
    q, k, v, o = _hf_attention_names(model)
    out = {}
    for name, t in sd.items():
        if name in _SIMPLE:
            out[_SIMPLE[name]] = t
            continue
        m = _BLOCK.match(name)
        if m is None:
            raise KeyError(f"unexpected key {name!r} in the official DINOv2 state dict (register tokens and "
                           "SwiGLU models are not supported)")
        i, rest = m.groups()
        pre = f"encoder.layer.{i}."
        if rest in _BLOCK_SIMPLE:
            out[pre + _BLOCK_SIMPLE[rest]] = t
        elif rest.startswith("attn.qkv."):
            kind = rest.rsplit(".", 1)[1]  # weight | bias
            for dst, part in zip((q, k, v), t.chunk(3, dim=0)):
                out[f"{pre}{dst}.{kind}"] = part
        elif rest.startswith("attn.proj."):
            out[f"{pre}{o}.{rest.rsplit('.', 1)[1]}"] = t
        else:
            raise KeyError(f"unexpected key {name!r} in the official DINOv2 state dict")
    return out


def hf_to_official_state_dict(model) -> dict:
    """Inverse of ``official_to_hf_state_dict``: an HF Dinov2Model's weights under the official names."""
    q, k, v, o = _hf_attention_names(model)
    sd = model.state_dict()
    inv_simple = {b: a for a, b in _SIMPLE.items()}
    inv_block = {b: a for a, b in _BLOCK_SIMPLE.items()}
    out = {}
    for name, t in sd.items():
        if name in inv_simple:
            out[inv_simple[name]] = t
            continue
        i, rest = re.match(r"^encoder\.layer\.(\d+)\.(.+)$", name).groups()
        if rest in inv_block:
            out[f"blocks.{i}.{inv_block[rest]}"] = t
        elif rest.startswith(q + "."):
            kind = rest.rsplit(".", 1)[1]
            parts = [sd[f"encoder.layer.{i}.{p}.{kind}"] for p in (q, k, v)]
            out[f"blocks.{i}.attn.qkv.{kind}"] = torch.cat(parts, dim=0)
        elif rest.startswith(o + "."):
            out[f"blocks.{i}.attn.proj.{rest.rsplit('.', 1)[1]}"] = t
    return out


def _arch_from_official(sd: dict) -> dict:
    """Architecture of an official ViT state dict from its shapes (DINOv2 heads are always 64 wide)."""
    hidden = sd["cls_token"].shape[-1]
    patch = sd["patch_embed.proj.weight"].shape[-1]
    layers = 1 + max(int(_BLOCK.match(k).group(1)) for k in sd if _BLOCK.match(k))
    grid = int(round((sd["pos_embed"].shape[1] - 1) ** 0.5))
    mlp = sd[next(k for k in sd if k.endswith("0.mlp.fc1.weight"))].shape[0]
    return dict(hidden_size=hidden, num_hidden_layers=layers, num_attention_heads=max(1, hidden // 64),
                mlp_ratio=mlp // hidden, patch_size=patch, image_size=grid * patch, layerscale_value=1.0,
                layer_norm_eps=1e-6)


def _looks_like_path(s: str) -> bool:
    """Hub ids look like ``org/name``; anything else with a path shape is taken as a (missing) path."""
    return s.endswith((".pth", ".pt", ".bin", ".safetensors")) or s.startswith((".", "/", "~")) or s.count("/") > 1


def load_dinov2(cfg: DinoV2Config):
    """The HF Dinov2Model for ``cfg`` and its name; fails fast with how to provide missing weights."""
    from transformers import Dinov2Config as HFConfig
    from transformers import Dinov2Model

    if not cfg.pretrained:
        hf_cfg = HFConfig(**{**VITS14_ARCH, **cfg.arch})
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            model = Dinov2Model(hf_cfg)
        return model, "dinov2-random-init"
    w = os.path.expanduser(cfg.weights)
    if w.endswith((".pth", ".pt")):
        if not os.path.isfile(w):
            raise FileNotFoundError(f"encoder.weights={cfg.weights!r}: file not found. {HOW_TO_PROVIDE}")
        # an untrusted file: refused unless it is plain tensors (a pickle that would run code is never executed)
        sd = safe_torch_load(w, what=WEIGHTS_WHAT)
        sd = sd.get("model", sd) if isinstance(sd, dict) else sd
        if not isinstance(sd, dict) or not {"cls_token", "pos_embed", "patch_embed.proj.weight"} <= set(sd):
            got = sorted(sd)[:5] if isinstance(sd, dict) else type(sd).__name__
            raise ValueError(f"{WEIGHTS_WHAT} {w} is a torch file but not an official DINOv2 ViT state dict "
                             f"(no cls_token / pos_embed / patch_embed.proj.weight; got {got}). {HOW_TO_PROVIDE}")
        model = Dinov2Model(HFConfig(**_arch_from_official(sd)))
        model.load_state_dict(official_to_hf_state_dict(sd, model), strict=True)
        return model, f"dinov2-official-{os.path.basename(w).rsplit('.', 1)[0]}"
    if os.path.isdir(w):
        try:
            model = Dinov2Model.from_pretrained(w, local_files_only=True)
        except (OSError, ValueError) as e:
            raise FileNotFoundError(f"encoder.weights={cfg.weights!r} is not a loadable HF folder ({e}). "
                                    f"{HOW_TO_PROVIDE}") from e
        return model, f"dinov2-local-{os.path.basename(w.rstrip('/'))}"
    if _looks_like_path(cfg.weights):
        raise FileNotFoundError(f"encoder.weights={cfg.weights!r}: no such file or folder. {HOW_TO_PROVIDE}")
    offline = os.environ.get("HF_HUB_OFFLINE", "0") not in ("0", "", "false", "False")
    try:
        model = Dinov2Model.from_pretrained(cfg.weights, local_files_only=not cfg.allow_download or offline)
    except (OSError, ValueError) as e:
        raise FileNotFoundError(f"encoder.weights={cfg.weights!r}: not in the local HF cache and the hub is not "
                                f"reachable here (offline). {HOW_TO_PROVIDE}") from e
    return model, cfg.weights.replace("/", "-")


class DinoV2Encoder(ObservationEncoder):
    """Frozen DINOv2 returning its final-LayerNorm patch tokens (B, N, hidden) without CLS."""

    def __init__(self, cfg: DinoV2Config):
        model, name = load_dinov2(cfg)
        hc = model.config
        super().__init__(cfg.image_size, hc.patch_size, hc.hidden_size, cfg.normalize, cfg.dtype)
        self.cfg, self.name = cfg, name
        self.model = model
        self.freeze()

    def features(self, x: torch.Tensor) -> torch.Tensor:
        h = self.model(pixel_values=x).last_hidden_state  # (B, 1 + N, D), no register tokens in ViT-S/14
        return h[:, 1:]


@register_encoder("dinov2")
def _build_dinov2(d: dict) -> DinoV2Encoder:
    try:
        cfg = DinoV2Config(**d)
    except TypeError as e:
        names = [f.name for f in dataclasses.fields(DinoV2Config)]
        raise ValueError(f"bad dinov2 encoder config {d}: {e}; fields are {names}") from None
    return DinoV2Encoder(cfg)

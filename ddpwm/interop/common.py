"""What both importers share: the run config beside a reference checkpoint, the task, the encoder, the
normalisation stats, ViT weight mapping, and writing the self-describing ddpwm checkpoint."""

from __future__ import annotations

import dataclasses
import importlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import torch

log = logging.getLogger(__name__)


class ImportRefused(ValueError):
    """A reference checkpoint that cannot be mapped onto a ddpwm model; the message lists why."""


#: task names of the reference configs (``env.name``) -> ddpwm task names
REFERENCE_ENV_NAMES = {"wall": "wall", "pusht": "pusht", "point_maze": "pointmaze", "pointmaze": "pointmaze",
                       "rope": "rope", "granular": "granular"}
#: the stage whose checkpoint layout an imported model of each kind takes
STAGE_OF_KIND = {"dense": "dense", "ddpwm": "lrm", "naive_sparse": "primary"}


@dataclass
class Imported:
    """A reference model mapped onto a ddpwm one: ``kind``, its config, its state dict, the optional decoder,
    and ``notes`` (what was mapped how, where the releases differ from ddpwm's defaults)."""

    kind: str
    config: Any
    state: dict[str, torch.Tensor]
    proprio_dim: int
    action_dim: int
    num_hist: int
    decoder: tuple[Any, dict[str, torch.Tensor]] | None = None
    notes: list[str] = field(default_factory=list)


# ---- run config (hydra.yaml beside the checkpoint) ------------------------------------------------------------
def find_run_config(ckpt: Path) -> Path | None:
    """The run's composed Hydra config, where their train.py leaves it: ``<run>/hydra.yaml`` beside
    ``<run>/checkpoints/model_latest.pth`` (also ``.hydra/config.yaml``, ``config.yaml``)."""
    for folder in (ckpt.parent.parent, ckpt.parent):
        for name in ("hydra.yaml", ".hydra/config.yaml", "config.yaml"):
            if (folder / name).is_file():
                return folder / name
    return None


def read_run_config(path: Path | None) -> dict:
    """A YAML file read with ``yaml.safe_load`` (no tags, nothing constructed); {} for None."""
    if path is None:
        return {}
    import yaml

    try:
        cfg = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ImportRefused(f"run config {path} is not readable YAML ({e}); give --config PATH or --no-config")
    if not isinstance(cfg, dict):
        raise ImportRefused(f"run config {path} is not a mapping")
    return cfg


def cfg_get(cfg: Mapping, dotted: str, default: Any = None) -> Any:
    node: Any = cfg
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return default
        node = node[part]
    if isinstance(node, str) and node.startswith("${"):  # an unresolved interpolation: unknown here
        return default
    return node


# ---- task -----------------------------------------------------------------------------------------------------
def task_class(name: str):
    """The TaskEnv class of a ddpwm task (class attributes only; no env is made)."""
    import gymnasium

    from ddpwm.envs import env_id

    entry = gymnasium.spec(env_id(name)).entry_point
    module, cls = entry.split(":")
    return getattr(importlib.import_module(module), cls)


def resolve_task(env: str | None, run_cfg: Mapping, action_in: int, proprio_in: int, frameskip: int | None,
                 num_hist: int) -> dict[str, Any]:
    """The data settings of an imported model: task from ``--env`` or the run config's ``env.name``; frameskip
    from ``--frameskip``, the run config, or the action encoder's input (frameskip x the task's action dim)."""
    from ddpwm.envs import env_id

    ref_name = cfg_get(run_cfg, "env.name")
    if env is None:
        if ref_name is None:
            raise ImportRefused("the task is unknown: give --env NAME (wall, pusht, pointmaze, rope, granular); no run"
                                " config (hydra.yaml) names it")
        if ref_name == "deformable_env":
            ref_name = cfg_get(run_cfg, "env.dataset.object_name") or cfg_get(run_cfg, "env.kwargs.object_name")
        if ref_name not in REFERENCE_ENV_NAMES:
            raise ImportRefused(f"the run config's env.name {ref_name!r} is not a ddpwm task: give --env NAME")
        env = REFERENCE_ENV_NAMES[ref_name]
    cls = task_class(env)
    problems = []
    fs_cfg = cfg_get(run_cfg, "frameskip")
    if frameskip is None:
        frameskip = int(fs_cfg) if fs_cfg is not None else action_in // max(1, cls.action_dim)
    elif fs_cfg is not None and int(fs_cfg) != frameskip:
        problems.append(f"--frameskip {frameskip} but the run config has frameskip {fs_cfg}")
    if frameskip * cls.action_dim != action_in:
        problems.append(f"the action encoder takes {action_in} inputs, but {env} with frameskip {frameskip} has "
                        f"{frameskip} x {cls.action_dim} = {frameskip * cls.action_dim}")
    if proprio_in != cls.proprio_dim:
        problems.append(f"the proprio encoder takes {proprio_in} inputs, {env}'s proprio has {cls.proprio_dim}")
    nh = cfg_get(run_cfg, "num_hist")
    if nh is not None and int(nh) != num_hist:
        problems.append(f"the weights hold a history of {num_hist} frames, the run config has num_hist {nh}")
    if problems:
        raise ImportRefused(f"the checkpoint does not fit task {env}: " + "; ".join(problems))
    return {"env_id": env_id(env), "frameskip": int(frameskip), "num_hist": int(num_hist),
            "action_dim": int(action_in), "env_action_dim": int(cls.action_dim), "proprio_dim": int(proprio_in)}


# ---- encoder and stats ----------------------------------------------------------------------------------------
def encoder_config(overrides: Mapping[str, Any] | None = None, base: Mapping[str, Any] | None = None) -> dict:
    """``ddpwm/conf/encoder/dinov2.yaml`` (the DinoV2Config defaults: DINOv2 ViT-S/14 at 196 px) with overrides."""
    from ddpwm.models.encoders import DinoV2Config

    cfg = dict(base) if base is not None else dataclasses.asdict(DinoV2Config())
    cfg.update(overrides or {})
    return cfg


def build_encoder_meta(cfg: Mapping[str, Any], visual_dim: int, num_patches: int) -> tuple[dict, Any]:
    """Build the encoder (its weights are needed for its ``cache_key``) and check it against the model."""
    from ddpwm.models.encoders import build_encoder

    enc = build_encoder(dict(cfg))
    problems = []
    if enc.embed_dim != visual_dim:
        problems.append(f"the encoder gives {enc.embed_dim}-d patch tokens, the model's visual part is {visual_dim}")
    if enc.num_patches != num_patches:
        problems.append(f"the encoder gives {enc.num_patches} patches ({enc.image_size} px / {enc.patch_size}), the"
                        f" model takes {num_patches}")
    if problems:
        raise ImportRefused("the encoder does not fit the checkpoint: " + "; ".join(problems)
                            + " (set it with --encoder KEY=VALUE, e.g. --encoder image_size=196)")
    return {**dict(cfg), "cache_key": enc.cache_key(), "name": enc.name}, enc


def read_stats(path: str | Path | None, action_dim: int, proprio_dim: int) -> dict | None:
    """Normalisation stats (per env-action dim and per proprio dim): a JSON file with ``action_mean``,
    ``action_std``, ``proprio_mean``, ``proprio_std``, a ddpwm ``stats.json`` table (its first entry), or a
    ddpwm dataset folder (the DataModule's training-split statistics). None: none given."""
    if path is None:
        return None
    keys = ("action_mean", "action_std", "proprio_mean", "proprio_std")
    path = Path(path)
    if path.is_dir():
        from ddpwm.data.split import dataset_stats

        stats = dataset_stats(path)
    else:
        try:
            d = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise ImportRefused(f"--stats {path}: not a readable JSON file ({e})")
        if isinstance(d, dict) and not set(keys) <= set(d) and d and all(isinstance(v, dict) for v in d.values()):
            d = d[sorted(d)[0]]  # a stats.json table keyed by dataset / split
        if not isinstance(d, dict) or not set(keys) <= set(d):
            raise ImportRefused(f"--stats {path}: expected the keys {list(keys)}")
        stats = {k: [float(x) for x in d[k]] for k in keys}
    for k, n in (("action_mean", action_dim), ("action_std", action_dim), ("proprio_mean", proprio_dim),
                 ("proprio_std", proprio_dim)):
        if len(stats[k]) != n:
            raise ImportRefused(f"--stats {path}: {k} has {len(stats[k])} values, the task needs {n}")
    return {k: [float(x) for x in stats[k]] for k in keys}


# ---- weights --------------------------------------------------------------------------------------------------
def take(sd: dict[str, torch.Tensor], used: set, key: str) -> torch.Tensor:
    if key not in sd:
        raise ImportRefused(f"the weights lack {key!r}")
    used.add(key)
    return sd[key].detach().float().contiguous()


def vit_weights(sd: dict[str, torch.Tensor], prefix: str, used: set) -> tuple[dict[str, torch.Tensor], dict]:
    """The reference ViT body (``transformer.layers.{i}.{0: Attention, 1: FeedForward}``, ``transformer.norm``)
    -> ddpwm ``Transformer`` weights and its sizes {depth, inner, mlp}. The reference's qkv has no bias (ours is
    set to zero); a ``to_out`` Identity (one head as wide as the tokens) becomes the identity projection."""
    depth = 0
    while f"{prefix}transformer.layers.{depth}.0.to_qkv.weight" in sd:
        depth += 1
    if depth == 0:
        raise ImportRefused(f"no ViT layers under {prefix!r}transformer.layers")
    out: dict[str, torch.Tensor] = {}
    inner = mlp = None
    for i in range(depth):
        a, f, b = f"{prefix}transformer.layers.{i}.0.", f"{prefix}transformer.layers.{i}.1.", f"blocks.{i}."
        qkv = take(sd, used, a + "to_qkv.weight")
        dim = qkv.shape[1]
        inner = qkv.shape[0] // 3
        out[b + "ln1.weight"], out[b + "ln1.bias"] = take(sd, used, a + "norm.weight"), take(sd, used, a + "norm.bias")
        out[b + "attn.qkv.weight"], out[b + "attn.qkv.bias"] = qkv, torch.zeros(qkv.shape[0])
        if a + "to_out.0.weight" in sd:
            out[b + "attn.proj.weight"] = take(sd, used, a + "to_out.0.weight")
            out[b + "attn.proj.bias"] = take(sd, used, a + "to_out.0.bias")
        elif inner == dim:
            out[b + "attn.proj.weight"], out[b + "attn.proj.bias"] = torch.eye(dim), torch.zeros(dim)
        else:
            raise ImportRefused(f"{a}to_out is missing")
        for src, dst in (("net.0", "ln2"), ("net.1", "mlp.fc1"), ("net.4", "mlp.fc2")):
            for t in ("weight", "bias"):
                out[f"{b}{dst}.{t}"] = take(sd, used, f"{f}{src}.{t}")
        mlp = out[b + "mlp.fc1.weight"].shape[0]
    n = f"{prefix}transformer.norm."
    out["ln_f.weight"], out["ln_f.bias"] = take(sd, used, n + "weight"), take(sd, used, n + "bias")
    return out, {"depth": depth, "inner": inner, "mlp": mlp}


def mha_weights(sd: dict[str, torch.Tensor], prefix: str, used: set) -> dict[str, torch.Tensor]:
    """``nn.MultiheadAttention`` (packed in_proj q|k|v, out_proj) -> ddpwm ``Attention`` (q, kv, proj)."""
    extra = [k for k in sd if k.startswith(prefix) and k[len(prefix):] in ("q_proj_weight", "bias_k", "bias_v")]
    if extra:
        raise ImportRefused(f"{prefix}: attention with separate k/v widths or bias_k/bias_v is not supported ({extra})")
    w, b = take(sd, used, prefix + "in_proj_weight"), take(sd, used, prefix + "in_proj_bias")
    d = w.shape[1]
    return {"q.weight": w[:d], "q.bias": b[:d], "kv.weight": w[d:], "kv.bias": b[d:],
            "proj.weight": take(sd, used, prefix + "out_proj.weight"),
            "proj.bias": take(sd, used, prefix + "out_proj.bias")}


def step_embedding(sd: dict[str, torch.Tensor], what: str) -> tuple[dict[str, torch.Tensor], int, int]:
    """ProprioceptiveEmbedding (``Conv1d(in, emb, k=1)``) -> ``StepEmbedding`` (Linear) weights, in, emb."""
    if set(sd) != {"patch_embed.weight", "patch_embed.bias"}:
        raise ImportRefused(f"the {what} is not a ProprioceptiveEmbedding (keys {sorted(sd)})")
    w = sd["patch_embed.weight"].detach().float()
    if w.dim() != 3 or w.shape[-1] != 1:
        raise ImportRefused(f"the {what} has tubelet size {w.shape[-1]}; only 1 (a per-step linear map) is supported")
    return {"proj.weight": w[..., 0].contiguous(), "proj.bias": sd["patch_embed.bias"].detach().float()}, \
        w.shape[1], w.shape[0]


def prefixed(prefix: str, sd: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {prefix + k: v for k, v in sd.items()}


# ---- writing --------------------------------------------------------------------------------------------------
def build_checked(imp: Imported):
    """The ddpwm model of ``imp`` with its weights loaded strictly (every parameter set, none left over)."""
    from ddpwm.models.presets import build_world_model

    model = build_world_model(imp.kind, imp.config)
    result = model.load_state_dict(imp.state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise ImportRefused(f"internal: mapped weights do not fit the {imp.kind} model (missing "
                            f"{result.missing_keys[:5]}, unexpected {result.unexpected_keys[:5]})")
    return model.eval()


def write_checkpoints(imp: Imported, out: Path, encoder_meta: dict, data: dict, stats: dict | None,
                      source: dict, decoder_out: Path | None) -> dict[str, Path]:
    """Write ``out`` (a stage checkpoint of the model's kind) and, when there is a decoder, ``decoder_out``
    (a ``decoder`` stage checkpoint), both as ddpwm's training writes them (``load_world_model`` /
    ``load_decoder`` read them). Returns the paths written."""
    from ddpwm.utils.io import atomic_path

    model = build_checked(imp)
    hp = {"stage": STAGE_OF_KIND[imp.kind], "model": {"kind": imp.kind, **imp.config.to_dict()},
          "encoder": encoder_meta, "data": data, "stats": stats, "optimizer": None, "scheduler": None,
          "init_from": None, "interop": {**source, "notes": list(imp.notes)}}
    state = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    written = {}
    with atomic_path(out) as tmp:
        torch.save({"hyper_parameters": hp, "state_dict": state}, tmp)
    written["model"] = out
    if imp.decoder is not None and decoder_out is not None:
        from ddpwm.models.decoder import Decoder

        dcfg, dstate = imp.decoder
        dec = Decoder(dcfg)
        dec.load_state_dict(dstate, strict=True)
        dhp = {"stage": "decoder", "model": {"kind": "decoder", **dcfg.to_dict()}, "encoder": encoder_meta,
               "data": data, "stats": stats, "optimizer": None, "scheduler": None, "init_from": None,
               "interop": source}
        with atomic_path(decoder_out) as tmp:
            torch.save({"hyper_parameters": dhp,
                        "state_dict": {f"model.{k}": v.contiguous() for k, v in dec.state_dict().items()}}, tmp)
        written["decoder"] = decoder_out
    return written

"""Self-describing stage checkpoints: read, verify, find and rebuild them (training, planning, analyses, benchmarks).

A stage checkpoint is a Lightning checkpoint whose ``hyper_parameters`` hold everything needed to rebuild the
model without the config that trained it, as plain dicts/lists/scalars (so ``torch.load(weights_only=True)``
reads it)::

    stage       "localizer" | "primary" | "lrm" | "dense" | "decoder"
    model       the model config (``model.<kind>`` of ``ddpwm/conf/model/default.yaml``, resolved)
    encoder     the observation-model config + ``cache_key`` and ``name`` of the encoder it was trained on
    data        env_id, frameskip, num_hist, image_size, action_dim (model step), proprio_dim
    stats       action/proprio normalisation of the training split (``TrajectoryDataModule.stats``)

The frozen encoder's weights are not stored: ``encoder`` rebuilds it and its ``cache_key`` proves it is the same
(:func:`checkpoint_encoder`).

Stage N+1 loads stage N from ``init_from=PATH`` or, by default, from the best checkpoint of stage N in the same
experiment folder (``<experiment_dir>/<stage>/checkpoints``). A checkpoint of the wrong stage, or one trained
with other settings, is refused with a message naming the setting. Rebuilt models: :func:`load_world_model`
(any stage that can plan), :func:`load_ddpwm_checkpoint` (DDP-WM of a given stage or later, for the analyses),
:func:`load_decoder`. The Lightning side (writing checkpoints, ``last.ckpt``) is ``ddpwm.training.checkpointing``.

A model-zoo entry (``ddpwm.zoo``, ``zoo/README.md``) is a folder holding ``model.ckpt`` (a stage checkpoint of
weights only, ``hyper_parameters.zoo`` set) and, for a self-supervised encoder, its ``encoder.pt``: every reader
here takes the folder for its ``model.ckpt`` (:func:`checkpoint_file`), and a relative ``encoder.ckpt`` in a zoo
checkpoint is relative to its folder.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import torch

from ddpwm.models.ddpwm import STAGE_MODULES, stage_prefixes
from ddpwm.models.decoder import Decoder, DecoderConfig
from ddpwm.models.encoders import build_encoder
from ddpwm.models.presets import build_world_model
from ddpwm.utils.io import UnsafeOrBadFile, safe_torch_load

#: the stage each stage is built on
PREVIOUS_STAGE = {"localizer": None, "primary": "localizer", "lrm": "primary", "dense": None, "decoder": None}
STAGES = tuple(PREVIOUS_STAGE)
#: stages whose checkpoint is a world model a planner can use, and the WorldModel kind it gives
PLANNABLE = {"lrm": "ddpwm", "primary": "naive_sparse", "dense": "dense"}
#: data settings that must agree between chained stages (and between a checkpoint and the data it plans on)
DATA_SETTINGS = ("env_id", "frameskip", "num_hist", "image_size", "action_dim", "proprio_dim")
#: model-config keys that do not change a component's weights or shapes (mask threshold, dropout, sparse padding
#: size, initialisation, the LRM's residual base): a later stage, or a warm start, may set them differently from the
#: checkpoint it loads
NON_ARCH_KEYS = frozenset({"tau", "dropout", "k_min", "prior", "residual"})
#: name of a stage's checkpoint folder inside its run folder
CHECKPOINT_DIR = "checkpoints"
#: prefix of the frozen observation model's weights in a module's state dict; never stored
ENCODER_PREFIX = "encoder_module."
#: the checkpoint file of a model-zoo entry folder (ddpwm.zoo)
ZOO_MODEL_FILE = "model.ckpt"


class CheckpointError(ValueError):
    """A checkpoint that is missing, not a ddpwm stage checkpoint, of the wrong stage, or incompatible."""


def _load(path: Path, what: str) -> tuple[Any, Any]:
    """The file's contents (``weights_only=True``, on CPU) and its ``hyper_parameters`` (None if it has none)."""
    try:
        ckpt = safe_torch_load(path, what=what)
    except UnsafeOrBadFile as e:
        raise CheckpointError(str(e)) from None
    return ckpt, ckpt.get("hyper_parameters") if isinstance(ckpt, dict) else None


def checkpoint_file(path: str | Path) -> Path:
    """``path``, or the ``model.ckpt`` of a model-zoo entry folder (``ddpwm.zoo``)."""
    path = Path(path)
    if path.is_dir() and (path / ZOO_MODEL_FILE).is_file():
        return path / ZOO_MODEL_FILE
    return path


def read_checkpoint(path: str | Path, what: str = "checkpoint") -> dict[str, Any]:
    """Load a checkpoint file (or a zoo entry's, :func:`checkpoint_file`) on CPU with ``weights_only=True``; raises
    ``CheckpointError`` if it is not one.

    ``what`` names the setting that pointed at the file (e.g. ``"ckpt_path="``) in the error message.
    """
    path = checkpoint_file(path)
    ckpt, hp = _load(path, what)
    if not isinstance(hp, dict) or hp.get("stage") not in STAGES:
        raise CheckpointError(
            f"{path} is not a ddpwm stage checkpoint: expected hyper_parameters.stage in {list(STAGES)}"
        )
    for key in ("model", "encoder", "data"):
        if not isinstance(hp.get(key), dict):
            raise CheckpointError(f"{path}: hyper_parameters.{key} is missing (not a self-describing checkpoint)")
    return ckpt


def read_training_checkpoint(path: str | Path, what: str = "checkpoint") -> dict[str, Any]:
    """A checkpoint of any training stage (the world-model stages and ``encoder``), loaded with
    ``weights_only=True``: a dict with ``state_dict`` and ``hyper_parameters.stage``; else ``CheckpointError``."""
    path = Path(path)
    ckpt, hp = _load(path, what)
    if not isinstance(hp, dict) or not isinstance(hp.get("stage"), str) or "state_dict" not in ckpt:
        raise CheckpointError(f"{what} {path} is not a ddpwm training checkpoint (expected a Lightning checkpoint"
                              f" with state_dict and hyper_parameters.stage)")
    return ckpt


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def differing_settings(found: Mapping[str, Any], expected: Mapping[str, Any], prefix: str = "",
                       found_name: str = "checkpoint") -> list[str]:
    """``"<prefix>key: <found_name> X, this run Y"`` for every (nested) key whose values differ."""
    a, b = _flatten(found), _flatten(expected)
    return [
        f"{prefix}{k}: {found_name} {a.get(k, '<missing>')!r}, this run {b.get(k, '<missing>')!r}"
        for k in sorted(set(a) | set(b))
        if a.get(k) != b.get(k)
    ]


def check_compatible(
    path: str | Path,
    meta: Mapping[str, Any],
    *,
    stage: str | None = None,
    data: Mapping[str, Any] | None = None,
    encoder_key: str | None = None,
    model: Mapping[str, Any] | None = None,
) -> None:
    """Refuse ``meta`` (a checkpoint's hyper_parameters) unless it matches what this run expects.

    ``stage``: the required stage; ``data``: the data settings (only ``DATA_SETTINGS`` are compared);
    ``encoder_key``: the encoder's ``cache_key``; ``model``: the model sub-configs that must be identical
    (but for ``NON_ARCH_KEYS``).
    """
    if stage is not None and meta["stage"] != stage:
        raise CheckpointError(
            f"{path} is a checkpoint of stage {meta['stage']!r}, but stage {stage!r} is needed here"
        )
    problems = []
    if encoder_key is not None and meta["encoder"].get("cache_key") != encoder_key:
        problems.append(
            f"encoder: checkpoint {meta['encoder'].get('name')!r} (cache_key {meta['encoder'].get('cache_key')!r}),"
            f" this run cache_key {encoder_key!r}"
        )
    if data is not None:
        found = {k: meta["data"].get(k) for k in DATA_SETTINGS}
        problems += differing_settings(found, {k: data.get(k) for k in DATA_SETTINGS})
    if model is not None:
        found = {k: meta["model"].get(k) for k in model}
        problems += [p for p in differing_settings(found, model, prefix="model.")
                     if p.split(":")[0].rsplit(".", 1)[-1] not in NON_ARCH_KEYS]
    if problems:
        raise CheckpointError(f"checkpoint {path} is incompatible with this run: " + "; ".join(problems))


def stage_checkpoint_dir(experiment_dir: str | Path, stage: str) -> Path:
    """``<experiment_dir>/<stage>/checkpoints``: where a stage's run writes its checkpoints."""
    return Path(experiment_dir) / stage / CHECKPOINT_DIR


def best_checkpoint(checkpoint_dir: str | Path) -> Path:
    """The best checkpoint recorded by ``ModelCheckpoint`` in ``checkpoint_dir`` (via ``last.ckpt``).

    Falls back to ``last.ckpt`` when no monitored best exists (e.g. ``save_top_k=0``).
    """
    checkpoint_dir = Path(checkpoint_dir)
    last = checkpoint_dir / "last.ckpt"
    if not last.is_file():
        found = sorted(checkpoint_dir.glob("*.ckpt")) if checkpoint_dir.is_dir() else []
        raise CheckpointError(
            f"no last.ckpt in {checkpoint_dir}"
            + (f" (found {[p.name for p in found]})" if found else " (the stage has not been trained here)")
        )
    ckpt = read_checkpoint(last)
    for key, state in ckpt.get("callbacks", {}).items():
        if isinstance(state, dict) and state.get("best_model_path"):  # ModelCheckpoint or StageCheckpoint
            # the path is stored absolute; look it up by name in this folder so a moved experiment still works
            best = checkpoint_dir / Path(state["best_model_path"]).name
            if best.is_file():
                return best
    return last


def holds_stage(found: str | None, needed: str) -> bool:
    """Whether a checkpoint of stage ``found`` holds stage ``needed``'s modules: the same stage or a later one of
    its chain (an ``lrm`` checkpoint, e.g. a zoo entry's, holds the localizer's and the primary's)."""
    while found is not None:
        if found == needed:
            return True
        found = PREVIOUS_STAGE.get(found)
    return False


def previous_stage_checkpoint(stage: str, init_from: str | Path | None, experiment_dir: str | Path) -> Path:
    """The checkpoint stage ``stage`` starts from: ``init_from`` or the best of the previous stage."""
    prev = PREVIOUS_STAGE[stage]
    if prev is None:
        raise CheckpointError(f"stage {stage!r} does not start from another stage")
    if init_from:
        return Path(init_from)
    try:
        return best_checkpoint(stage_checkpoint_dir(experiment_dir, prev))
    except CheckpointError as e:
        raise CheckpointError(
            f"stage {stage!r} needs a trained {prev!r} stage: {e}. Train it first (train.py stage={prev} with the"
            f" same experiment) or give init_from=PATH"
        ) from e


def model_state(ckpt: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The ``model.`` sub-state of a stage checkpoint, with the prefix removed."""
    return {k[len("model.") :]: v for k, v in ckpt["state_dict"].items() if k.startswith("model.")}


def load_parts(model: torch.nn.Module, ckpt: dict[str, Any], prefixes: tuple[str, ...], path: str | Path) -> None:
    """Load the parameters of ``model`` under ``prefixes`` from a stage checkpoint; refuse one that lacks any."""
    state = {k: v for k, v in model_state(ckpt).items() if k.startswith(prefixes)}
    missing = sorted(k for k in model.state_dict() if k.startswith(prefixes) and k not in state)
    if missing:
        raise CheckpointError(f"{path} lacks {len(missing)} parameters of {prefixes}, e.g. {missing[:3]}")
    model.load_state_dict(state, strict=False)


def checkpoint_encoder(meta: Mapping[str, Any], path: str | Path):
    """The frozen encoder a checkpoint was trained on, rebuilt from ``meta["encoder"]`` and checked against its
    ``cache_key`` (the weights behind its ``weights`` / ``ckpt`` setting must be the same file content). A zoo
    checkpoint's relative ``ckpt`` is read from the folder of ``path``, the checkpoint file."""
    enc_cfg = {k: v for k, v in meta["encoder"].items() if k not in ("cache_key", "name")}
    if meta.get("zoo") and enc_cfg.get("ckpt") and not Path(enc_cfg["ckpt"]).is_absolute():
        enc_cfg["ckpt"] = str(Path(path).parent / enc_cfg["ckpt"])
    encoder = build_encoder(enc_cfg)
    if encoder.cache_key() != meta["encoder"].get("cache_key"):
        setting = "ckpt" if "ckpt" in enc_cfg else "weights"
        raise CheckpointError(
            f"{path}: the encoder rebuilt from the checkpoint's config ({encoder.cache_key()}) is not the one it was"
            f" trained on ({meta['encoder'].get('cache_key')}); the weights at encoder.{setting}="
            f"{enc_cfg.get(setting)!r} differ"
        )
    return encoder


def load_world_model(path: str | Path, attach_encoder: bool = True, map_location: str | torch.device = "cpu"):
    """Rebuild a plannable world model from a stage checkpoint alone -> ``(WorldModel, meta)``.

    Stage ``lrm`` gives DDP-WM, ``primary`` the naive sparse model (DDP-WM without LRM, background copied) and
    ``dense`` the DINO-WM baseline. ``meta`` is the checkpoint's hyperparameters plus ``kind`` and ``path``.
    With ``attach_encoder`` the frozen encoder is rebuilt from ``meta["encoder"]`` (and checked against its
    ``cache_key``) so ``model.encode`` works; without it use ``encode_tokens`` on cached features.
    The model is returned in eval mode with gradients off.
    """
    path = checkpoint_file(path)
    ckpt = read_checkpoint(path)
    meta = dict(ckpt["hyper_parameters"])
    stage = meta["stage"]
    if stage not in PLANNABLE:
        raise CheckpointError(
            f"{path} is a {stage!r} checkpoint, which cannot plan: use the checkpoint of stage 'lrm' (DDP-WM),"
            f" 'primary' (naive sparse) or 'dense' (DINO-WM)"
        )
    kind = PLANNABLE[stage]
    cfg = {k: v for k, v in meta["model"].items() if k != "kind"}
    if kind in ("ddpwm", "naive_sparse"):
        cfg["use_lrm"] = kind == "ddpwm"
    model = build_world_model(kind, cfg)
    state = model_state(ckpt)
    if kind == "naive_sparse":  # the untrained LRM of the earlier stages is not part of this model
        state = {k: v for k, v in state.items() if not k.startswith(stage_prefixes("lrm"))}
    result = model.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise CheckpointError(
            f"{path}: weights do not fit the {kind} model of its config (missing {result.missing_keys[:5]},"
            f" unexpected {result.unexpected_keys[:5]})"
        )
    if attach_encoder:
        model.attach_encoder(checkpoint_encoder(meta, path))
    model.to(map_location).eval().requires_grad_(False)
    meta.update(kind=kind, path=str(path))
    return model, meta


def load_ddpwm_checkpoint(path: str | Path, need: str = "localizer", attach_encoder: bool = True):
    """A DDP-WM checkpoint of stage ``need`` or later -> ``(DDPWM, meta)`` with the trained parts loaded.

    ``need="localizer"`` accepts any DDP-WM stage (the localizer is trained in stage 1 and frozen after);
    ``"primary"`` a primary or lrm checkpoint. Parts of later stages that the checkpoint has not trained keep
    their random initialisation and must not be used. Eval mode, gradients off.
    """
    order = list(STAGE_MODULES)
    path = checkpoint_file(path)
    ckpt = read_checkpoint(path)
    meta = dict(ckpt["hyper_parameters"])
    stage = meta["stage"]
    if stage not in order or order.index(stage) < order.index(need):
        raise CheckpointError(f"{path} is a {stage!r} checkpoint; a DDP-WM checkpoint of stage {need!r} or later "
                              f"({order[order.index(need):]}) is needed")
    cfg = {k: v for k, v in meta["model"].items() if k != "kind"}
    cfg["use_lrm"] = True
    model = build_world_model("ddpwm", cfg)
    load_parts(model, ckpt, stage_prefixes(*order[: order.index(stage) + 1]), path)
    if attach_encoder:
        model.attach_encoder(checkpoint_encoder(meta, path))
    model.eval().requires_grad_(False)
    meta.update(path=str(path))
    return model, meta


def load_decoder(path: str | Path, map_location: str | torch.device = "cpu"):
    """The pixel decoder of a ``decoder`` stage checkpoint -> ``(Decoder, meta)`` (eval mode)."""
    path = checkpoint_file(path)
    ckpt = read_checkpoint(path)
    meta = dict(ckpt["hyper_parameters"])
    check_compatible(path, meta, stage="decoder")
    decoder = Decoder(DecoderConfig(**{k: v for k, v in meta["model"].items() if k != "kind"}))
    decoder.load_state_dict(model_state(ckpt))
    return decoder.to(map_location).eval().requires_grad_(False), meta

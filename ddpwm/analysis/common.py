"""What the paper's analyses share: DDP-WM checkpoints of any stage, seeded validation windows, run folders.

``validation_windows`` reads windows straight from a dataset folder (``ddpwm.data.TrajectoryDataset``; the
library does not import ``datamodules``): the validation episodes are chosen as the DataModule chooses them
(seeded permutation, ``val_fraction`` / ``split_seed`` of ``ddpwm/conf/data/default.yaml``), window starts are drawn
with a fixed seed, actions and proprio are z-scored with the checkpoint's training statistics.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np
import torch

from ddpwm.data import TrajectoryDataset
from ddpwm.data.split import split_episodes
from ddpwm.models import build_world_model
from ddpwm.models.encoders import build_encoder
from ddpwm.training.checkpoints import CheckpointError, read_checkpoint
from ddpwm.utils.io import atomic_path, write_text_atomic

#: DDP-WM stages in training order and the parameters each one adds
STAGE_ORDER = ("localizer", "primary", "lrm")
STAGE_PREFIXES = {
    "localizer": ("proprio_encoder.", "action_encoder.", "fusion.", "localizer."),
    "primary": ("primary.",),
    "lrm": ("lrm.",),
}


def attach_checkpoint_encoder(model: torch.nn.Module, meta: Mapping[str, Any], path: str | Path) -> None:
    """Rebuild the frozen encoder from ``meta["encoder"]``, check its ``cache_key`` and attach it."""
    enc_cfg = {k: v for k, v in meta["encoder"].items() if k not in ("cache_key", "name")}
    encoder = build_encoder(enc_cfg)
    if encoder.cache_key() != meta["encoder"].get("cache_key"):
        raise CheckpointError(f"{path}: the rebuilt encoder ({encoder.cache_key()}) is not the one it was trained on "
                              f"({meta['encoder'].get('cache_key')})")
    model.attach_encoder(encoder)


def load_ddpwm_checkpoint(path: str | Path, need: str = "localizer", attach_encoder: bool = True):
    """A DDP-WM checkpoint of stage ``need`` or later -> ``(DDPWM, meta)`` with the trained parts loaded.

    ``need="localizer"`` accepts any DDP-WM stage (the localizer is trained in stage 1 and frozen after);
    ``"primary"`` a primary or lrm checkpoint. Parts of later stages that the checkpoint has not trained keep
    their random initialisation and must not be used. Eval mode, gradients off.
    """
    path = Path(path)
    ckpt = read_checkpoint(path)
    meta = dict(ckpt["hyper_parameters"])
    stage = meta["stage"]
    if stage not in STAGE_ORDER or STAGE_ORDER.index(stage) < STAGE_ORDER.index(need):
        raise CheckpointError(f"{path} is a {stage!r} checkpoint; a DDP-WM checkpoint of stage {need!r} or later "
                              f"({list(STAGE_ORDER[STAGE_ORDER.index(need):])}) is needed")
    cfg = {k: v for k, v in meta["model"].items() if k != "kind"}
    cfg["use_lrm"] = True
    model = build_world_model("ddpwm", cfg)
    state = {k[len("model."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("model.")}
    trained = [p for s in STAGE_ORDER[: STAGE_ORDER.index(stage) + 1] for p in STAGE_PREFIXES[s]]
    own = [k for k in model.state_dict() if k.startswith(tuple(trained))]
    missing = [k for k in own if k not in state]
    if missing:
        raise CheckpointError(f"{path}: stage {stage!r} checkpoint lacks {len(missing)} parameters, e.g. {missing[:3]}")
    model.load_state_dict({k: v for k, v in state.items() if k.startswith(tuple(trained))}, strict=False)
    if attach_encoder:
        attach_checkpoint_encoder(model, meta, path)
    model.eval().requires_grad_(False)
    meta.update(path=str(path))
    return model, meta


def validation_windows(
    data_dir: str | Path,
    meta: Mapping[str, Any],
    num_frames: int,
    samples: int,
    seed: int = 0,
    batch_size: int = 32,
    val_fraction: float = 0.1,
    split_seed: int = 42,
) -> Iterator[dict[str, torch.Tensor]]:
    """``samples`` seeded windows of ``num_frames`` frames (every ``frameskip`` env steps) from the validation
    episodes, in batches: ``visual`` (B, T, 3, S, S) uint8, ``proprio`` (B, T, P) and ``action`` (B, T-1, Da)
    z-scored with ``meta["stats"]``, ``state`` (B, T, state_dim), ``episode`` (B,), ``start`` (B,).
    """
    ds = TrajectoryDataset(data_dir)
    data = meta["data"]
    if ds.meta.get("env_id") != data["env_id"]:
        raise ValueError(f"dataset {data_dir} is of {ds.meta.get('env_id')!r}, the checkpoint of {data['env_id']!r}")
    fs = int(data["frameskip"])
    stats = meta.get("stats")
    if not stats:
        raise ValueError(f"checkpoint {meta.get('path')} holds no normalisation stats (hyper_parameters.stats)")
    a_mean, a_std = np.asarray(stats["action_mean"]), np.asarray(stats["action_std"])
    p_mean, p_std = np.asarray(stats["proprio_mean"]), np.asarray(stats["proprio_std"])
    _, val = split_episodes(len(ds), val_fraction, split_seed)
    span = (num_frames - 1) * fs + 1
    lengths = np.asarray(ds.episode_lengths)
    val = val[lengths[val] >= span]
    if val.size == 0:
        raise ValueError(f"{data_dir}: no validation episode has the {span} frames a window of {num_frames} "
                         f"frames at frameskip {fs} needs")
    rng = np.random.default_rng(seed)
    eps = rng.choice(val, size=samples)
    starts = np.array([rng.integers(0, lengths[e] - span + 1) for e in eps])
    order = np.argsort(eps, kind="stable")  # decode every episode once
    rows: list[dict[str, np.ndarray]] = []
    cached: tuple[int, Any] = (-1, None)
    for i in order:
        e, t0 = int(eps[i]), int(starts[i])
        if cached[0] != e:
            cached = (e, ds.episode(e))
        ep = cached[1]
        frames = t0 + fs * np.arange(num_frames)
        act = np.stack([ep.actions[f : f + fs].reshape(-1) for f in frames[:-1]]) if num_frames > 1 else \
            np.zeros((0, fs * len(a_mean)), np.float32)
        rows.append({
            "visual": ep.images[frames].transpose(0, 3, 1, 2),  # (T, 3, S, S)
            "proprio": ((ep.proprio[frames] - p_mean) / p_std).astype(np.float32),
            "action": ((act - np.tile(a_mean, fs)) / np.tile(a_std, fs)).astype(np.float32),
            "state": ep.states[frames].astype(np.float32),
            "episode": np.int64(e),
            "start": np.int64(t0),
        })
    for b in range(0, len(rows), batch_size):
        chunk = rows[b : b + batch_size]
        yield {k: torch.from_numpy(np.stack([r[k] for r in chunk])) for k in chunk[0]}


def run_dir(path: str | Path) -> Path:
    """The analysis' output folder, created."""
    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    return p


def write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON atomically (numpy scalars as floats)."""
    write_text_atomic(path, json.dumps(obj, indent=2, default=float))


def save_figure(fig, path: str | Path) -> Path:
    """Save a matplotlib figure as PNG atomically (``ddpwm.utils.io.atomic_path``); returns ``path``."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
    return path


def markdown_table(header: list[str], rows: list[list[Any]]) -> str:
    fmt = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)

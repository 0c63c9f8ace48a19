"""The data's own action sequences as CEM candidates (``CEMPlanner.prior_fraction``, plan.py ``action_prior=``).

CEM's Gaussian draws are action sequences unlike any the world model was trained on (Push-T's data policy pushes
in straight lines; white noise zig-zags within every model step), and a learned model's errors are largest there,
where the search then finds plans the model misranks. Sequences cut from the training trajectories are ones the
model has seen the like of: mixed into CEM's samples they give the search candidates whose predicted outcome can
be trusted (a behaviour prior). With ``neighbours`` the candidates of a decision are the sequences the data policy
ran from the frames most like the observed one (nearest neighbours of a small thumbnail), so they are also pushes
that fit the scene.

The library must come from the training data, never from the episodes the goals are replayed from: a goal's own
segment would be among the candidates (``check_prior_source`` refuses that).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from ddpwm.planning.normalize import Normalizer

#: side of the thumbnail that keys a sequence by its start frame (3 x 14 x 14 values)
KEY_SIZE = 14


def frame_keys(images: np.ndarray | torch.Tensor, size: int = KEY_SIZE) -> torch.Tensor:
    """Frames (..., S, S, 3) uint8 -> (..., 3 * size * size) float32 thumbnails in [0, 1] (area averages).

    The nearest-neighbour key of ``ActionPrior``: small enough that a decision compares its frame with every
    sequence of the library in one matrix product, fine enough to place Push-T's agent and block.
    """
    x = torch.as_tensor(np.ascontiguousarray(images))
    lead = x.shape[:-3]
    x = x.reshape(-1, *x.shape[-3:]).permute(0, 3, 1, 2).float() / 255.0  # (M, 3, S, S)
    return F.adaptive_avg_pool2d(x, size).flatten(1).reshape(*lead, -1)  # (..., 3 * size^2)


@dataclass
class ActionPrior:
    """Normalised action sequences of a dataset, optionally keyed by their start frames.

    ``sequences`` (L, H, Da); ``keys`` (L, F) thumbnails of each sequence's start frame or None; ``neighbours``:
    with keys, a decision's candidates are the sequences of the ``neighbours`` nearest keys to its observed frame;
    None: the whole library, for every decision. ``source``: the folder it was read from (for results.json).
    """

    sequences: torch.Tensor
    keys: torch.Tensor | None = None
    neighbours: int | None = None
    source: str | None = None

    def __post_init__(self) -> None:
        if self.sequences.ndim != 3 or len(self.sequences) == 0:
            raise ValueError(f"ActionPrior: sequences must be (L >= 1, H, Da), got {tuple(self.sequences.shape)}")
        if self.neighbours is not None:
            if self.keys is None or len(self.keys) != len(self.sequences):
                raise ValueError("ActionPrior: neighbours needs one key (start-frame thumbnail) per sequence")
            if not 1 <= self.neighbours <= len(self.sequences):
                raise ValueError(f"ActionPrior: neighbours must be in 1..{len(self.sequences)} (the library's "
                                 f"sequences), got {self.neighbours}")

    def candidates(self, frames: np.ndarray) -> torch.Tensor:
        """The sequences each of B decisions draws from: (L, H, Da) shared, or (B, K, H, Da) nearest neighbours of
        the observed ``frames`` (B, S, S, 3) uint8."""
        if self.neighbours is None:
            return self.sequences
        q = frame_keys(frames)  # (B, F)
        dist = torch.cdist(q, self.keys)  # (B, L)
        idx = dist.topk(self.neighbours, dim=1, largest=False).indices  # (B, K)
        return self.sequences[idx]

    def describe(self) -> dict[str, Any]:
        """What results.json and the resume key record of it."""
        return {"folder": self.source, "sequences": len(self.sequences), "neighbours": self.neighbours}


def action_library(dataset, frameskip: int, horizon: int, normalizer: Normalizer, *, stride: int | None = None,
                   max_sequences: int | None = 20000, seed: int = 0, keys: bool = False) -> ActionPrior:
    """Every ``horizon``-model-step action sequence of ``dataset``'s episodes, in the model's normalised space.

    ``dataset``: a ``TrajectoryDataset`` (or anything with ``len`` and ``episode(i, images=...)``); a sequence is
    ``horizon * frameskip`` consecutive env actions, grouped as the training windows group them (``frameskip`` env
    actions per model step, concatenated: ``Normalizer.model_action``). Starts every ``stride`` env steps (default
    ``frameskip``); at most ``max_sequences`` of them, a seeded uniform subset (None: all). ``keys``: also the
    thumbnail of each sequence's start frame (``frame_keys``; decodes the episodes' images). Returns the
    ``ActionPrior`` with sequences (L, horizon, frameskip * A) float32.
    """
    if frameskip < 1 or horizon < 1:
        raise ValueError(f"action_library: need frameskip, horizon >= 1, got {frameskip}, {horizon}")
    stride = frameskip if stride is None else int(stride)
    if stride < 1:
        raise ValueError(f"action_library: stride must be >= 1, got {stride}")
    span = horizon * frameskip  # env actions per sequence
    chunks, starts_of = [], []
    for i in range(len(dataset)):
        actions = np.asarray(dataset.episode(i, images=False).actions, np.float64)  # (T-1, A)
        if len(actions) < span:
            continue
        starts = np.arange(0, len(actions) - span + 1, stride)
        chunks.append(actions[starts[:, None] + np.arange(span)])  # (n, span, A)
        starts_of.extend((i, int(t)) for t in starts)
    if not chunks:
        raise ValueError(f"action_library: no episode of {getattr(dataset, 'folder', 'the dataset')} has the "
                         f"{span} env actions of a {horizon}-step plan at frameskip {frameskip}")
    seqs = np.concatenate(chunks)  # (L, span, A)
    if seqs.shape[-1] != normalizer.action_mean.shape[0]:
        raise ValueError(f"action_library: the dataset's actions have {seqs.shape[-1]} dims, the checkpoint's "
                         f"normalisation {normalizer.action_mean.shape[0]}")
    keep = np.arange(len(seqs))
    if max_sequences is not None and len(seqs) > max_sequences:
        keep = np.sort(np.random.default_rng(seed).choice(len(seqs), size=int(max_sequences), replace=False))
    seqs = seqs[keep]
    z = (seqs - normalizer.action_mean) / normalizer.action_std  # (L, span, A)
    sequences = torch.as_tensor(z.reshape(len(z), horizon, frameskip * z.shape[-1]), dtype=torch.float32)
    key_rows = None
    if keys:
        wanted: dict[int, list[tuple[int, int]]] = {}  # episode -> (library row, start frame)
        for row, j in enumerate(keep):
            ep, t = starts_of[j]
            wanted.setdefault(ep, []).append((row, t))
        key_rows = torch.empty(len(keep), 3 * KEY_SIZE * KEY_SIZE)
        for ep, rows in wanted.items():
            images = dataset.episode(ep, images=True).images  # (T, S, S, 3)
            key_rows[[r for r, _ in rows]] = frame_keys(images[[t for _, t in rows]])
    return ActionPrior(sequences, key_rows, source=str(getattr(dataset, "folder", "")) or None)


def check_prior_source(prior: str | Path, goals: str | Path | None) -> None:
    """Refuse an action prior read from the folder the goals are replayed from (the goals' own solutions)."""
    if goals is not None and Path(prior).expanduser().resolve() == Path(goals).expanduser().resolve():
        raise ValueError(f"action_prior={prior} is the goal dataset (dataset={goals}): its sequences include every "
                         f"goal's own solution. Give the training data's folder")

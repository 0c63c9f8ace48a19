"""Windows of a dataset: which frames a training or analysis sample holds, and gathering them a batch at a time.

A window is ``T`` frames taken every ``frameskip`` env steps from one episode. Its model-step actions are the
``frameskip`` env actions between consecutive window frames, concatenated (Push-T: 5 x 2 = 10 values). Frames are
addressed as rows of flat per-frame arrays (:class:`Frames`: episode i is rows ``offsets[i]:offsets[i+1]``):

- :func:`window_index`: every window of some episodes (starts every ``stride`` steps), what training iterates;
- :func:`validation_windows`: seeded random windows of the validation episodes, z-scored with a checkpoint's
  statistics, what the analyses and benchmarks read (the library's DataModule is not needed for them).

:class:`WindowSet` gathers a batch of windows with one vectorised NumPy index per field (memmap rows for
images/tokens), because per-item ``__getitem__`` + collate costs more than the data itself at thousands of
windows per second. ``ddpwm.datamodules.TrajectoryDataModule`` is the Lightning shell over these.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np
import torch
from torch.utils.data import Dataset

from ddpwm.data.cache import frame_offsets, resize_frames
from ddpwm.data.reader import TrajectoryDataset
from ddpwm.data.split import normalisation_stats, split_episodes

#: batch buffers kept per field for reuse (enough for the batches a training loop holds at once)
_POOL_SIZE = 4


def _free_refs() -> int:
    """The refcount ``sys.getrefcount(pool[i])`` reports for a pooled buffer that nobody else holds (measured
    with the same expression as in ``WindowSet._gather``, so it does not depend on interpreter details)."""
    pool = [np.empty(1)]
    for i in range(len(pool)):
        return sys.getrefcount(pool[i])


_FREE_REFS = _free_refs()


@dataclass
class Frames:
    """A dataset's per-frame vectors as flat rows: episode i is rows ``offsets[i]:offsets[i+1]``.

    ``action`` row r is the env action taken at frame row r (0 at an episode's last frame); ``proprio``,
    ``state`` as recorded. Episodes that were not read (:func:`read_frames` ``episodes=``) are zero rows.
    """

    offsets: np.ndarray  # (E+1,) int64
    lengths: np.ndarray  # (E,) int64
    action: np.ndarray  # (F, A) float32
    proprio: np.ndarray  # (F, P) float32
    state: np.ndarray  # (F, state_dim) float32

    def stats(self, episodes: np.ndarray) -> dict[str, list[float]]:
        """Action/proprio normalisation statistics of ``episodes`` (``ddpwm.data.split.normalisation_stats``)."""
        o, n = self.offsets, self.lengths
        a_rows = np.concatenate([np.arange(o[e], o[e] + n[e] - 1) for e in episodes])
        p_rows = np.concatenate([np.arange(o[e], o[e] + n[e]) for e in episodes])
        return normalisation_stats(self.action[a_rows], self.proprio[p_rows])

    def normalised(self, stats: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """The arrays a :class:`WindowSet` serves: action and proprio z-scored with ``stats``, state raw."""
        a_mean, a_std = np.float32(stats["action_mean"]), np.float32(stats["action_std"])
        p_mean, p_std = np.float32(stats["proprio_mean"]), np.float32(stats["proprio_std"])
        return {"action": (self.action - a_mean) / a_std, "proprio": (self.proprio - p_mean) / p_std,
                "state": self.state}


def read_frames(ds: TrajectoryDataset, episodes: np.ndarray | None = None) -> Frames:
    """The per-frame vectors of ``ds`` (no images), of every episode or only of ``episodes``."""
    offsets = frame_offsets(ds)
    lengths = np.asarray(ds.episode_lengths, np.int64)
    F = int(offsets[-1])
    frames = Frames(offsets, lengths, *(np.zeros((F, int(ds.meta[k])), np.float32)
                                        for k in ("action_dim", "proprio_dim", "state_dim")))
    for i in range(len(ds)) if episodes is None else np.unique(episodes):
        ep = ds.episode(int(i), images=False)
        o, n = offsets[i], lengths[i]
        frames.action[o:o + n - 1] = ep.actions
        frames.proprio[o:o + n] = ep.proprio
        frames.state[o:o + n] = ep.states
    return frames


def window_span(num_frames: int, frameskip: int) -> int:
    """Env steps (frames of an episode) a window of ``num_frames`` frames every ``frameskip`` steps covers."""
    return (num_frames - 1) * frameskip + 1


def window_rows(first: np.ndarray, num_frames: int, frameskip: int) -> tuple[np.ndarray, np.ndarray]:
    """Windows starting at frame rows ``first`` (W,) -> (W, T) frame rows and (W, T-1, frameskip) action rows.

    Action row r is the env action taken at frame row r, so a model step from window frame k to k+1 uses action
    rows ``frame_k + 0 ... frame_k + frameskip - 1``.
    """
    frames = first[:, None] + frameskip * np.arange(num_frames)[None]  # (W, T)
    actions = frames[:, :-1, None] + np.arange(frameskip)[None, None]  # (W, T-1, fs)
    return frames, actions


def window_index(offsets: np.ndarray, lengths: np.ndarray, episodes: np.ndarray, num_frames: int, frameskip: int,
                 stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Every window of ``episodes`` (starts every ``stride`` steps): (W, T) frame rows, (W, T-1, fs) action rows."""
    span = window_span(num_frames, frameskip)
    starts = [offsets[e] + np.arange(0, lengths[e] - span + 1, stride) for e in episodes if lengths[e] >= span]
    first = np.concatenate(starts).astype(np.int64) if starts else np.zeros(0, np.int64)
    return window_rows(first, num_frames, frameskip)


class WindowSet(Dataset):
    """Windows over flat per-frame arrays. ``ws[list_of_ids]`` returns a whole batch dict; ``ws[int]`` one window.

    ``labels``: per-window arrays (W,) served as they are (e.g. the episode and start of each window).
    Memmaps are kept as (path, shape, dtype) and opened lazily in each process, so the set pickles cheaply into
    DataLoader workers.
    """

    def __init__(self, frames: np.ndarray, actions: np.ndarray, arrays: dict[str, np.ndarray], frameskip: int,
                 visual: tuple | None = None, tokens: tuple | None = None,
                 episode_source: tuple[TrajectoryDataset, np.ndarray, int] | None = None,
                 token_dtype: str = "float16", labels: dict[str, np.ndarray] | None = None):
        self.frames, self.actions, self.arrays, self.frameskip = frames, actions, arrays, frameskip
        self.token_dtype = np.dtype(token_dtype)
        self.labels = labels or {}
        self._specs = {"visual": visual, "tokens": tokens}
        self._maps: dict[str, np.memmap] = {}
        self._pools: dict[str, list[np.ndarray]] = {}
        self._pid = os.getpid()
        self.episode_source = episode_source  # (dataset, frame offsets, image size): visual straight from MCAP

    def __len__(self) -> int:
        return len(self.frames)

    def _map(self, name: str) -> np.memmap:
        if self._pid != os.getpid():
            self._maps, self._pools, self._pid = {}, {}, os.getpid()
        if name not in self._maps:
            path, shape, dtype = self._specs[name]
            self._maps[name] = np.memmap(path, dtype=dtype, mode="r", shape=shape)
        return self._maps[name]

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_maps"], state["_pools"] = {}, {}
        return state

    def __getitem__(self, idx) -> dict[str, torch.Tensor]:
        single = np.ndim(idx) == 0
        ids = np.atleast_1d(np.asarray(idx, np.int64))
        fr = self.frames[ids]  # (B, T)
        B, T = fr.shape
        act = self.arrays["action"][self.actions[ids]]  # (B, T-1, fs, A)
        out = {
            "proprio": self.arrays["proprio"][fr],  # (B, T, P)
            "action": act.reshape(B, T - 1, act.shape[2] * act.shape[3]),  # (B, T-1, fs*A)
            "state": self.arrays["state"][fr],  # (B, T, state_dim)
        }
        flat = fr.reshape(-1)
        if self._specs["visual"] is not None:
            vis = self._gather("visual", flat)  # (B*T, 3, S, S) uint8
            out["visual"] = vis.reshape(B, T, *vis.shape[1:])  # (B, T, 3, S, S)
        elif self.episode_source is not None:
            out["visual"] = self._visual_from_mcap(flat).reshape(B, T, *self._visual_shape())
        if self._specs["tokens"] is not None:
            tok = self._gather("tokens", flat)  # (B*T, N, D) float16, as stored
            if tok.dtype != self.token_dtype:
                tok = tok.astype(self.token_dtype)
            out["tokens"] = tok.reshape(B, T, *tok.shape[1:])  # (B, T, N, D)
        out.update({k: v[ids] for k, v in self.labels.items()})
        batch = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in out.items()}
        return {k: v[0] for k, v in batch.items()} if single else batch

    def _gather(self, name: str, rows: np.ndarray) -> np.ndarray:
        """``memmap[rows]`` into a recycled buffer. A batch of tokens is tens of MB: a fresh allocation that big
        is a new mmap whose every page faults on first write, which costs as much as the copy itself. A pooled
        buffer is reused only once nothing else references it (its refcount is back to the pool's own)."""
        src = self._map(name)
        shape = (len(rows), *src.shape[1:])
        pool = self._pools.setdefault(name, [])
        for i in range(len(pool)):
            if pool[i].shape == shape and sys.getrefcount(pool[i]) == _FREE_REFS:
                return np.take(src, rows, axis=0, out=pool[i], mode="clip")
        buf = np.take(src, rows, axis=0, mode="clip")
        if len(pool) < _POOL_SIZE:
            pool.append(buf)
        return buf

    def _visual_shape(self) -> tuple[int, int, int]:
        size = self.episode_source[2]
        return (3, size, size)

    def _visual_from_mcap(self, rows: np.ndarray) -> np.ndarray:
        ds, offsets, size = self.episode_source
        out = np.zeros((len(rows), 3, size, size), np.uint8)
        pos = np.searchsorted(offsets, rows, side="right") - 1
        for p in np.unique(pos):
            sel = np.nonzero(pos == p)[0]
            out[sel] = resize_frames(ds.frames(int(p), rows[sel] - offsets[p]), size)
        return out


def validation_windows(
    data_dir: str | Path,
    meta: Mapping[str, Any],
    num_frames: int,
    samples: int,
    seed: int = 0,
    batch_size: int = 32,
    val_fraction: float = 0.1,
    split_seed: int = 42,
    episodes: tuple[int, int] | None = None,
) -> Iterator[dict[str, torch.Tensor]]:
    """``samples`` seeded windows of ``num_frames`` frames (every ``frameskip`` env steps) from the validation
    episodes of ``data_dir``, in batches: ``visual`` (B, T, 3, S, S) uint8 at the dataset's image size,
    ``proprio`` (B, T, P) and ``action`` (B, T-1, Da) z-scored with ``meta["stats"]``, ``state`` (B, T, state_dim),
    ``episode`` (B,), ``start`` (B,).

    ``meta`` is a checkpoint's hyperparameters (``data.env_id``, ``data.frameskip``, ``stats``). The validation
    episodes are the DataModule's (seeded split, ``val_fraction`` / ``split_seed`` of ``ddpwm/conf/data/default.yaml``);
    each window's episode and start are drawn with ``seed``, and the windows come ordered by episode.
    ``episodes=(a, b)`` draws from the dataset's episodes at positions a..b-1 instead (e.g. the planning episodes of
    an aggregated dataset, ``ddpwm.planning.aggregate``: another distribution of actions than the data policy's).
    """
    ds = TrajectoryDataset(data_dir)
    data = meta["data"]
    if ds.meta.get("env_id") != data["env_id"]:
        raise ValueError(f"dataset {data_dir} is of {ds.meta.get('env_id')!r}, the checkpoint of {data['env_id']!r}")
    fs = int(data["frameskip"])
    stats = meta.get("stats")
    if not stats:
        raise ValueError(f"checkpoint {meta.get('path')} holds no normalisation stats (hyper_parameters.stats)")
    if episodes is None:
        _, val = split_episodes(len(ds), val_fraction, split_seed)
    elif not 0 <= episodes[0] < episodes[1] <= len(ds):
        raise ValueError(f"episodes={episodes}: expected a range a:b with 0 <= a < b <= {len(ds)}, the episodes of "
                         f"{data_dir}")
    else:
        val = np.arange(*episodes)
    span = window_span(num_frames, fs)
    lengths = np.asarray(ds.episode_lengths)
    val = val[lengths[val] >= span]
    if val.size == 0:
        which = "validation episode" if episodes is None else f"episode at positions {episodes[0]}:{episodes[1]}"
        raise ValueError(f"{data_dir}: no {which} has the {span} frames a window of {num_frames} "
                         f"frames at frameskip {fs} needs")
    rng = np.random.default_rng(seed)
    eps = rng.choice(val, size=samples)
    starts = np.array([rng.integers(0, lengths[e] - span + 1) for e in eps], np.int64)
    order = np.argsort(eps, kind="stable")  # by episode: each batch reads each of its episodes once
    eps, starts = eps[order].astype(np.int64), starts[order]
    frames = read_frames(ds, eps)
    rows, actions = window_rows(frames.offsets[eps] + starts, num_frames, fs)
    windows = WindowSet(rows, actions, frames.normalised(stats), fs,
                        episode_source=(ds, frames.offsets, int(ds.meta["image_size"])),
                        labels={"episode": eps, "start": starts})
    for b in range(0, len(windows), batch_size):
        yield windows[list(range(b, min(b + batch_size, len(windows))))]

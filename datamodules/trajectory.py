"""``TrajectoryDataModule``: windows of frames, actions and proprio from a ddpwm MCAP dataset folder.

A window is ``T = num_hist + num_pred`` frames taken every ``frameskip`` env steps from one episode (windows
start at every ``window_stride``-th step). Its model-step actions are the ``frameskip`` env actions between
consecutive window frames, concatenated (Push-T: 5 x 2 = 10 values). Episodes are split into train/val with
a seeded permutation; action and proprio are z-scored per env dimension with training-split statistics, kept in
memory and also written to ``stats.json`` beside the shards (keyed by dataset fingerprint, split seed and val
fraction) when the folder is writable; a read-only dataset trains the same, without the file.

Batches are served whole: the sampler yields lists of window ids and :class:`WindowSet` gathers them with one
vectorised NumPy index per field (memmap rows for images/tokens), because per-item ``__getitem__`` + collate
costs more than the data itself at thousands of windows per second.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import sys
import warnings
from pathlib import Path
from typing import Any, Mapping

import lightning as L
import numpy as np
import torch
from torch.utils.data import BatchSampler, DataLoader, Dataset, RandomSampler, SequentialSampler

from ddpwm.data.cache import dataset_fingerprint, feature_cache, frame_offsets, image_cache, resize_frames
from ddpwm.data.reader import TrajectoryDataset
from ddpwm.data.split import normalisation_stats, split_episodes
from ddpwm.utils.io import atomic_write

log = logging.getLogger(__name__)

#: batch buffers kept per field for reuse (enough for the batches a training loop holds at once)
_POOL_SIZE = 4


def _free_refs() -> int:
    """The refcount ``sys.getrefcount(pool[i])`` reports for a pooled buffer that nobody else holds (measured
    with the same expression as in ``WindowSet._gather``, so it does not depend on interpreter details)."""
    pool = [np.empty(1)]
    for i in range(len(pool)):
        return sys.getrefcount(pool[i])


_FREE_REFS = _free_refs()


def window_index(offsets: np.ndarray, lengths: np.ndarray, episodes: np.ndarray, num_frames: int, frameskip: int,
                 stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Global frame rows of every window: (W, T) frame rows and (W, T-1, frameskip) action rows.

    Action row r is the env action taken at frame row r, so a model step from window frame k to k+1 uses action
    rows ``frame_k + 0 ... frame_k + frameskip - 1``.
    """
    span = (num_frames - 1) * frameskip + 1
    starts = [offsets[e] + np.arange(0, lengths[e] - span + 1, stride) for e in episodes if lengths[e] >= span]
    first = np.concatenate(starts).astype(np.int64) if starts else np.zeros(0, np.int64)
    frames = first[:, None] + frameskip * np.arange(num_frames)[None]  # (W, T)
    actions = frames[:, :-1, None] + np.arange(frameskip)[None, None]  # (W, T-1, fs)
    return frames, actions


class WindowSet(Dataset):
    """Windows over flat per-frame arrays. ``ws[list_of_ids]`` returns a whole batch dict; ``ws[int]`` one window.

    Memmaps are kept as (path, shape, dtype) and opened lazily in each process, so the set pickles cheaply into
    DataLoader workers.
    """

    def __init__(self, frames: np.ndarray, actions: np.ndarray, arrays: dict[str, np.ndarray], frameskip: int,
                 visual: tuple | None = None, tokens: tuple | None = None,
                 episode_source: tuple[TrajectoryDataset, np.ndarray, int] | None = None,
                 token_dtype: str = "float16"):
        self.frames, self.actions, self.arrays, self.frameskip = frames, actions, arrays, frameskip
        self.token_dtype = np.dtype(token_dtype)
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
            "action": act.reshape(B, T - 1, -1),  # (B, T-1, fs*A)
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


class TrajectoryDataModule(L.LightningDataModule):
    """Train/val windows of a ddpwm dataset folder; see the module docstring and docs/ARCHITECTURE.md (Data).

    Args:
        data_dir: dataset folder of MCAP shards.
        num_hist, num_pred: frames of history and to predict; a window holds ``num_hist + num_pred`` frames.
        frameskip: env steps between window frames (model step = frameskip env actions).
        batch_size: windows per batch.
        val_fraction, split_seed: the seeded episode split.
        num_workers: DataLoader workers (windows are gathered a batch at a time in each worker).
        encoder: an encoder following the contract (``image_size``, ``num_patches``, ``embed_dim``, ``cache_key()``),
            an encoder config for ``ddpwm.models.encoders.build_encoder`` (built only when ``use_cache`` needs it),
            or None. Sets the default image size, and with ``use_cache`` fills the feature cache.
        use_cache: serve ``tokens`` (B, T, N, D) from the feature cache (needs ``encoder``).
        token_dtype: dtype of the served tokens: ``float16`` (as cached; the model casts on its device, which
            halves the bytes per batch and skips a slow host-side conversion) or ``float32``.
        return_visual: also serve ``visual`` (default: True without the cache, False with it).
        image_size: size S of ``visual`` (default: ``encoder.image_size``, else the dataset's).
        image_cache: serve images from a uint8 frame memmap under the cache root (built once); False decodes
            them from the MCAP files per batch (slower, no disk beyond the dataset).
        cache_batch_size: frames per encoder call while filling the feature cache.
        cache_autocast: None lets the encoder pick its compute dtype (its ``dtype``, in its ``cache_key()``);
            True wraps it in bf16 autocast, False runs it as is (both also part of the cache key).
        strict: passed to :class:`~ddpwm.data.TrajectoryDataset`.
        window_stride: env steps between consecutive window starts.
        seed: seed of the training sampler's shuffling.
    """

    def __init__(
        self,
        data_dir: str,
        num_hist: int,
        num_pred: int = 1,
        frameskip: int = 1,
        batch_size: int = 32,
        val_fraction: float = 0.1,
        split_seed: int = 42,
        num_workers: int = 0,
        encoder: torch.nn.Module | Mapping[str, Any] | None = None,
        use_cache: bool = False,
        return_visual: bool | None = None,
        image_size: int | None = None,
        image_cache: bool = True,
        cache_batch_size: int = 64,
        cache_autocast: bool | None = None,
        token_dtype: str = "float16",
        strict: bool = True,
        window_stride: int = 1,
        seed: int = 0,
        pin_memory: bool = False,
        drop_last: bool = True,
        progress: bool = True,
    ):
        super().__init__()
        if num_hist < 1 or num_pred < 1 or frameskip < 1 or window_stride < 1:
            raise ValueError(f"num_hist, num_pred, frameskip and window_stride must be >= 1, got "
                             f"{num_hist}, {num_pred}, {frameskip}, {window_stride}")
        if use_cache and encoder is None:
            raise ValueError("use_cache=True needs an encoder to fill the feature cache")
        self.data_dir = Path(data_dir)
        self.num_hist, self.num_pred, self.frameskip = num_hist, num_pred, frameskip
        self.num_frames = num_hist + num_pred
        self.batch_size, self.val_fraction, self.split_seed = batch_size, val_fraction, split_seed
        self.num_workers, self.encoder, self.use_cache = num_workers, encoder, use_cache
        self.return_visual = (not use_cache) if return_visual is None else return_visual
        self._image_size = image_size
        self.image_cache, self.cache_batch_size, self.cache_autocast = image_cache, cache_batch_size, cache_autocast
        if token_dtype not in ("float16", "float32"):
            raise ValueError(f"token_dtype must be 'float16' or 'float32', got {token_dtype!r}")
        self.token_dtype = token_dtype
        self.strict, self.window_stride, self.seed = strict, window_stride, seed
        self.pin_memory, self.drop_last, self.progress = pin_memory, drop_last, progress
        self.dataset: TrajectoryDataset | None = None
        self.stats: dict[str, list[float]] | None = None
        self.train_set: WindowSet | None = None
        self.val_set: WindowSet | None = None

    # -- derived sizes (valid after setup) ------------------------------------------------------------------
    @property
    def meta(self) -> dict[str, Any]:
        return self.dataset.meta

    @property
    def image_size(self) -> int:
        if self._image_size is not None:
            return int(self._image_size)
        if isinstance(self.encoder, torch.nn.Module):
            return int(self.encoder.image_size)
        if self.encoder is not None:
            return int(self.encoder["image_size"])
        return int(self.meta["image_size"])

    @property
    def action_dim(self) -> int:
        """Model-step action width: frameskip * env action dim."""
        return self.frameskip * int(self.meta["action_dim"])

    @property
    def proprio_dim(self) -> int:
        return int(self.meta["proprio_dim"])

    # -- setup ---------------------------------------------------------------------------------------------
    def prepare_data(self) -> None:
        """Fill the frame/feature caches once (Lightning runs this on one process per node before ``setup``, so
        DDP ranks do not build the same cache side by side)."""
        ds = TrajectoryDataset(self.data_dir, strict=self.strict)
        self.dataset = self.dataset or ds  # image_size may come from its metadata
        if self.return_visual and self.image_cache:
            image_cache(ds, self.image_size, progress=self.progress)
        if self.use_cache:
            feature_cache(ds, self._built_encoder(), self.image_size, batch_size=self.cache_batch_size,
                          autocast=self.cache_autocast, progress=self.progress)

    def _built_encoder(self) -> torch.nn.Module:
        if not isinstance(self.encoder, torch.nn.Module):
            from ddpwm.models.encoders import build_encoder

            self.encoder = build_encoder(self.encoder)
        return self.encoder

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is not None:
            return
        ds = TrajectoryDataset(self.data_dir, strict=self.strict)
        self.dataset = ds
        offsets = frame_offsets(ds)
        lengths = np.asarray(ds.episode_lengths, np.int64)
        F, A = int(offsets[-1]), int(ds.meta["action_dim"])
        action = np.zeros((F, A), np.float32)  # row r: action taken at frame row r (last frame of an episode: 0)
        proprio = np.zeros((F, int(ds.meta["proprio_dim"])), np.float32)
        state = np.zeros((F, int(ds.meta["state_dim"])), np.float32)
        for i in range(len(ds)):
            ep = ds.episode(i, images=False)
            o = offsets[i]
            action[o:o + lengths[i] - 1] = ep.actions
            proprio[o:o + lengths[i]] = ep.proprio
            state[o:o + lengths[i]] = ep.states
        train_eps, val_eps = split_episodes(len(ds), self.val_fraction, self.split_seed)
        self.train_episodes, self.val_episodes = train_eps, val_eps
        self.stats = self._compute_stats(ds, train_eps, offsets, lengths, action, proprio)
        a_mean, a_std = np.float32(self.stats["action_mean"]), np.float32(self.stats["action_std"])
        p_mean, p_std = np.float32(self.stats["proprio_mean"]), np.float32(self.stats["proprio_std"])
        arrays = {"action": (action - a_mean) / a_std, "proprio": (proprio - p_mean) / p_std, "state": state}

        visual = tokens = source = None
        if self.return_visual and self.image_cache:
            mm = image_cache(ds, self.image_size, progress=self.progress)
            visual = (mm.filename, mm.shape, mm.dtype.str)
        elif self.return_visual:
            source = (ds, offsets, self.image_size)
        if self.use_cache:
            mm = feature_cache(ds, self._built_encoder(), self.image_size, batch_size=self.cache_batch_size,
                               autocast=self.cache_autocast, progress=self.progress)
            tokens = (mm.filename, mm.shape, mm.dtype.str)

        def make(eps):
            fr, ac = window_index(offsets, lengths, eps, self.num_frames, self.frameskip, self.window_stride)
            return WindowSet(fr, ac, arrays, self.frameskip, visual, tokens, source, self.token_dtype)

        self.train_set, self.val_set = make(train_eps), make(val_eps)
        span = (self.num_frames - 1) * self.frameskip + 1
        short = int((lengths < span).sum())
        if short:
            warnings.warn(f"{self.data_dir}: {short} of {len(ds)} episodes are shorter than a window "
                          f"({span} frames) and give no windows", stacklevel=2)
        if len(self.train_set) == 0:
            raise ValueError(f"{self.data_dir}: no training windows of {self.num_frames} frames every "
                             f"{self.frameskip} steps (episode lengths {sorted(set(lengths.tolist()))})")

    def _compute_stats(self, ds, train_eps, offsets, lengths, action, proprio) -> dict[str, list[float]]:
        """Per-dimension mean/std (unbiased, + 1e-6 as DINO-WM) of the training episodes' actions and proprio."""
        a_rows = np.concatenate([np.arange(offsets[e], offsets[e] + lengths[e] - 1) for e in train_eps])
        p_rows = np.concatenate([np.arange(offsets[e], offsets[e] + lengths[e]) for e in train_eps])
        stats = normalisation_stats(action[a_rows], proprio[p_rows])
        self._store_stats(ds, train_eps, stats)
        return stats

    def _store_stats(self, ds, train_eps, stats) -> None:
        """Add the statistics to ``stats.json`` beside the shards (atomically, for the analyses that read it).
        Training uses them from memory, so a folder that cannot be written (read-only) only skips the file."""
        path = self.data_dir / "stats.json"
        key = f"dataset={dataset_fingerprint(ds)}/split_seed={self.split_seed}/val_fraction={self.val_fraction}"
        entry = {**stats, "train_episodes": [ds.refs[e].index for e in train_eps]}
        try:
            table = json.loads(path.read_text()) if path.exists() else {}
        except (OSError, ValueError):
            table = {}
        if not isinstance(table, dict):
            table = {}
        if table.get(key) == entry:
            return
        table[key] = entry
        try:
            with atomic_write(path) as f:
                f.write(json.dumps(table, indent=1) + "\n")
        except OSError as e:
            read_only = e.errno in (errno.EROFS, errno.EACCES, errno.EPERM)
            log.log(logging.INFO if read_only else logging.WARNING, "normalisation statistics not stored in %s "
                    "(%s); they are used from memory", path, e.strerror or e)

    # -- loaders -------------------------------------------------------------------------------------------
    def _loader(self, ws: WindowSet, train: bool) -> DataLoader:
        if train:
            g = torch.Generator().manual_seed(self.seed)
            sampler = BatchSampler(RandomSampler(ws, generator=g), self.batch_size, drop_last=self.drop_last
                                   and len(ws) >= self.batch_size)
        else:
            sampler = BatchSampler(SequentialSampler(ws), self.batch_size, drop_last=False)
        # batch_size=None: each sampled "index" is a list of window ids that WindowSet gathers as one batch
        return DataLoader(ws, batch_size=None, sampler=sampler, num_workers=self.num_workers,
                          pin_memory=self.pin_memory, persistent_workers=self.num_workers > 0)

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, train=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, train=False)

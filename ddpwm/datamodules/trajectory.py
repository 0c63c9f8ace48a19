"""``TrajectoryDataModule``: the Lightning shell over the windows of a ddpwm MCAP dataset folder.

A window is ``T = num_hist + num_pred`` frames taken every ``frameskip`` env steps from one episode (windows
start at every ``window_stride``-th step; :mod:`ddpwm.data.windows`). Episodes are split into train/val with a
seeded permutation; action and proprio are z-scored per env dimension with training-split statistics, kept in
memory and also written to ``stats.json`` beside the shards (``ddpwm.data.split.store_stats``) when the folder
is writable; a read-only dataset trains the same, without the file.

Batches are served whole: the sampler yields lists of window ids and :class:`~ddpwm.data.windows.WindowSet`
gathers them with one vectorised NumPy index per field.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, Mapping

import lightning as L
import torch
from torch.utils.data import BatchSampler, DataLoader, RandomSampler, SequentialSampler

from ddpwm.data.cache import feature_cache, image_cache
from ddpwm.data.reader import TrajectoryDataset
from ddpwm.data.split import split_episodes, store_stats
from ddpwm.data.windows import WindowSet, read_frames, window_index, window_span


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
        frames = read_frames(ds)
        train_eps, val_eps = split_episodes(len(ds), self.val_fraction, self.split_seed)
        self.train_episodes, self.val_episodes = train_eps, val_eps
        # per-dimension mean/std (unbiased, + 1e-6 as DINO-WM) of the training episodes' actions and proprio
        self.stats = frames.stats(train_eps)
        store_stats(ds, train_eps, self.stats, self.split_seed, self.val_fraction)
        arrays = frames.normalised(self.stats)

        visual = tokens = source = None
        if self.return_visual and self.image_cache:
            mm = image_cache(ds, self.image_size, progress=self.progress)
            visual = (mm.filename, mm.shape, mm.dtype.str)
        elif self.return_visual:
            source = (ds, frames.offsets, self.image_size)
        if self.use_cache:
            mm = feature_cache(ds, self._built_encoder(), self.image_size, batch_size=self.cache_batch_size,
                               autocast=self.cache_autocast, progress=self.progress)
            tokens = (mm.filename, mm.shape, mm.dtype.str)

        def make(eps):
            fr, ac = window_index(frames.offsets, frames.lengths, eps, self.num_frames, self.frameskip,
                                  self.window_stride)
            return WindowSet(fr, ac, arrays, self.frameskip, visual, tokens, source, self.token_dtype)

        self.train_set, self.val_set = make(train_eps), make(val_eps)
        span = window_span(self.num_frames, self.frameskip)
        lengths = frames.lengths
        short = int((lengths < span).sum())
        if short:
            warnings.warn(f"{self.data_dir}: {short} of {len(ds)} episodes are shorter than a window "
                          f"({span} frames) and give no windows", stacklevel=2)
        if len(self.train_set) == 0:
            raise ValueError(f"{self.data_dir}: no training windows of {self.num_frames} frames every "
                             f"{self.frameskip} steps (episode lengths {sorted(set(lengths.tolist()))})")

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

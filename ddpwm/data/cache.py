"""Memory-mapped caches of a dataset's frames: resized images (uint8) and an encoder's patch tokens (float16).

Encoding every frame with a frozen DINOv2 every epoch dominates training time, so the tokens are computed once
per (dataset content, encoder ``cache_key()``, image size, compute dtype) and stored as one ``np.memmap`` of
shape (F, N, D), F = all frames of the dataset in episode order. A cache lives in
``$DDPWM_CACHE_DIR/<kind>/<key>/`` (default root ``~/.cache/ddpwm``) as ``data.bin`` + ``manifest.json``.
It is built in a temp folder and renamed into place when complete; on open the manifest's key fields and the
file size are checked, and anything stale or partial is rebuilt, never used.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, Callable, Iterator

import cv2
import numpy as np
import torch
from tqdm.auto import tqdm

from ddpwm.data.files import cache_root, file_digests
from ddpwm.data.reader import TrajectoryDataset
from ddpwm.utils.io import write_json_atomic

log = logging.getLogger(__name__)

CACHE_VERSION = 1


def file_digest(path: Path) -> str:
    """blake2b-160 of a file's bytes, memoised under the cache root by (path, size, mtime, inode) together with
    the sha256 the dataset manifest checks (:func:`ddpwm.data.files.file_digests`: one read gives both)."""
    return file_digests(path).blake2b


def dataset_fingerprint(ds: TrajectoryDataset) -> str:
    """Content fingerprint of the episodes a dataset serves: shard bytes + the episode list (after skips)."""
    h = hashlib.blake2b(digest_size=16)
    for shard in sorted({r.shard for r in ds.refs}):
        h.update(f"{shard.name}:{file_digest(shard)};".encode())
    h.update(json.dumps([r.index for r in ds.refs]).encode())
    return h.hexdigest()


def frame_offsets(ds: TrajectoryDataset) -> np.ndarray:
    """(E+1,) int64: episode i's frames are rows ``offsets[i]:offsets[i+1]`` of a frame cache."""
    return np.concatenate([[0], np.cumsum(ds.episode_lengths)]).astype(np.int64)


def resize_frames(images: np.ndarray, size: int) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, 3, size, size) uint8 with OpenCV INTER_AREA (no-op resize if already size)."""
    if images.shape[1:3] != (size, size):
        images = np.stack([cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA) for im in images])
    return np.ascontiguousarray(images.transpose(0, 3, 1, 2))


class MemmapCache:
    """One cache entry: a (shape, dtype) array in ``<root>/<kind>/<key>/data.bin`` described by a manifest.

    ``open_or_build(fill)`` returns a read-only memmap; ``fill(out)`` writes every row of a writable memmap.
    """

    def __init__(self, kind: str, key_fields: dict[str, Any], shape: tuple[int, ...], dtype: str):
        self.key_fields = {"cache_version": CACHE_VERSION, **key_fields, "shape": list(shape), "dtype": dtype}
        self.key = hashlib.blake2b(json.dumps(self.key_fields, sort_keys=True).encode(), digest_size=16).hexdigest()
        self.shape, self.dtype = tuple(shape), np.dtype(dtype)
        self.dir = cache_root() / kind / self.key
        self.data_path = self.dir / "data.bin"

    def status(self) -> str:
        """``"ok"``, ``"missing"`` or why the entry is unusable (``"stale: ..."`` / ``"partial: ..."``)."""
        if not self.dir.exists():
            return "missing"
        try:
            manifest = json.loads((self.dir / "manifest.json").read_text())
        except (OSError, ValueError) as e:
            return f"partial: no readable manifest ({e.__class__.__name__})"
        if manifest.get("key_fields") != self.key_fields or not manifest.get("complete"):
            return "stale: manifest does not match the requested key"
        want = int(np.prod(self.shape)) * self.dtype.itemsize
        size = self.data_path.stat().st_size if self.data_path.exists() else -1
        if size != want:
            return f"partial: data.bin has {size} bytes, expected {want}"
        return "ok"

    def open(self) -> np.memmap:
        return np.memmap(self.data_path, dtype=self.dtype, mode="r", shape=self.shape)

    def open_or_build(self, fill: Callable[[np.memmap], None]) -> np.memmap:
        status = self.status()
        if status == "ok":
            return self.open()
        if status != "missing":
            log.warning("feature cache %s is unusable (%s); rebuilding", self.dir, status)
        self.dir.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.dir.with_name(f".{self.key}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
        tmp.mkdir()
        try:
            out = np.memmap(tmp / "data.bin", dtype=self.dtype, mode="w+", shape=self.shape)
            fill(out)
            out.flush()
            del out
            write_json_atomic(tmp / "manifest.json", {"key_fields": self.key_fields, "complete": True})
            if self.dir.exists():
                shutil.rmtree(self.dir)
            os.replace(tmp, self.dir)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return self.open()


def frame_cache_entry(ds: TrajectoryDataset, image_size: int) -> MemmapCache:
    """The frame cache's entry for ``ds`` at ``image_size`` (built or not)."""
    key = {"dataset": dataset_fingerprint(ds), "image_size": int(image_size), "resize": "cv2.INTER_AREA"}
    return MemmapCache("frames", key, (int(frame_offsets(ds)[-1]), 3, image_size, image_size), "uint8")


def resized_episodes(ds: TrajectoryDataset, image_size: int) -> Iterator[np.ndarray]:
    """Each episode's frames of ``ds`` decoded and resized, (T, 3, S, S) uint8, in episode order."""
    for i in range(len(ds)):
        yield resize_frames(ds.episode(i).images, image_size)


def image_cache(ds: TrajectoryDataset, image_size: int, progress: bool = True) -> np.memmap:
    """All frames of ``ds`` as (F, 3, S, S) uint8 at ``image_size`` (INTER_AREA), cached."""
    offsets = frame_offsets(ds)
    cache = frame_cache_entry(ds, image_size)

    def fill(out):
        episodes = tqdm(resized_episodes(ds, image_size), total=len(ds), desc=f"caching frames at {image_size}px",
                        disable=not progress)
        for i, images in enumerate(episodes):
            out[offsets[i]:offsets[i + 1]] = images

    return cache.open_or_build(fill)


def frame_batches(ds: TrajectoryDataset, image_size: int, batch_size: int) -> Iterator[tuple[int, np.ndarray]]:
    """(first frame row, (b, 3, S, S) uint8) for consecutive runs of ``batch_size`` frames of ``ds`` in episode
    order, the last run shorter. Read from the frame cache when it is built, else decoded and resized episode by
    episode, so that encoding a large dataset needs no frame cache on disk beside its features."""
    offsets = frame_offsets(ds)
    cached = frame_cache_entry(ds, image_size)
    if cached.status() == "ok":
        frames = cached.open()
        for start in range(0, int(offsets[-1]), batch_size):
            yield start, np.array(frames[start:start + batch_size])
        return
    pending, start = [], 0
    for images in resized_episodes(ds, image_size):
        pending.append(images)
        buf = np.concatenate(pending) if len(pending) > 1 else pending[0]
        n = len(buf) - len(buf) % batch_size
        for j in range(0, n, batch_size):
            yield start + j, buf[j:j + batch_size]
        pending, start = ([buf[n:]] if n < len(buf) else []), start + n
    if pending:
        yield start, pending[0]


def feature_cache(
    ds: TrajectoryDataset,
    encoder: torch.nn.Module,
    image_size: int,
    batch_size: int = 64,
    autocast: bool | None = None,
    progress: bool = True,
) -> np.memmap:
    """All frames of ``ds`` encoded by ``encoder`` (``forward((B,3,S,S) uint8) -> (B,N,D)``) as an (F, N, D)
    float16 memmap. ``autocast``: None runs the encoder as it is configured (its own dtype, which its
    ``cache_key()`` names), True adds bf16 autocast on its device, False runs it as is; part of the key."""
    n_frames = int(frame_offsets(ds)[-1])
    device = next((p.device for p in encoder.parameters()), torch.device("cpu"))
    compute = {None: "encoder", True: "bfloat16-autocast", False: "as-is"}[autocast]
    key = {
        "dataset": dataset_fingerprint(ds),
        "encoder": str(encoder.cache_key()),
        "image_size": int(image_size),
        "compute": compute,
    }
    shape = (n_frames, int(encoder.num_patches), int(encoder.embed_dim))
    cache = MemmapCache("features", key, shape, "float16")

    def fill(out):
        was_training = encoder.training
        encoder.eval()
        ctx = torch.autocast(device.type, dtype=torch.bfloat16) if autocast is True else contextlib.nullcontext()
        batches = tqdm(frame_batches(ds, image_size, batch_size), total=-(-n_frames // batch_size),
                       desc=f"encoding frames ({encoder.cache_key()})", disable=not progress)
        with torch.inference_mode(), ctx:
            for start, images in batches:
                x = torch.from_numpy(images).to(device)  # (b, 3, S, S)
                z = encoder(x)  # (b, N, D)
                if tuple(z.shape[1:]) != shape[1:]:
                    raise ValueError(f"encoder {encoder.cache_key()} returned tokens of shape {tuple(z.shape)}, "
                                     f"expected (B, {shape[1]}, {shape[2]}) from num_patches/embed_dim")
                out[start:start + len(x)] = z.float().cpu().numpy().astype(np.float16)
        encoder.train(was_training)

    return cache.open_or_build(fill)

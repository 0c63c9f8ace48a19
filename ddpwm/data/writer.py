"""Write episodes into one MCAP shard of the ddpwm layout (see :mod:`ddpwm.data.format`), atomically."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from ddpwm.data import format as fmt
from ddpwm.utils.io import atomic_path

#: chunks also close at every episode end; this bounds a chunk inside an episode, so reading a few frames
#: (windows served straight from the MCAP files) decompresses about 0.5 MiB
CHUNK_SIZE = 512 * 2**10


def dataset_record(
    *,
    env_id: str,
    env_kwargs: dict[str, Any],
    image_size: int,
    frameskip: int,
    policy: str,
    seed: int | None,
    action_dim: int,
    proprio_dim: int,
    state_dim: int,
    dt_ns: int = fmt.DEFAULT_DT_NS,
    source: str = "ddpwm.data.collect",
) -> dict[str, Any]:
    """The ``ddpwm.dataset`` metadata dict (``format_version`` filled in)."""
    return {
        "format_version": fmt.FORMAT_VERSION,
        "env_id": env_id,
        "env_kwargs": dict(env_kwargs),
        "image_size": int(image_size),
        "frameskip": int(frameskip),
        "policy": policy,
        "seed": None if seed is None else int(seed),
        "action_dim": int(action_dim),
        "proprio_dim": int(proprio_dim),
        "state_dim": int(state_dim),
        "dt_ns": int(dt_ns),
        "source": source,
    }


class _Aborted(Exception):
    """Thrown into the atomic write of an aborted shard, so it deletes its temp file."""


class ShardWriter:
    """Write whole episodes into ``path``: data goes to a hidden temp file beside it
    (:func:`ddpwm.utils.io.atomic_path`), fsynced and renamed onto ``path`` by :meth:`close`; if the ``with``
    block raises (an error, or a signal turned into an exception), the temp file is deleted and ``path`` is never
    created. Both metadata records are sealed with their checksum (:func:`ddpwm.data.format.seal_record`).

    >>> with ShardWriter("shard_00000.mcap", meta) as w:  # doctest: +SKIP
    ...     w.add_episode(episode)
    """

    def __init__(self, path: str | os.PathLike, meta: dict[str, Any], compression: str = "zstd"):
        missing = [k for k in fmt.DATASET_FIELDS if k not in meta]
        if missing:
            raise ValueError(f"dataset metadata for {path} lacks fields {missing}")
        if compression not in ("zstd", "lz4"):
            raise ValueError(f"compression must be 'zstd' or 'lz4', got {compression!r}")
        self.path = Path(path)
        self.meta = dict(meta)
        self._closed = True  # until the temp file is open: nothing to abort
        self._atomic = atomic_path(self.path)
        self.tmp_path = self._atomic.__enter__()
        try:
            self._file = open(self.tmp_path, "wb")
        except BaseException:
            self._atomic.__exit__(_Aborted, _Aborted(), None)
            raise
        self._closed = False
        try:
            comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}[compression]
            self._writer = Writer(self._file, chunk_size=CHUNK_SIZE, compression=comp)
            self._writer.start(profile=fmt.PROFILE, library="ddpwm")
            self._writer.add_metadata(fmt.DATASET_RECORD, fmt.encode_record(fmt.seal_record(self.meta)))
            self._channels = {}
            for topic in fmt.TOPICS:
                cls = fmt.CompressedImage if topic == fmt.CAMERA_TOPIC else fmt.Float32Array
                schema_id = register_schema(self._writer, cls)
                self._channels[topic] = self._writer.register_channel(topic, "protobuf", schema_id)
        except BaseException:
            self.abort()
            raise
        self._clock = 0  # ns, the control clock of this shard
        self.episodes: list[dict[str, Any]] = []

    def add_episode(self, ep: fmt.Episode) -> dict[str, Any]:
        """Append one episode (validated against the dataset record); returns its ``ddpwm.episode`` record."""
        T = len(ep.images)
        S, dt = self.meta["image_size"], self.meta["dt_ns"]
        where = f"{self.path} episode {ep.index}"
        checks = {
            "images": (ep.images.shape, (T, S, S, 3)),
            "actions": (np.shape(ep.actions), (T - 1, self.meta["action_dim"])),
            "proprio": (np.shape(ep.proprio), (T, self.meta["proprio_dim"])),
            "states": (np.shape(ep.states), (T, self.meta["state_dim"])),
        }
        for field, (got, want) in checks.items():
            if tuple(got) != want:
                raise ValueError(f"{where}: {field} has shape {tuple(got)}, expected {want}")
        if ep.images.dtype != np.uint8:
            raise ValueError(f"{where}: images must be uint8, got {ep.images.dtype}")
        if T < 1:
            raise ValueError(f"{where}: an episode needs at least one frame")
        for field in ("actions", "proprio", "states"):
            if not np.all(np.isfinite(getattr(ep, field))):
                raise ValueError(f"{where}: {field} contain NaN or inf")
        start = self._clock
        for t in range(T):
            ts = start + t * dt
            self._write(fmt.CAMERA_TOPIC, fmt.encode_png(ep.images[t], ts), ts)
            self._write(fmt.PROPRIO_TOPIC, fmt.encode_vector(ep.proprio[t], ep.index, t, ts), ts)
            self._write(fmt.STATE_TOPIC, fmt.encode_vector(ep.states[t], ep.index, t, ts), ts)
            if t < T - 1:
                self._write(fmt.ACTION_TOPIC, fmt.encode_vector(ep.actions[t], ep.index, t, ts), ts)
        # close the chunk: an episode never shares a chunk with the next, so seeking to it reads only its own
        self._writer.flush()
        end = start + (T - 1) * dt
        record = {"index": int(ep.index), "length": T, "start_time": start, "end_time": end, "seed": ep.seed}
        self._writer.add_metadata(fmt.EPISODE_RECORD, fmt.encode_record(fmt.seal_record(record)))
        self.episodes.append(record)
        self._clock = end + 2 * dt  # a one-step gap on the clock between episodes
        return record

    def _write(self, topic: str, msg: Any, ts: int) -> None:
        self._writer.add_message(self._channels[topic], log_time=ts, data=msg.SerializeToString(), publish_time=ts)

    @property
    def frames(self) -> int:
        """Frames written so far."""
        return sum(r["length"] for r in self.episodes)

    def close(self) -> Path:
        """Finish the file (summary, indexes), fsync it and rename it onto ``path``."""
        if not self._closed:
            try:
                self._writer.finish()
                self._file.close()
            except BaseException:
                self.abort()
                raise
            self._closed = True
            self._atomic.__exit__(None, None, None)  # fsync, rename onto path, fsync the folder
        return self.path

    def abort(self) -> None:
        """Drop the temp file; ``path`` stays as it was."""
        if not self._closed:
            self._closed = True
            try:
                self._file.close()
            finally:
                self._atomic.__exit__(_Aborted, _Aborted(), None)

    def __enter__(self) -> "ShardWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_shard(path: str | os.PathLike, meta: dict[str, Any], episodes) -> Path:
    """Write an iterable of :class:`~ddpwm.data.format.Episode` into one shard atomically."""
    with ShardWriter(path, meta) as w:
        for ep in episodes:
            w.add_episode(ep)
    return Path(path)

"""Read a ddpwm dataset folder (MCAP shards, :mod:`ddpwm.data.format`) through the files' summaries and indexes.

Opening a dataset checks the shards against ``manifest.json`` (:mod:`ddpwm.data.manifest`: every listed shard
present with its size and sha256, no unlisted ``*.mcap``), then reads only each shard's summary and metadata
records (their checksums verified); ``episode(i)`` seeks to the chunks of episode i's time range. Damage is
reported as :class:`~ddpwm.data.format.DatasetFormatError` naming the file, episode and field; with
``strict=False`` damaged episodes and shards are skipped with one warning listing them. A folder without a
manifest (written before manifests existed) opens with one warning saying how to add one. The files are only
ever opened read-only and nothing is written into the folder (digests are memoised under the cache root).
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import SeekingReader

from ddpwm.data import format as fmt
from ddpwm.data import manifest as mf

_SCHEMAS = {topic: "ddpwm.Float32Array" for topic in fmt.VECTOR_TOPICS} | {fmt.CAMERA_TOPIC: "foxglove.CompressedImage"}


@dataclass(frozen=True)
class EpisodeRef:
    """Where an episode lives: its shard and its ``ddpwm.episode`` record."""

    shard: Path
    index: int
    length: int
    start_time: int
    end_time: int
    seed: int | None


def read_shard_index(path: Path, check_counts: bool = True) -> tuple[dict[str, Any], list[EpisodeRef]]:
    """Dataset record and episode records of one shard, checked against its summary (no message is read).
    ``check_counts``: also compare the per-channel message counts of the summary with the episode records."""
    try:
        with open(path, "rb") as f:
            reader = SeekingReader(f)
            summary = reader.get_summary()
            if summary is None:
                raise fmt.DatasetFormatError(f"{path}: no summary section (truncated or not finished)")
            records = [(m.name, m.metadata) for m in reader.iter_metadata()]
    except fmt.DatasetFormatError:
        raise
    except (McapError, OSError, ValueError, EOFError, KeyError, AssertionError) as e:
        raise fmt.DatasetFormatError(f"{path}: not a readable MCAP file (truncated or corrupt): {e!r}") from None
    metas = [fmt.decode_record(d, f"{path} record {n}") for n, d in records if n == fmt.DATASET_RECORD]
    if len(metas) != 1:
        raise fmt.DatasetFormatError(f"{path}: expected one {fmt.DATASET_RECORD!r} metadata record, found {len(metas)}")
    version = metas[0].get("format_version")
    if version not in fmt.SUPPORTED_VERSIONS:
        raise fmt.DatasetFormatError(
            f"{path}: unknown format_version {version!r}; this ddpwm reads {list(fmt.SUPPORTED_VERSIONS)}"
        )
    sealed = version >= fmt.CHECKSUM_VERSION
    meta = fmt.check_record(metas[0], fmt.DATASET_RECORD, str(path), required=sealed)
    missing = [k for k in fmt.DATASET_FIELDS if k not in meta]
    if missing:
        raise fmt.DatasetFormatError(f"{path}: {fmt.DATASET_RECORD} lacks fields {missing}")
    topics = {ch.topic: ch for ch in summary.channels.values()}
    for topic, schema_name in _SCHEMAS.items():
        if topic not in topics:
            raise fmt.DatasetFormatError(f"{path}: missing channel {topic!r} (field {topic.strip('/')})")
        schema = summary.schemas.get(topics[topic].schema_id)
        if schema is None or schema.name != schema_name:
            got = None if schema is None else schema.name
            raise fmt.DatasetFormatError(f"{path}: channel {topic!r} has schema {got!r}, expected {schema_name!r}")
    episodes = []
    for n, d in records:
        if n != fmt.EPISODE_RECORD:
            continue
        rec = fmt.decode_record(d, f"{path} record {n}")
        rec = fmt.check_record(rec, fmt.EPISODE_RECORD, f"{path} episode {rec.get('index')}", required=sealed)
        missing = [k for k in fmt.EPISODE_FIELDS if k not in rec]
        if missing:
            raise fmt.DatasetFormatError(f"{path}: an {fmt.EPISODE_RECORD} record lacks fields {missing}: {rec}")
        episodes.append(EpisodeRef(path, int(rec["index"]), int(rec["length"]), int(rec["start_time"]),
                                   int(rec["end_time"]), rec["seed"]))
    if check_counts and summary.statistics is not None:  # per-channel message counts, without reading one
        frames = sum(e.length for e in episodes)
        for topic, ch in topics.items():
            if topic not in _SCHEMAS:
                continue
            want = frames - len(episodes) if topic == fmt.ACTION_TOPIC else frames
            got = summary.statistics.channel_message_counts.get(ch.id, 0)
            if got != want:
                raise fmt.DatasetFormatError(f"{path}: field {topic.strip('/')}: {got} messages in the file, its "
                                             f"episode records need {want}")
    return meta, episodes


def verify_shard(path: Path) -> tuple[dict[str, Any], list[EpisodeRef]]:
    """:func:`read_shard_index` plus every message of every episode read and checked (what resuming a collection
    and building a manifest rely on); raises :class:`~ddpwm.data.format.DatasetFormatError` naming the shard."""
    meta, refs = read_shard_index(path)
    with open(path, "rb") as f:
        reader = SeekingReader(f, validate_crcs=True)
        for ref in refs:
            read_episode(reader, meta, ref, images=True)
    return meta, refs


class TrajectoryDataset:
    """The episodes of a dataset folder (``*.mcap`` shards, sorted by name), ordered by episode index.

    ``meta`` is the dataset record, ``manifest`` the folder's ``manifest.json`` (None without one);
    ``episode(i)`` returns the i-th :class:`~ddpwm.data.format.Episode`. ``strict=True`` raises on shards that do
    not match ``manifest.json`` (naming every one) and on the first damaged shard/episode; ``strict=False`` skips
    those shards, checks every remaining episode once at open time and drops the damaged ones, with one warning
    (``skipped`` lists them).
    """

    def __init__(self, folder: str | os.PathLike, strict: bool = True):
        self.folder = Path(folder)
        self.strict = strict
        if not self.folder.is_dir():
            raise FileNotFoundError(f"dataset folder {self.folder} does not exist")
        shards = sorted(self.folder.glob("*.mcap"))
        self.skipped: list[str] = []
        self._handles: dict[Path, tuple[Any, SeekingReader]] = {}
        self._pid = os.getpid()
        self.meta: dict[str, Any] | None = None
        self.manifest, bad = self._check_manifest(shards)
        listed = {} if self.manifest is None else {s["name"]: s for s in self.manifest["shards"]}
        shards = [s for s in shards if s.name not in bad]
        if not shards and not bad:
            raise FileNotFoundError(f"dataset folder {self.folder} holds no *.mcap shards")
        refs: list[EpisodeRef] = []
        first = None
        for shard in shards:
            try:
                # lenient mode checks every episode's messages below, so a miscount there drops one episode
                meta, eps = read_shard_index(shard, check_counts=strict)
                if self.meta is None:
                    self.meta, first = meta, shard
                elif diff := fmt.dataset_record_diff(meta, self.meta):
                    raise fmt.DatasetFormatError(f"{shard}: dataset record differs from {first.name}'s in fields "
                                                 f"{diff}")
                if shard.name in listed:
                    self._match_entry(shard, meta, eps, listed[shard.name])
            except fmt.DatasetFormatError as e:
                if strict:
                    raise
                self.skipped.append(f"{shard.name} (whole shard): {e}")
                continue
            refs.extend(eps)
        if self.meta is None:
            raise fmt.DatasetFormatError(f"{self.folder}: no readable shard:\n  " + "\n  ".join(self.skipped))
        refs.sort(key=lambda r: r.index)
        seen: dict[int, Path] = {}
        for r in refs:
            if r.index in seen:
                raise fmt.DatasetFormatError(f"{r.shard}: episode {r.index} also appears in {seen[r.index]}")
            seen[r.index] = r.shard
        if not strict:
            good = []
            for r in refs:
                try:
                    self._read(r, images=True)
                    good.append(r)
                except fmt.DatasetFormatError as e:
                    self.skipped.append(f"{r.shard.name} episode {r.index}: {e}")
            refs = good
        if self.skipped:
            warnings.warn(f"{self.folder}: skipped damaged data:\n  " + "\n  ".join(self.skipped), stacklevel=2)
        self.refs = refs

    def _check_manifest(self, shards: list[Path]) -> tuple[dict[str, Any] | None, set[str]]:
        """Read ``manifest.json`` and check the shards against it: problems raise (strict) or are added to
        ``skipped``. Returns the manifest (None without a usable one, warned) and the names of the shards to skip."""
        try:
            manifest = mf.read_manifest(self.folder)
        except fmt.DatasetFormatError as e:
            if self.strict:
                raise
            warnings.warn(f"{e}; opening the shards without it (strict=False)", stacklevel=3)
            return None, set()
        if manifest is None:
            warnings.warn(f"{self.folder} has no {mf.MANIFEST_NAME} (written before manifests existed), so a lost, "
                          f"truncated or altered shard cannot be detected; add one with {mf.add_command(self.folder)}",
                          stacklevel=3)
            return None, set()
        problems = mf.check_shards(self.folder, manifest, shards)
        if problems and self.strict:
            raise fmt.DatasetFormatError(f"{self.folder}: {len(problems)} shard(s) do not match {mf.MANIFEST_NAME}:"
                                         "\n  " + "\n  ".join(p.message for p in problems))
        self.skipped.extend(f"{p.name} ({p.kind}): {p.message}" for p in problems)
        if (note := mf.incomplete_note(self.folder, manifest)) is not None:
            warnings.warn(note, stacklevel=3)
        return manifest, {p.name for p in problems}

    def _match_entry(self, shard: Path, meta: dict[str, Any], eps: list[EpisodeRef], entry: dict[str, Any]) -> None:
        """A byte-identical shard whose records disagree with its entry means an edited manifest."""
        diff = fmt.dataset_record_diff(meta, self.manifest["dataset"])
        if diff:
            raise fmt.DatasetFormatError(f"{shard}: its {fmt.DATASET_RECORD} record differs from "
                                         f"{mf.MANIFEST_NAME}'s in fields {diff} (was the manifest edited?)")
        got = [e.index for e in eps]
        if got != entry["episodes"] or sum(e.length for e in eps) != entry["frames"]:
            raise fmt.DatasetFormatError(
                f"{shard}: holds {mf.format_indices(got)} ({sum(e.length for e in eps)} frames), "
                f"{mf.MANIFEST_NAME} lists {mf.format_indices(entry['episodes'])} ({entry['frames']} frames) "
                "(was the manifest edited?)")

    def __len__(self) -> int:
        return len(self.refs)

    @property
    def episode_lengths(self) -> list[int]:
        """Frames per episode, in dataset order."""
        return [r.length for r in self.refs]

    def episode(self, i: int, images: bool = True) -> fmt.Episode:
        """Episode at position i (0 <= i < len). ``images=False`` skips the PNG decoding (``images`` is then
        an empty (T, 0, 0, 3) array)."""
        if not 0 <= i < len(self.refs):
            raise IndexError(f"episode position {i} out of range for {len(self.refs)} episodes in {self.folder}")
        return self._read(self.refs[i], images=images)

    def __getitem__(self, i: int) -> fmt.Episode:
        return self.episode(i)

    def frames(self, i: int, steps) -> np.ndarray:
        """Frames ``steps`` of the episode at position i as (len(steps), S, S, 3) uint8, reading only the chunks
        of the time range they span."""
        ref = self.refs[i]
        steps = np.asarray(steps, np.int64)
        if steps.size == 0:
            raise ValueError("frames() needs at least one step")
        if steps.min() < 0 or steps.max() >= ref.length:
            raise IndexError(f"{ref.shard}: episode {ref.index}: steps {steps.tolist()} outside [0, {ref.length})")
        dt, S = self.meta["dt_ns"], self.meta["image_size"]
        want = {int(t): k for k, t in enumerate(steps)}
        out = np.zeros((len(steps), S, S, 3), np.uint8)
        found = set()
        where = f"{ref.shard}: episode {ref.index}"
        try:
            for _, _, m in self._reader(ref.shard).iter_messages(
                    topics=[fmt.CAMERA_TOPIC], start_time=ref.start_time + int(steps.min()) * dt,
                    end_time=ref.start_time + int(steps.max()) * dt + 1):
                step = (m.log_time - ref.start_time) // dt
                if step in want:
                    img = fmt.CompressedImage()
                    img.ParseFromString(m.data)
                    arr = fmt.decode_png(img.data)
                    if arr is None or arr.shape != (S, S, 3):
                        raise fmt.DatasetFormatError(f"{where}: field camera, step {step}: undecodable image")
                    for k in [k for k, t in enumerate(steps) if t == step]:
                        out[k] = arr
                    found.add(step)
        except fmt.DatasetFormatError:
            raise
        except Exception as e:
            raise fmt.DatasetFormatError(f"{where}: corrupt data (truncated or damaged chunk): {e!r}") from None
        if len(found) != len(want):
            raise fmt.DatasetFormatError(f"{where}: field camera: steps {sorted(set(want) - found)} missing")
        return out

    # -- reading -------------------------------------------------------------------------------------------
    def _reader(self, shard: Path) -> SeekingReader:
        if self._pid != os.getpid():  # forked or unpickled in a worker: never share file offsets
            self._handles, self._pid = {}, os.getpid()
        if shard not in self._handles:
            f = open(shard, "rb")
            self._handles[shard] = (f, SeekingReader(f, validate_crcs=True))
        return self._handles[shard][1]

    def close(self) -> None:
        for f, _ in self._handles.values():
            f.close()
        self._handles = {}

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_handles"] = {}
        return state

    def _read(self, ref: EpisodeRef, images: bool) -> fmt.Episode:
        try:
            reader = self._reader(ref.shard)
        except OSError as e:
            raise fmt.DatasetFormatError(f"{ref.shard}: episode {ref.index}: cannot open the shard: {e}") from None
        return read_episode(reader, self.meta, ref, images)


def read_episode(reader: SeekingReader, meta: dict[str, Any], ref: EpisodeRef, images: bool) -> fmt.Episode:
    """Episode ``ref`` from an open shard, every message checked against the layout."""
    T, S, dt = ref.length, meta["image_size"], meta["dt_ns"]
    where = f"{ref.shard}: episode {ref.index}"
    topics = list(fmt.TOPICS) if images else list(fmt.VECTOR_TOPICS)
    expected = {fmt.CAMERA_TOPIC: T, fmt.PROPRIO_TOPIC: T, fmt.STATE_TOPIC: T, fmt.ACTION_TOPIC: T - 1}
    vecs = {t: np.zeros((expected[t], meta[f]), np.float32) for t, f in fmt.VECTOR_TOPICS.items()}
    imgs = np.zeros((T, S, S, 3) if images else (T, 0, 0, 3), np.uint8)
    counts = dict.fromkeys(topics, 0)
    msg = fmt.Float32Array()
    try:
        for _, channel, m in reader.iter_messages(topics=topics, start_time=ref.start_time,
                                                  end_time=ref.end_time + 1):
            topic = channel.topic
            step, rem = divmod(m.log_time - ref.start_time, dt)
            field = topic.strip("/")
            if rem or not 0 <= step < expected[topic]:
                raise fmt.DatasetFormatError(f"{where}: field {field}: message at log time {m.log_time} is "
                                             f"off the episode's clock (step {step}, remainder {rem} ns)")
            counts[topic] += 1
            if topic == fmt.CAMERA_TOPIC:
                img = fmt.CompressedImage()
                img.ParseFromString(m.data)
                arr = fmt.decode_png(img.data)
                if arr is None or arr.shape != (S, S, 3):
                    got = None if arr is None else arr.shape
                    raise fmt.DatasetFormatError(f"{where}: field camera, step {step}: image decodes to "
                                                 f"{got}, expected ({S}, {S}, 3)")
                imgs[step] = arr
                continue
            msg.ParseFromString(m.data)
            row = np.asarray(msg.data, np.float32)
            width = vecs[topic].shape[1]
            if row.shape != (width,):
                raise fmt.DatasetFormatError(f"{where}: field {field}, step {step}: message has {row.size} "
                                             f"values, expected {width} ({fmt.VECTOR_TOPICS[topic]})")
            if msg.episode != ref.index or msg.step != step:
                raise fmt.DatasetFormatError(f"{where}: field {field}, step {step}: message is labelled "
                                             f"episode {msg.episode} step {msg.step}")
            if not np.all(np.isfinite(row)):
                raise fmt.DatasetFormatError(f"{where}: field {field}, step {step}: NaN or inf in {row.tolist()}")
            vecs[topic][step] = row
    except fmt.DatasetFormatError:
        raise
    except Exception as e:  # zstd/lz4 errors, CRC mismatches, short reads, protobuf DecodeError, ...
        raise fmt.DatasetFormatError(f"{where}: corrupt data (truncated or damaged chunk): {e!r}") from None
    for topic in topics:
        if counts[topic] != expected[topic]:
            raise fmt.DatasetFormatError(f"{where}: field {topic.strip('/')}: {counts[topic]} messages, "
                                         f"expected {expected[topic]} (episode length {T})")
    return fmt.Episode(index=ref.index, images=imgs, actions=vecs[fmt.ACTION_TOPIC],
                       proprio=vecs[fmt.PROPRIO_TOPIC], states=vecs[fmt.STATE_TOPIC], seed=ref.seed)

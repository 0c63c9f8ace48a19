"""The ddpwm trajectory layout on MCAP, format version 2 (version 1 still reads).

A dataset is a folder of MCAP shards (``*.mcap``); each shard holds whole episodes. Beside them,
``manifest.json`` (:mod:`ddpwm.data.manifest`) lists every shard with its size, sha256 and episodes, so a
missing, truncated, altered or foreign shard is found by name.

Channels (message encoding ``protobuf``, schemas stored in the file, so any MCAP tool decodes them):

==========  ==========================  ================================================================
topic       schema                      content
==========  ==========================  ================================================================
/camera     foxglove.CompressedImage    frame t as PNG (RGB, S x S), ``frame_id = "camera"``; T per episode
/proprio    ddpwm.Float32Array          proprioceptive vector of frame t, ``proprio_dim`` floats; T per episode
/state      ddpwm.Float32Array          full simulator state of frame t, ``state_dim`` floats; T per episode
/action     ddpwm.Float32Array          env action t (leads frame t to t+1), ``action_dim`` floats; T-1 per episode
==========  ==========================  ================================================================

``ddpwm.Float32Array`` is ``{google.protobuf.Timestamp timestamp = 1; uint32 episode = 2; uint32 step = 3;
repeated float data = 4;}`` (proto3, ``data`` packed: little-endian float32 on the wire).

Clock: log time = publish time = the control clock. Frame t of an episode starting at ``start_time`` is logged at
``start_time + t * dt_ns`` (``dt_ns`` = one control step, from the dataset record); action t shares frame t's time.
Episodes follow each other on the clock with a one-step gap, and the writer closes a chunk at every episode end,
so an episode's messages are exactly the chunks whose time range falls in ``[start_time, end_time]``.

Metadata records (every value is a JSON document, so numbers and dicts survive the ``str -> str`` map):

- ``ddpwm.dataset`` (one per shard, identical across the shards of a dataset): ``format_version``, ``env_id``,
  ``env_kwargs``, ``image_size``, ``frameskip``, ``policy``, ``seed``, ``action_dim``, ``proprio_dim``,
  ``state_dim``, ``dt_ns``, ``source``.
- ``ddpwm.episode`` (one per episode): ``index`` (dataset-wide), ``length`` (frames T), ``start_time``,
  ``end_time`` (log times of its first and last frame, ns), ``seed`` (env seed or null).

Both records also carry ``checksum``: the sha256 hex digest of the canonical JSON (:func:`canonical_json`) of
the record's other fields, decoded. MCAP protects chunks with CRCs but not metadata, so without it an edited
byte (``frameskip`` 5 -> 3) would read as valid data.

Versions: ``format_version`` 2 (written now) requires ``checksum`` in every record; version 1 (written before
checksums and manifests) has none and still reads, its integrity unchecked, which the reader's warning about
the missing manifest says. The two differ in nothing else, so a version-1 dataset resumed by a newer collect
may hold shards of both versions; comparisons between dataset records ignore ``format_version``.

Chunks are zstd-compressed with message indexes, so a reader seeks straight to an episode.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf import timestamp_pb2  # noqa: F401  (registers google/protobuf/timestamp.proto in the pool)

FORMAT_VERSION = 2
SUPPORTED_VERSIONS = (1, 2)
#: the first version whose records carry (and must carry) a checksum
CHECKSUM_VERSION = 2
CHECKSUM_FIELD = "checksum"

CAMERA_TOPIC = "/camera"
ACTION_TOPIC = "/action"
PROPRIO_TOPIC = "/proprio"
STATE_TOPIC = "/state"
TOPICS = (CAMERA_TOPIC, ACTION_TOPIC, PROPRIO_TOPIC, STATE_TOPIC)
#: vector channels -> the dataset-record field holding their width
VECTOR_TOPICS = {ACTION_TOPIC: "action_dim", PROPRIO_TOPIC: "proprio_dim", STATE_TOPIC: "state_dim"}

DATASET_RECORD = "ddpwm.dataset"
EPISODE_RECORD = "ddpwm.episode"
DATASET_FIELDS = (
    "format_version", "env_id", "env_kwargs", "image_size", "frameskip", "policy", "seed",
    "action_dim", "proprio_dim", "state_dim", "dt_ns", "source",
)
EPISODE_FIELDS = ("index", "length", "start_time", "end_time", "seed")
#: default control step: the planar tasks run at 10 Hz
DEFAULT_DT_NS = 100_000_000
PROFILE = "ddpwm"


def _float32_array_class():
    """Build ``ddpwm.Float32Array`` at import time (no protoc in the toolchain; the schema is four fields)."""
    pool = descriptor_pool.Default()
    name = "ddpwm.Float32Array"
    try:
        return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
    except KeyError:
        pass
    fdp = descriptor_pb2.FileDescriptorProto(name="ddpwm/Float32Array.proto", package="ddpwm", syntax="proto3")
    fdp.dependency.append("google/protobuf/timestamp.proto")
    msg = fdp.message_type.add(name="Float32Array")
    f = descriptor_pb2.FieldDescriptorProto
    msg.field.add(name="timestamp", number=1, type=f.TYPE_MESSAGE, label=f.LABEL_OPTIONAL,
                  type_name=".google.protobuf.Timestamp")
    msg.field.add(name="episode", number=2, type=f.TYPE_UINT32, label=f.LABEL_OPTIONAL)
    msg.field.add(name="step", number=3, type=f.TYPE_UINT32, label=f.LABEL_OPTIONAL)
    msg.field.add(name="data", number=4, type=f.TYPE_FLOAT, label=f.LABEL_REPEATED)
    pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


Float32Array = _float32_array_class()


class DatasetFormatError(ValueError):
    """A dataset file that does not follow this layout; the message names the file, episode and field."""


@dataclass
class Episode:
    """One trajectory. ``actions[t]`` leads from frame t to frame t+1."""

    index: int
    images: np.ndarray  # (T, S, S, 3) uint8
    actions: np.ndarray  # (T-1, A) float32
    proprio: np.ndarray  # (T, P) float32
    states: np.ndarray  # (T, state_dim) float32
    seed: int | None = None

    def __len__(self) -> int:
        return len(self.images)


def encode_record(fields: dict[str, Any]) -> dict[str, str]:
    """Metadata record values as JSON strings."""
    return {k: json.dumps(v) for k, v in fields.items()}


def canonical_json(fields: dict[str, Any]) -> str:
    """The byte-stable JSON a record checksum is computed over: keys sorted, no spaces, ASCII only."""
    return json.dumps(fields, sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def record_checksum(fields: dict[str, Any]) -> str:
    """sha256 hex digest of the canonical JSON of ``fields`` without their ``checksum``."""
    body = {k: v for k, v in fields.items() if k != CHECKSUM_FIELD}
    return hashlib.sha256(canonical_json(body).encode()).hexdigest()


def seal_record(fields: dict[str, Any]) -> dict[str, Any]:
    """``fields`` (as they will decode: tuples become lists) plus their ``checksum``, ready for
    :func:`encode_record`."""
    body = {k: json.loads(json.dumps(v)) for k, v in fields.items() if k != CHECKSUM_FIELD}
    return {**body, CHECKSUM_FIELD: record_checksum(body)}


def check_record(fields: dict[str, Any], name: str, where: str, required: bool) -> dict[str, Any]:
    """Verify a decoded record's ``checksum`` and return the record without it. ``required``: a record without
    one is an error (format version >= 2); otherwise (version 1) it is accepted unchecked."""
    body = {k: v for k, v in fields.items() if k != CHECKSUM_FIELD}
    if CHECKSUM_FIELD not in fields:
        if required:
            raise DatasetFormatError(
                f"{where}: metadata record {name!r} has no {CHECKSUM_FIELD!r} field, which format_version >= "
                f"{CHECKSUM_VERSION} requires (record: {canonical_json(body)}); "
                "it was rewritten by another tool: restore the shard or re-collect it")
        return body
    stored, computed = fields[CHECKSUM_FIELD], record_checksum(body)
    if stored != computed:
        raise DatasetFormatError(
            f"{where}: metadata record {name!r} fails its checksum: it holds {canonical_json(body)}, which hashes "
            f"to {computed}, but its checksum is {stored}; a field was edited or damaged after the shard was "
            "written, so none of its values can be trusted: restore the shard or re-collect it")
    return body


def dataset_record_diff(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """Fields in which two dataset records differ, ignoring ``format_version`` and ``checksum``."""
    skip = {"format_version", CHECKSUM_FIELD}
    return sorted(k for k in (set(a) | set(b)) - skip if a.get(k) != b.get(k))


def decode_record(data: dict[str, str], where: str) -> dict[str, Any]:
    """Inverse of :func:`encode_record`; ``where`` names the file/record in the error."""
    out = {}
    for k, v in data.items():
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError as e:
            raise DatasetFormatError(f"{where}: field {k!r} is not valid JSON ({v!r}): {e}") from None
    return out


def encode_png(image: np.ndarray, timestamp_ns: int) -> CompressedImage:
    """An RGB uint8 (S, S, 3) frame as a Foxglove ``CompressedImage`` (PNG, fast compression level)."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError(f"PNG encoding failed for an image of shape {image.shape}")
    msg = CompressedImage(frame_id="camera", data=buf.tobytes(), format="png")
    msg.timestamp.FromNanoseconds(timestamp_ns)
    return msg


def decode_png(data: bytes) -> np.ndarray | None:
    """PNG bytes -> RGB uint8 (H, W, 3), or None if the bytes are not a decodable image."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return None if img is None else img[..., ::-1]


def encode_vector(values: np.ndarray, episode: int, step: int, timestamp_ns: int) -> Float32Array:
    msg = Float32Array(episode=episode, step=step, data=np.asarray(values, np.float32).reshape(-1).tolist())
    msg.timestamp.FromNanoseconds(timestamp_ns)
    return msg

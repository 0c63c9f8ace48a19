"""Files of a dataset folder on disk: content digests memoised outside the folder, the mode new files get, and
moving a damaged shard aside.

Digests: hashing every shard at every open would cost a full read of the dataset, so :func:`file_digests`
keeps one record per file under the cache root (``$DDPWM_CACHE_DIR/digests``, default ``~/.cache/ddpwm``),
keyed by the file's absolute path, size, ``mtime_ns`` and inode: an unchanged file is hashed once, a rewritten or
replaced one again. The record never lives in the dataset folder, so a read-only dataset opens the same way;
failing to write a record only means the file is hashed again next time.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

from ddpwm.utils.io import is_temp_file, write_json_atomic

#: bytes read per block while hashing
_BLOCK = 1 << 22


def cache_root() -> Path:
    """``$DDPWM_CACHE_DIR`` or ``~/.cache/ddpwm``: the folder of every derived, rebuildable file of ddpwm."""
    return Path(os.environ.get("DDPWM_CACHE_DIR", "~/.cache/ddpwm")).expanduser()


@dataclass(frozen=True)
class Digests:
    """A file's sha256 (the manifest's checksum) and blake2b-160 (the feature caches' dataset fingerprint)."""

    sha256: str
    blake2b: str


def _stamp(path: Path) -> list:
    st = path.stat()
    return [str(path.resolve()), st.st_size, st.st_mtime_ns, st.st_ino]


def _memo_path(resolved: str) -> Path:
    return cache_root() / "digests" / (hashlib.blake2b(resolved.encode(), digest_size=16).hexdigest() + ".json")


def file_digests(path: str | os.PathLike) -> Digests:
    """Both digests of ``path``'s bytes, read in one pass, or from the record of an earlier pass while the file's
    (path, size, mtime_ns, inode) are unchanged."""
    path = Path(path)
    stamp = _stamp(path)
    memo = _memo_path(stamp[0])
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        rec = json.loads(memo.read_text())
        if rec["stamp"] == stamp:
            return Digests(str(rec["sha256"]), str(rec["blake2b"]))
    out = _hash_file(path)
    if _stamp(path) == stamp:  # the file did not change while it was read
        with contextlib.suppress(OSError):
            write_json_atomic(memo, {"stamp": stamp, "sha256": out.sha256, "blake2b": out.blake2b}, indent=None)
    return out


def _hash_file(path: Path) -> Digests:
    sha, blake = hashlib.sha256(), hashlib.blake2b(digest_size=20)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(_BLOCK), b""):
            sha.update(block)
            blake.update(block)
    return Digests(sha.hexdigest(), blake.hexdigest())


def sha256_file(path: str | os.PathLike) -> str:
    """sha256 hex digest of a file (memoised, see :func:`file_digests`)."""
    return file_digests(path).sha256


def move_aside(path: Path) -> Path:
    """Rename a damaged file to ``<name>.corrupt`` (``<name>.corrupt.2``, ... if taken) in its folder, where no
    reader globs for it; returns the new path. Nothing is deleted: the user decides what to do with it."""
    target = path.with_name(path.name + ".corrupt")
    n = 2
    while target.exists():
        target = path.with_name(f"{path.name}.corrupt.{n}")
        n += 1
    os.replace(path, target)
    return target


def stale_temp_files(folder: Path, names: tuple[str, ...]) -> list[Path]:
    """Leftover temp files (:func:`ddpwm.utils.io.is_temp_file`) of the files ``names`` (glob patterns, e.g.
    ``"shard_*.mcap"``) in ``folder``: what a killed writer leaves behind."""
    out = []
    for p in folder.iterdir():
        if p.is_file() and is_temp_file(p):
            base = p.name[1:].split(".tmp-")[0]
            if any(Path(base).match(pattern) for pattern in names):
                out.append(p)
    return sorted(out)

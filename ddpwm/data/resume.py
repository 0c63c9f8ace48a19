"""Resuming a dataset writer (``collect``, ``ingest``) in a folder that already holds some of its shards.

Leftover temp files of a killed run are removed (never a finished shard: those are renamed into place whole).
A shard already there is kept only if it fully checks out: its bytes match ``manifest.json`` when the manifest
lists it, and every message of every episode reads. A damaged one is moved aside to ``<name>.corrupt`` (no
reader globs for it, nothing is deleted) and written again. A readable shard made with other settings is an
error instead: that is the wrong output folder, not damage, and its data must not be replaced.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from ddpwm.data import format as fmt
from ddpwm.data import manifest as mf
from ddpwm.data.files import move_aside, stale_temp_files
from ddpwm.data.reader import read_shard_index, verify_shard

log = logging.getLogger(__name__)

#: files a dataset writer writes through temp files (see :func:`ddpwm.data.files.stale_temp_files`)
WRITTEN = ("*.mcap", mf.MANIFEST_NAME)


def remove_stale_temp_files(folder: Path) -> list[Path]:
    """Delete the temp files a killed writer left in ``folder``; returns them."""
    stale = stale_temp_files(folder, WRITTEN)
    for p in stale:
        p.unlink(missing_ok=True)
    if stale:
        log.info("removed %d temp file(s) of an interrupted run from %s: %s", len(stale), folder,
                 ", ".join(p.name for p in stale))
    return stale


def read_manifest_for_resume(folder: Path) -> dict[str, Any] | None:
    """The folder's manifest, or None if it has none or an unreadable one (logged: resuming rewrites it from the
    shards, each verified in full)."""
    try:
        return mf.read_manifest(folder)
    except fmt.DatasetFormatError as e:
        log.warning("%s; it will be rewritten from the shards, each checked in full", e)
        return None


def check_existing_shard(path: Path, meta: dict[str, Any], indices: list[int],
                         listed: dict[str, Any] | None) -> dict[str, Any] | None:
    """Verify a shard found where this run would write one.

    Returns its manifest entry when it is complete and made with the same settings (dataset record and planned
    episode ``indices``). Returns None after moving a damaged shard aside (unreadable, a message that does not
    read, or bytes that differ from ``listed``, its entry in the folder's manifest), so the caller writes it
    again. Raises ``ValueError`` naming what differs when it is a readable shard of other settings.
    """
    problem = mf.check_shard(path, listed) if listed is not None else None
    if problem is not None:
        return _damaged(path, problem.message)
    try:
        found, refs = read_shard_index(path)
    except fmt.DatasetFormatError as e:
        return _damaged(path, str(e))
    diff = fmt.dataset_record_diff(meta, found)
    if diff:
        raise ValueError(f"{path}: made with other settings (fields {diff}: {[found.get(k) for k in diff]} vs "
                         f"{[meta.get(k) for k in diff]}); use another output folder")
    if [r.index for r in refs] != list(indices):
        raise ValueError(f"{path}: holds episodes {[r.index for r in refs]}, this run plans {list(indices)} "
                         "(episodes/shard_size changed?); use the same settings or another output folder")
    try:
        verify_shard(path)
    except fmt.DatasetFormatError as e:
        return _damaged(path, str(e))
    return mf.shard_entry(path, [r.index for r in refs], sum(r.length for r in refs))


def _damaged(path: Path, why: str) -> None:
    aside = move_aside(path)
    log.warning("%s is damaged and is written again; moved it aside to %s. It failed because: %s",
                path.name, aside.name, why)
    return None

"""Safe file I/O shared by every writer and loader of the project: atomic writes and untrusted torch files.

``atomic_write(path)`` is the one way ddpwm writes a file that must never be seen half-written (checkpoints,
configs, results, statistics, manifests): the data goes to a hidden temp file in the same folder, is flushed and
fsynced, and is renamed onto ``path`` only when complete. On any error (disk full, a signal, a crash in the
writer) the temp file is removed and ``path`` keeps its previous content; a hard kill can leave only a hidden
``.<name>.tmp-*`` file, which no reader globs for.

``safe_torch_load(path, what)`` reads a torch file with ``weights_only=True`` and turns every failure into a
:class:`UnsafeOrBadFile` that names the file and what it was expected to be, without torch's suggestion to
retry with ``weights_only=False`` (which would run whatever code the file contains).
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import IO, Any, Iterator

#: prefix/suffix of the temp files ``atomic_write`` leaves behind only when the process is killed hard
TMP_PREFIX = "."
TMP_INFIX = ".tmp-"


class UnsafeOrBadFile(ValueError):
    """A torch file that is missing, unreadable, or refused by ``weights_only=True``; the message names it."""


def _read_umask() -> int:
    # os.umask can only be read by setting it: do that once, at import, rather than on every write, where it
    # would briefly make files created by other threads world-writable
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def new_file_mode() -> int:
    """The mode ``open(path, "w")`` gives a new file: 0o666 less the process's umask (read at import)."""
    return 0o666 & ~_UMASK


def temp_path_for(path: str | os.PathLike, keep_suffix: bool = False) -> Path:
    """Create an empty hidden temp file beside ``path`` (``.<name>.tmp-<pid>-<random>``) and return its path.

    It gets the mode a plain ``open(path, "w")`` would give (``mkstemp`` makes it private, 0o600), or ``path``'s
    own mode when ``path`` exists, so an atomic write changes a file's content and never its permissions.
    ``keep_suffix``: end it with ``path``'s suffix too, for writers that pick a format from it (OpenCV).
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f"{TMP_PREFIX}{path.name}{TMP_INFIX}{os.getpid()}-",
                               suffix=path.suffix if keep_suffix else "")
    try:
        mode = path.stat().st_mode & 0o7777 if path.exists() else new_file_mode()
        os.fchmod(fd, mode)
    finally:
        os.close(fd)
    return Path(tmp)


def is_temp_file(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a leftover temp file of :func:`atomic_write` (or of a writer using its naming)."""
    name = Path(path).name
    return name.startswith(TMP_PREFIX) and TMP_INFIX in name


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, fsync: bool = True, keep_suffix: bool = False) -> Iterator[Path]:
    """Yield a temp path beside ``path``; whatever the block writes there is renamed onto ``path`` on success.

    For writers that need a file name rather than a file object (``torch.save``, ``np.save``, libraries). On any
    exception the temp file is deleted and ``path`` is untouched. ``keep_suffix``: see :func:`temp_path_for`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path_for(path, keep_suffix=keep_suffix)
    try:
        yield tmp
        if fsync:
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    if fsync:
        _fsync_dir(path.parent)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w", fsync: bool = True, **open_kwargs) -> Iterator[IO]:
    """``with atomic_write(path) as f: f.write(...)``: ``path`` appears complete or not at all.

    ``mode`` is ``"w"`` (text) or ``"wb"`` (bytes).
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_write mode must be 'w' or 'wb', got {mode!r}")
    with atomic_path(path, fsync=False) as tmp:
        with open(tmp, mode, **open_kwargs) as f:
            yield f
            f.flush()
            if fsync:
                os.fsync(f.fileno())
    if fsync:
        _fsync_dir(Path(path).parent)


@contextlib.contextmanager
def folder_lock(path: str | os.PathLike) -> Iterator[None]:
    """``with folder_lock(path): ...`` holds an exclusive advisory lock (``flock``) on ``path``'s folder, so that
    processes doing a read-modify-write of files there (``ddpwm.utils.results.append_record``) take turns and no
    update is lost. Locking the folder leaves no lock file behind. Where ``fcntl`` is missing (Windows) it does
    nothing."""
    try:
        import fcntl
    except ImportError:  # no flock: single-writer use only
        yield
        return
    folder = Path(path).parent
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the lock


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically; returns ``path``."""
    with atomic_write(path) as f:
        f.write(text)
    return Path(path)


def write_json_atomic(path: str | os.PathLike, obj: Any, indent: int | None = 1) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically; returns ``path``."""
    return write_text_atomic(path, json.dumps(obj, indent=indent) + "\n")


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """sha256 hex digest of a file's bytes, read in chunks (for a memoised digest of dataset shards see
    ``ddpwm.data.files.file_digests``)."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


def safe_torch_load(path: str | os.PathLike, what: str = "torch file", map_location: Any = "cpu") -> Any:
    """``torch.load(path, weights_only=True)``; any failure raises :class:`UnsafeOrBadFile` naming ``path``.

    ``what`` says what the file should be (``"checkpoint (ckpt_path=)"``, ``"encoder weights
    (encoder.weights=)"``) so the message tells the user which setting pointed at it.
    """
    import pickle

    import torch

    path = Path(path)
    if not path.is_file():
        raise UnsafeOrBadFile(f"{what} {path} does not exist" + (" (it is a folder)" if path.is_dir() else ""))
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        if "GLOBAL" not in str(e):  # not a pickle of known objects at all: garbage bytes
            detail = [line.strip() for line in str(e).splitlines() if "operand" in line or "load key" in line]
            raise UnsafeOrBadFile(f"{what} {path} is not a readable torch file (truncated, corrupt or another"
                                  f" format{': ' + detail[0] if detail else ''})") from None
        # torch's message goes on with ways to allow the refused global or to drop weights_only; keep what it
        # refused and nothing of that advice
        lines = [line.strip() for line in str(e).splitlines() if "GLOBAL" in line or "Unsupported" in line]
        reason = lines[0] if lines else "an object that is not a tensor or plain container"
        for cut in (" Please ", " Check the recommended steps", " To load"):
            reason = reason.split(cut)[0]
        raise UnsafeOrBadFile(
            f"{what} {path} was refused: it is not a plain tensor/dict file that loads with weights_only=True"
            f" ({reason.rstrip('.')}). ddpwm does not load such files, since unpickling them can run code stored"
            f" in the file; if it is a torch file you trust, re-save its state dict as plain tensors"
            f" (see docs/RELIABILITY.md, 'Untrusted checkpoints')"
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError, KeyError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        first = f"{type(e).__name__}: {first}" if first else type(e).__name__
        raise UnsafeOrBadFile(
            f"{what} {path} is not a readable torch file (truncated, corrupt or another format): {first}"
        ) from None

"""Taichi runtime for the MPM tasks: one ``ti.init`` per process, quiet, offline, with a project kernel cache.

Taichi facts this module encodes (found by probing this project's machines):

- ``ti.init`` must run once per process, before any field is created; :func:`ti_init` is idempotent and
  every simulator calls it, so user code never has to.
- ``TI_SKIP_VERSION_CHECK=ON`` (no network call) and ``ENABLE_TAICHI_HEADER_PRINT=0`` (no banner) must be set
  before ``import taichi``; this module sets them (unless the user did) and then imports it. ``ti.init``
  also prints ``[Taichi] Starting on arch=...`` unconditionally; :func:`ti_init` swallows that line.
- Compiled kernels are cached under ``$DDPWM_CACHE_DIR/taichi`` (default ``~/.cache/ddpwm/taichi``), so only
  the first process on a machine pays the compile time.
- A child forked from a process that ran ``ti.init`` hangs on its first kernel launch. Data collection with
  several workers must therefore start them with ``multiprocessing.get_context("spawn")``;
  :func:`check_process` turns the hang into a ``RuntimeError``.
- With several CPU threads, float atomics in the particle-to-grid scatter run in a different order each
  time, so runs of parallel kernels are not bit-identical. ``deterministic=True`` uses one CPU thread (tests
  use it). The simulator's default CPU path (all substeps in one serial kernel) is bit-identical anyway;
  the per-substep parallel path (GPUs, ``fuse_substeps=False``) is not.
"""

from __future__ import annotations

import atexit
import contextlib
import io
import os
from dataclasses import asdict, dataclass
from pathlib import Path

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")

import taichi as ti  # noqa: E402  (the two variables above must be set first)

#: accepted values of the ``arch`` setting
ARCHS = ("cpu", "cuda", "vulkan", "auto")


@dataclass(frozen=True)
class TaichiSettings:
    """How this process initialised Taichi (what :func:`ti_init` returns)."""

    arch: str  # the backend actually running: "x64", "arm64", "cuda", "vulkan", ...
    requested: str  # the ``arch`` setting that was asked for
    deterministic: bool
    num_threads: int | None  # CPU threads (None = Taichi's default, all cores)
    cache_dir: str
    pid: int

    @property
    def is_cpu(self) -> bool:
        return self.arch in ("x64", "arm64")


_SETTINGS: TaichiSettings | None = None


def cache_dir() -> Path:
    """The Taichi kernel cache folder: ``$DDPWM_CACHE_DIR/taichi`` (default ``~/.cache/ddpwm/taichi``)."""
    root = os.environ.get("DDPWM_CACHE_DIR") or str(Path.home() / ".cache" / "ddpwm")
    return Path(root).expanduser() / "taichi"


def ti_init(arch: str = "cpu", deterministic: bool = False, num_threads: int | None = None) -> TaichiSettings:
    """Initialise Taichi once for this process and return the settings in force.

    ``arch``: ``cpu``, ``cuda``, ``vulkan`` or ``auto`` (a GPU when there is one, else the CPU).
    ``deterministic``: one CPU thread, so runs are bit-identical. ``num_threads``: CPU threads otherwise.
    A later call returns the first call's settings (Taichi cannot be re-initialised under live fields); it
    raises ``RuntimeError`` when it asks for another backend, or for determinism on a GPU. A deterministic
    request after a multi-threaded CPU init is accepted: the simulator then keeps to its serial (fused)
    kernels, which are bit-identical whatever the thread count (see ``MPMSimulator``).
    """
    global _SETTINGS
    if arch not in ARCHS:
        raise ValueError(f"taichi arch must be one of {ARCHS}, got {arch!r}")
    if _SETTINGS is None:
        _SETTINGS = _adopt_external_init()
    if _SETTINGS is not None:
        check_process()
        if arch != "auto" and arch != _SETTINGS.requested and not (arch == "cpu" and _SETTINGS.is_cpu):
            raise RuntimeError(
                f"taichi already runs on {_SETTINGS.arch} (requested {_SETTINGS.requested!r}) in this process; "
                f"cannot switch to {arch!r}"
            )
        if deterministic and not _SETTINGS.is_cpu:
            raise RuntimeError(
                f"deterministic=True needs the CPU backend; taichi runs on {_SETTINGS.arch} in this process"
            )
        return _SETTINGS
    if deterministic and arch not in ("cpu", "auto"):
        raise ValueError(f"deterministic=True needs the CPU backend, got arch={arch!r}")
    named = {"cpu": ti.cpu, "cuda": ti.cuda, "vulkan": ti.vulkan}
    ti_arch = named[arch] if arch in named else (ti.cpu if deterministic else _best_gpu())
    threads = 1 if deterministic else num_threads
    kwargs = {"cpu_max_num_threads": threads} if threads else {}
    folder = cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    banner = io.StringIO()
    try:
        with contextlib.redirect_stdout(banner):  # ti.init prints "[Taichi] Starting on arch=..." unconditionally
            ti.init(
                arch=ti_arch,
                default_fp=ti.f32,
                offline_cache=True,
                offline_cache_file_path=str(folder),
                log_level=ti.WARN,
                random_seed=0,
                enable_fallback=False,
                **kwargs,
            )
    except RuntimeError as err:
        raise RuntimeError(f"taichi backend {arch!r} is not available here ({err}); use arch='cpu' or 'auto'") from err
    atexit.register(_finish, os.getpid())
    from taichi.lang import impl

    running = str(impl.current_cfg().arch).split(".")[-1]
    _SETTINGS = TaichiSettings(
        arch=running,
        requested=arch,
        deterministic=deterministic,
        num_threads=threads,
        cache_dir=str(folder),
        pid=os.getpid(),
    )
    return _SETTINGS


def _adopt_external_init() -> TaichiSettings | None:
    """Settings of a ``ti.init`` that user code ran itself (re-initialising would drop its fields), or None."""
    from taichi.lang import impl

    if impl.get_runtime().prog is None:
        return None
    cfg = impl.current_cfg()
    running = str(cfg.arch).split(".")[-1]
    threads = int(cfg.cpu_max_num_threads)
    return TaichiSettings(
        arch=running,
        requested="cpu" if running in ("x64", "arm64") else running,
        deterministic=threads == 1,
        num_threads=threads,
        cache_dir=str(cfg.offline_cache_file_path),
        pid=os.getpid(),
    )


def _best_gpu():
    """CUDA, else Vulkan, else the CPU. Probes only these two: probing OpenGL (part of ``ti.gpu``) crashes the
    process on machines without a GPU driver; the probe's missing-library warnings are silenced."""
    from taichi._logging import set_logging_level
    from taichi.lang.misc import is_arch_supported

    set_logging_level("error")
    try:
        return next((a for a in (ti.cuda, ti.vulkan) if is_arch_supported(a)), ti.cpu)
    finally:
        set_logging_level("warn")


def _finish(pid: int) -> None:
    """At exit of the initialising process, shut Taichi down so it writes its kernel cache to disk (without
    this, processes that keep simulators alive until exit, e.g. pytest, never write it)."""
    if os.getpid() == pid:
        ti.reset()


def settings() -> TaichiSettings | None:
    """The settings of this process's ``ti.init``, or None before :func:`ti_init`."""
    return _SETTINGS


def check_process() -> None:
    """Raise ``RuntimeError`` in a child forked after ``ti.init`` (its kernels would hang)."""
    if _SETTINGS is not None and _SETTINGS.pid != os.getpid():
        raise RuntimeError(
            f"taichi was initialised in process {_SETTINGS.pid} and this is its forked child {os.getpid()}; "
            "taichi kernels hang after fork: start workers with multiprocessing.get_context('spawn')"
        )


def describe() -> dict:
    """The settings as a plain dict (for logs and benchmark output)."""
    return asdict(_SETTINGS) if _SETTINGS is not None else {}

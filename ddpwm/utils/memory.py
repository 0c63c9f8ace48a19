"""Host memory reuse for fixed-size inference batches.

glibc serves every allocation above its mmap threshold (128 KB, adapting up to 32 MB) with fresh pages from the
kernel and returns them when freed, so each large activation of a model step (a DDP-WM step at batch 300 allocates
tensors of ~100 MB) is page-faulted in again on every call. ``keep_host_memory()`` raises the mmap and trim
thresholds so that freed blocks stay in the heap and the next step of the same batch reuses them, which is what
preallocated buffers would give without changing any model code. Measured on this project's 2-core Xeon: a bf16
DDP-WM step 1.3-1.45x faster at batch 32 and 300 (docs/benchmarks.md). The process keeps the memory it has
used (its resident size does not shrink back); elsewhere than glibc it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_LIMIT = 2**31 - 1
_applied = False


def keep_host_memory() -> bool:
    """Keep freed host memory in the process for reuse (glibc ``mallopt``); idempotent. True when in effect."""
    global _applied
    if _applied:
        return True
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    _applied = bool(mallopt(_M_MMAP_THRESHOLD, _LIMIT)) and bool(mallopt(_M_TRIM_THRESHOLD, _LIMIT))
    return _applied

"""Process memory settings that make repeated rollouts cheaper.

A Table-1 training rollout allocates a few large time-major buffers (the histories BPTT needs,
55 MB for V_F at batch 16 x 80 steps). glibc serves blocks above its mmap threshold (at most
32 MB by default) with fresh ``mmap`` pages, so every call page-faults and zeroes them again:
about 35,000 minor faults and 20% of a training epoch's CPU time on the project's machine
(``scripts/benchmark.py``). :func:`keep_freed_memory` raises the threshold so that those blocks
come from the heap and are reused from one call to the next. The process's peak memory does not
change; memory freed after the peak is kept for reuse instead of being returned to the system.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_done: bool | None = None


def keep_freed_memory(threshold_bytes: int = 1 << 30) -> bool:
    """Serve allocations below ``threshold_bytes`` from the heap and keep freed memory (glibc only).

    Runs once per process; later calls return the first result. Set the environment variable
    ``PVMDNN_KEEP_FREED_MEMORY=0`` to leave the allocator alone.

    Returns:
        Whether the setting was applied (False on other C libraries or when turned off).
    """
    global _done
    if _done is not None:
        return _done
    _done = False
    if os.environ.get("PVMDNN_KEEP_FREED_MEMORY", "1") == "0" or not sys.platform.startswith("linux"):
        return _done
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (e.g. musl has no mallopt)
        return _done
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    threshold = int(min(threshold_bytes, 2**31 - 1))
    _done = bool(mallopt(_M_MMAP_THRESHOLD, threshold)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))
    return _done

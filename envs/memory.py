"""Keep the resident memory of long CTT rollouts flat (glibc's malloc).

glibc serves a ``malloc`` of at least its *mmap threshold* with a fresh ``mmap`` and
returns it to the system on ``free``; smaller blocks come from the heap. The threshold
starts at 128 KiB and grows *dynamically* to the size of the largest mmapped block ever
freed (up to 32 MiB). The CTT's activations are large tensors whose sizes change with
the scenes' agents and lanes, so after the first few re-plans they all land on the heap,
which they fragment: freed blocks stay resident, and a long CTT rollout's resident
memory grows without any Python object leaking. ``malloc_trim(0)`` after a step hands
the free pages inside the heap back to the system (the measurements behind this choice
are in docs/PERFORMANCE.md, "Heap fragmentation"), so
:class:`~ctt_rl.envs.core.DrivingCore` calls :func:`trim_heap` after every step that ran
a CTT. It does nothing where the C library is not glibc, or when
``CTT_RL_MALLOC=default`` asks to leave the allocator alone.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from typing import Any

__all__ = ["heap_trimming", "trim_heap"]

_trim: Any = None  # the C function once looked up; False where there is none


def _lookup() -> Any:
    if not sys.platform.startswith("linux") or os.environ.get("CTT_RL_MALLOC", "") == "default":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.gnu_get_libc_version  # noqa: B018  (glibc only)
        fn = libc.malloc_trim
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return fn


def heap_trimming() -> bool:
    """Whether :func:`trim_heap` trims in this process (glibc, not switched off)."""
    global _trim
    if _trim is None:
        _trim = _lookup()
    return _trim is not False


def trim_heap() -> None:
    """Return the heap's free pages to the system (``malloc_trim(0)``; module doc)."""
    if heap_trimming():
        _trim(0)

"""Keep the resident memory of long CTT rollouts flat (glibc's malloc).

glibc serves a ``malloc`` of at least its *mmap threshold* with a fresh ``mmap`` and
returns it to the system on ``free``; smaller blocks come from the heap. The threshold
starts at 128 KiB and grows *dynamically* to the size of the largest mmapped block ever
freed (up to 32 MiB). The CTT's activations are large tensors whose sizes change with
the scenes' agents and lanes, so after the first few re-plans they all land on the heap,
which they fragment: ``ctt-rl bench --soak --soak-steps 12800`` (B = 64, CTT traffic)
grew from 710 MB (first 10 %) to 1 054 MB (last 10 %), +48 %, without any Python object
leaking. With the threshold pinned at 64 KiB the same soak stayed at 439 → 444 MB
(+1.3 %).

:func:`pin_mmap_threshold` pins it (``mallopt(M_MMAP_THRESHOLD, ...)``, which also stops
the dynamic adjustment). :class:`~ctt_rl.envs.core.DrivingCore` calls it once per
process when it runs a CTT. It does nothing where the C library is not glibc, when the
user set ``MALLOC_MMAP_THRESHOLD_`` (glibc's own knob, which then wins) or when
``CTT_RL_MALLOC=default`` asks to leave the allocator alone.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

__all__ = ["MMAP_THRESHOLD", "pin_mmap_threshold"]

MMAP_THRESHOLD = 64 * 1024
"""Bytes from which an allocation gets its own ``mmap`` once pinned."""

_M_MMAP_THRESHOLD = -3  # <malloc.h>
_pinned: bool | None = None


def pin_mmap_threshold(threshold: int = MMAP_THRESHOLD) -> bool:
    """Pin glibc's mmap threshold at ``threshold`` bytes, once per process (module doc).

    Args:
        threshold: bytes; glibc accepts up to 32 MiB on 64-bit systems.

    Returns:
        Whether the threshold is pinned by this call or an earlier one.
    """
    global _pinned
    if _pinned is not None:
        return _pinned
    _pinned = False
    if (
        not sys.platform.startswith("linux")
        or "MALLOC_MMAP_THRESHOLD_" in os.environ
        or os.environ.get("CTT_RL_MALLOC", "") == "default"
    ):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # noqa: B018  (glibc only; musl has a no-op mallopt)
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    _pinned = mallopt(_M_MMAP_THRESHOLD, int(threshold)) == 1
    return _pinned

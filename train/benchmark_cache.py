"""The benchmark's on-disk cache of runs and evaluations: one JSON file per result."""

from __future__ import annotations

import contextvars
import json
from pathlib import Path
from typing import Any

from ctt_rl.data.dataset import atomic_write_bytes

__all__ = ["CACHED_ONLY", "NotCached", "cached"]


class NotCached(LookupError):
    """A run that :func:`~ctt_rl.train.benchmark.results` finds unbuilt (it builds nothing)."""


CACHED_ONLY = contextvars.ContextVar("cached_only", default=False)
"""Set by :func:`~ctt_rl.train.benchmark.results`: a run missing from the cache raises
:class:`NotCached`."""


def cached(path: Path, make: Any) -> dict:
    """``path``'s JSON, or ``make()``'s result written there (atomically) and returned.

    Raises:
        NotCached: ``path`` missing while :data:`CACHED_ONLY` is set.
    """
    if path.is_file():
        return json.loads(path.read_text())
    if CACHED_ONLY.get():
        raise NotCached(str(path))
    res = make()
    atomic_write_bytes(path, json.dumps(res, default=float).encode())
    return res

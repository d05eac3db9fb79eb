"""The CTT the environments run, loaded once per process and checkpoint."""

from __future__ import annotations

import functools
from typing import Any

from ctt_rl.pretrained import load_pretrained

__all__ = ["shared_model"]


@functools.lru_cache(maxsize=4)
def shared_model(checkpoint: str | None) -> Any:
    """The CTT of ``checkpoint`` (``None``: the shipped one) in eval mode, cached.

    Every environment of a process that names the same checkpoint shares one model.
    """
    model = load_pretrained(checkpoint)
    model.eval()
    return model

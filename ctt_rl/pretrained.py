"""The shipped CTT checkpoint (none is shipped yet)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

__all__ = ["PRETRAINED_PATH", "load_pretrained"]

PRETRAINED_PATH = Path(__file__).parent / "checkpoints" / "ctt_default.pt"
"""Where the package's default checkpoint lives."""


def load_pretrained(path: str | os.PathLike | None = None, map_location: Any = "cpu"):
    """Load the shipped checkpoint (or ``path``) as a :class:`~ctt_rl.model.ctt.CTT`.

    Args:
        path: a checkpoint file; default :data:`PRETRAINED_PATH`.
        map_location: where to put the weights.

    Returns:
        The network, in eval mode.

    Raises:
        FileNotFoundError: if the file does not exist, saying how to make one.
        CheckpointError: if it exists but is corrupt or inconsistent.
    """
    from ctt_rl.model.checkpoint import load_model

    target = Path(path) if path is not None else PRETRAINED_PATH
    if not target.is_file():
        raise FileNotFoundError(
            f"no shipped checkpoint at {target}; train one with "
            "`ctt-rl train-ctt --data DIR [DIR ...] --val DIR --out OUT --steps N` and pass "
            f"--ckpt OUT/ckpt_last.pt (or copy it to {target})"
        )
    return load_model(target, map_location=map_location)

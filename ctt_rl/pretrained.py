"""The CTT the package ships, and the one loader of CTT checkpoint files.

:func:`load_pretrained` loads ``checkpoints/ctt_default.pt`` (see its ``MODEL_CARD.md``)
or a given checkpoint file.

The shipped RL ego policies are loaded by :mod:`ctt_rl.agents.shipped`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from ctt_rl.model.checkpoint import load_model

__all__ = ["NO_MODE_PATH", "PRETRAINED_PATH", "load_pretrained", "shipped_no_mode"]

PRETRAINED_PATH = Path(__file__).parent / "checkpoints" / "ctt_default.pt"
"""Where the package's default checkpoint lives."""

NO_MODE_PATH = PRETRAINED_PATH.with_name("nomode_default.pt")
"""The no-mode latent baseline trained beside the shipped CTT (same network, data and
steps, ``--no-mode-supervision``; ``MODEL_CARD.md``)."""


def shipped_no_mode() -> Path | None:
    """:data:`NO_MODE_PATH` when the package ships it, else ``None``."""
    return NO_MODE_PATH if NO_MODE_PATH.is_file() else None


def load_pretrained(path: str | os.PathLike | None = None, map_location: Any = "cpu"):
    """Load the shipped checkpoint (or ``path``) as a :class:`~ctt_rl.model.ctt.CTT`.

    Args:
        path: a checkpoint file; default :data:`PRETRAINED_PATH`.
        map_location: where to put the weights (``"cpu"``, ``"cuda"``, ``"cuda:1"``, a
            ``torch.device``, or anything ``torch.load`` takes).

    Returns:
        The network, in eval mode.

    Raises:
        FileNotFoundError: no checkpoint shipped (saying how to make one), or ``path``
            does not exist.
        IsADirectoryError: ``path`` is a directory.
        ValueError: ``map_location`` names a CUDA device this machine does not have.
        CheckpointError: if it exists but is corrupt or inconsistent.
    """
    if path is None:
        target = PRETRAINED_PATH
        if not target.is_file():
            raise FileNotFoundError(
                f"no shipped checkpoint at {target}; train one with "
                "`ctt-rl train-ctt --data DIR [DIR ...] --val DIR --out OUT --steps N` and "
                f"pass --ckpt OUT/ckpt_last.pt (or copy it to {target})"
            )
    else:
        target = Path(path)
        if target.is_dir():
            inside = target / "ckpt_last.pt"
            hint = f" (a training run's: {inside})" if inside.is_file() else ""
            raise IsADirectoryError(
                f"{target}: is a directory, not a checkpoint file; pass a .pt file{hint}"
            )
        if not target.is_file():
            raise FileNotFoundError(f"{target}: checkpoint file is missing (no such file)")
    _check_device(map_location)
    return load_model(target, map_location=map_location)


def _check_device(map_location: Any) -> None:
    """``ValueError`` if ``map_location`` names a CUDA device this machine does not have."""
    if not isinstance(map_location, (str, torch.device)):
        return  # a dict or a function: torch.load's business
    try:
        device = torch.device(map_location)
    except RuntimeError as e:
        raise ValueError(f"map_location {map_location!r}: not a device ({e})") from e
    if device.type != "cuda":
        return
    if not torch.cuda.is_available():
        raise ValueError(
            f"map_location {str(map_location)!r}: CUDA is not available on this machine; "
            "load the checkpoint with map_location='cpu'"
        )
    if device.index is not None and device.index >= torch.cuda.device_count():
        raise ValueError(
            f"map_location {str(map_location)!r}: this machine has "
            f"{torch.cuda.device_count()} CUDA device(s)"
        )

"""The CTT the environments run: loaded once per checkpoint, checked against the settings."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

from ctt_rl.envs.config import NUM_HIST, EnvConfig
from ctt_rl.envs.realisability import RealisabilityHead, check_head, load_head
from ctt_rl.pretrained import PRETRAINED_PATH, load_pretrained

__all__ = ["SHIPPED_HEAD_PATH", "check_model", "realisability_head", "shared_model"]

SHIPPED_HEAD_PATH = PRETRAINED_PATH.with_name("realisability_default.pt")
"""The realisability head fitted to the shipped checkpoint (``mode_mask="learned"``)."""


@functools.lru_cache(maxsize=4)
def shared_model(checkpoint: str | None) -> Any:
    """The CTT of ``checkpoint`` (``None``: the shipped one) in eval mode, cached.

    Every environment of a process that names the same checkpoint shares one model.
    """
    model = load_pretrained(checkpoint)
    model.eval()
    return model


def check_model(model: Any, cfg: EnvConfig) -> int:
    """Check that ``model`` can run ``cfg``'s environment; return its future frames ``Tf``.

    Raises:
        ValueError: ``mode`` actions with the no-mode baseline (its latent codes are not
            scene modes), or a model trained at another ``dt`` or history length.
    """
    if cfg.action_type == "mode" and not model.cfg.mode_supervision:
        raise ValueError(
            "action_type='mode' needs a CTT trained with mode supervision: the "
            "no-mode baseline's latent codes are not scene modes it can be "
            "conditioned on (use it as traffic with another action type)"
        )
    if abs(model.dt - cfg.dt) > 1e-6 or model.num_hist != NUM_HIST:
        raise ValueError(
            f"the CTT was trained at dt={model.dt} with {model.num_hist} "
            f"history frames; the environment runs dt={cfg.dt} with {NUM_HIST}"
        )
    return int(model.num_fut)


def realisability_head(path: str | None, model: Any) -> RealisabilityHead:
    """The realisability head at ``path`` (``None``: the shipped one) checked against ``model``.

    The file is read once per process; the check runs on every call.

    Raises:
        FileNotFoundError: no such head file.
        ValueError: the head was fitted to another CTT than ``model``.
    """
    head = _cached_head(str(Path(path) if path is not None else SHIPPED_HEAD_PATH))
    check_head(head, model)
    return head


@functools.lru_cache(maxsize=4)
def _cached_head(path: str) -> RealisabilityHead:
    return load_head(path)

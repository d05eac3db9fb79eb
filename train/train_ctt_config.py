"""One CTT training run: :class:`TrainConfig`, its LR schedule, the ``train-ctt`` options."""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path

from ctt_rl.argtypes import (
    nonnegative_float,
    nonnegative_int,
    positive_float,
    positive_int,
)
from ctt_rl.model.checkpoint import load_checkpoint
from ctt_rl.model.config import CTTConfig
from ctt_rl.train.options import add_options, config_kwargs, option

__all__ = [
    "LAST",
    "PATH_SETTINGS",
    "RESUMABLE",
    "TrainConfig",
    "add_train_arguments",
    "config_from_args",
    "lr_factor",
]

LAST = "ckpt_last.pt"


# settings that may change when resuming (they do not change what is being trained;
# ``steps`` extends or ends the run, re-laying the LR schedule over the new total)
RESUMABLE = frozenset(
    {"steps", "out", "val", "eval_every", "ckpt_every", "log_every", "val_batches", "val_modes"}
    | {"num_threads", "device"}
)


# settings holding paths: compared as resolved paths when resuming
PATH_SETTINGS = ("data", "init")


# CLI extras of CTTConfig fields (the model layer knows no options): the spellings of
# the booleans that default to True
MODEL_OPTIONS = {
    "use_dynamics": {"flag": "--no-dynamics"},
    "diverse_lane_samples": {"flag": "--no-diverse-lanes"},
}

_STEPS_HELP = (
    "optimizer steps in total (default: 2000; with --resume: the run's). Another total "
    "on --resume extends the run, re-laying the LR schedule over it"
)


@dataclass(frozen=True)
class TrainConfig:
    """One training run.

    Attributes:
        data: training dataset directories (all their windows are used).
        out: output directory (checkpoints, logs).
        val: validation dataset directories (none: no validation).
        steps: optimisation steps in total (the cosine schedule ends there). Resuming
            with another value extends or ends the run, with the schedule re-laid over
            the new total from the step reached (module doc).
        batch_size: windows per step (global, over all processes).
        lr: peak learning rate of AdamW.
        weight_decay: AdamW weight decay (not applied to biases and norm weights).
        warmup: linear warm-up steps of the learning rate.
        schedule: ``"cosine"`` (decay to ``min_lr_ratio * lr`` at ``steps``) or
            ``"constant"`` after the warm-up.
        min_lr_ratio: final LR of the cosine schedule, as a fraction of ``lr``.
        grad_clip: clip the global gradient norm to this (``0``: no clipping).
        seed: seeds model initialisation and the data order.
        eval_every: validate every this many steps (and at the last step).
        ckpt_every: checkpoint every this many steps (and at the end).
        log_every: log training scalars (TensorBoard; means over the interval) every this
            many steps.
        val_batches: validation batches (of ``batch_size``) per validation, a fixed
            seeded subset of the validation windows.
        val_modes: modes predicted in validation (default ``model.num_modes``).
        num_threads: torch intra-op threads (``None``, or ``--threads 0``: torch's
            default).
        device: ``"cpu"`` or ``"cuda"`` (under torchrun: the local rank's GPU, NCCL).
        init: warm-start from this checkpoint's weights (same network config, checked);
            the optimizer, schedule and data order start fresh. Used to continue a
            shipped checkpoint with a new schedule and to fine-tune on other data.
        model: the network.
    """

    data: tuple[str, ...]
    out: str = option(type=Path)
    val: tuple[str, ...] = ()
    steps: int = option(2000, type=positive_int, cli_default=None, help=_STEPS_HELP)
    batch_size: int = option(8, type=positive_int)
    lr: float = option(5e-4, type=positive_float)
    weight_decay: float = option(0.01, type=nonnegative_float)
    warmup: int = option(100, type=nonnegative_int)
    schedule: str = option("cosine", choices=("cosine", "constant"))
    min_lr_ratio: float = option(0.05, type=nonnegative_float)
    grad_clip: float = option(1.0, type=nonnegative_float)
    seed: int = 0
    eval_every: int = option(250, type=positive_int)
    ckpt_every: int = option(500, type=positive_int)
    log_every: int = option(10, type=positive_int)
    val_batches: int = option(8, type=positive_int)
    val_modes: int | None = option(None, type=positive_int)
    num_threads: int | None = option(
        None, flag="--threads", type=nonnegative_int, convert=lambda n: n or None
    )
    device: str = option("cpu", choices=("cpu", "cuda"))
    init: str | None = None
    model: CTTConfig = option(CTTConfig(), flag=None)  # its own option group

    def __post_init__(self) -> None:
        for name in ("data", "val"):
            value = getattr(self, name)
            if isinstance(value, (str, os.PathLike)):
                value = (value,)
            object.__setattr__(self, name, tuple(str(v) for v in value))
        object.__setattr__(self, "out", str(self.out))
        if not self.data:
            raise ValueError("TrainConfig.data needs at least one dataset directory")
        for name in ("steps", "batch_size", "eval_every", "ckpt_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1")
        if self.warmup < 0 or self.val_batches < 0 or self.grad_clip < 0:
            raise ValueError("warmup, val_batches and grad_clip must be >= 0")
        if not self.lr > 0 or self.weight_decay < 0 or not 0 <= self.min_lr_ratio <= 1:
            raise ValueError("lr > 0, weight_decay >= 0 and 0 <= min_lr_ratio <= 1")
        if self.schedule not in ("cosine", "constant"):
            raise ValueError(f"schedule {self.schedule!r}: choose 'cosine' or 'constant'")
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device {self.device!r}: choose 'cpu' or 'cuda'")
        if self.num_threads is not None and self.num_threads < 1:
            raise ValueError("num_threads must be >= 1")
        if isinstance(self.model, dict):
            object.__setattr__(self, "model", CTTConfig.from_dict(self.model))
        if self.init is not None:
            object.__setattr__(self, "init", str(self.init))

    def to_dict(self) -> dict:
        """Plain JSON-like dict (stored in checkpoints)."""
        d = dataclasses.asdict(self)
        d["data"], d["val"] = list(self.data), list(self.val)
        d["model"] = self.model.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        """Inverse of :meth:`to_dict`."""
        d = dict(d)
        d["model"] = CTTConfig.from_dict(d.get("model", {}))
        return cls(**d)


def lr_factor(step: int, cfg: TrainConfig) -> float:
    """LR multiplier of optimisation step ``step`` (0-based): warm-up, then the schedule."""
    if step < cfg.warmup:
        return (step + 1) / cfg.warmup
    if cfg.schedule == "constant":
        return 1.0
    progress = min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


# ---------------------------------------------------------------------------- CLI
def add_train_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``ctt-rl train-ctt`` / ``python -m ctt_rl.train.train_ctt``.

    One per :class:`TrainConfig` field, the run's ``--resume``, ``--stop-after`` and
    ``--quiet``, and a group of one per :class:`CTTConfig` field (left out: its default).
    """
    add_options(p, TrainConfig)
    p.add_argument("--resume", action="store_true", help="continue OUT/ckpt_last.pt")
    p.add_argument(
        "--stop-after", type=positive_int, default=None, help="stop (checkpointed) after N steps"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    g = p.add_argument_group("model (CTTConfig; defaults as there)")
    add_options(g, CTTConfig, overrides=MODEL_OPTIONS, dest_prefix="model_", unset=True)


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The :class:`TrainConfig` of parsed :func:`add_train_arguments` options.

    ``--threads 0`` (like leaving it unset) keeps torch's default thread count:
    ``num_threads=None``. ``--steps`` left out is the run's total with ``--resume`` (read
    from ``OUT/ckpt_last.pt``), else :attr:`TrainConfig.steps`.

    Raises:
        CheckpointError: ``--resume`` without ``--steps`` and an unreadable checkpoint.
    """
    model = config_kwargs(
        args, CTTConfig, overrides=MODEL_OPTIONS, dest_prefix="model_", unset=True
    )
    kw = config_kwargs(args, TrainConfig)
    kw["steps"] = _steps_from_args(args)
    return TrainConfig(**kw, model=dataclasses.replace(CTTConfig(), **model))


def _steps_from_args(args: argparse.Namespace) -> int:
    """``--steps``; left out: the resumed run's total, else :attr:`TrainConfig.steps`."""
    if args.steps is not None:
        return args.steps
    last = Path(args.out) / LAST
    if getattr(args, "resume", False) and last.is_file():
        stored = load_checkpoint(last).get("meta", {}).get("train_config") or {}
        if isinstance(stored.get("steps"), int):
            return stored["steps"]
    return TrainConfig.steps  # resuming without a checkpoint: train() says so

"""One CTT training run: :class:`TrainConfig`, its LR schedule, the ``train-ctt`` options."""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path

from ctt_rl.argtypes import (
    attribute_docs,
    nonnegative_float,
    nonnegative_int,
    positive_float,
    positive_int,
)
from ctt_rl.model.checkpoint import load_checkpoint
from ctt_rl.model.config import CTTConfig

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


# CLI spellings of CTTConfig booleans that default to True
_BOOL_FLAGS = {
    "mode_supervision": "--no-mode-supervision",
    "use_dynamics": "--no-dynamics",
    "diverse_lane_samples": "--no-diverse-lanes",
}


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
        warmup: linear warm-up steps.
        schedule: ``"cosine"`` (decay to ``min_lr_ratio * lr`` at ``steps``) or
            ``"constant"`` after the warm-up.
        min_lr_ratio: final LR of the cosine schedule, as a fraction of ``lr``.
        grad_clip: clip the global gradient norm to this (``0``: no clipping).
        seed: seeds model initialisation and the data order.
        eval_every: validate every this many steps (and at the last step).
        ckpt_every: checkpoint every this many steps (and at the end).
        log_every: log training scalars (means over the interval) every this many steps.
        val_batches: validation batches (of ``batch_size``) per validation, a fixed
            seeded subset of the validation windows.
        val_modes: modes predicted in validation (default ``model.num_modes``).
        num_threads: ``torch.set_num_threads`` (``None``: leave it).
        device: ``"cpu"`` or ``"cuda"`` (under torchrun: the local rank's GPU, NCCL).
        init: warm-start from this checkpoint's weights (same network config, checked);
            the optimizer, schedule and data order start fresh. Used to continue a
            shipped checkpoint with a new schedule and to fine-tune on other data.
        model: the network.
    """

    data: tuple[str, ...]
    out: str
    val: tuple[str, ...] = ()
    steps: int = 2000
    batch_size: int = 8
    lr: float = 5e-4
    weight_decay: float = 0.01
    warmup: int = 100
    schedule: str = "cosine"
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0
    seed: int = 0
    eval_every: int = 250
    ckpt_every: int = 500
    log_every: int = 10
    val_batches: int = 8
    val_modes: int | None = None
    num_threads: int | None = None
    device: str = "cpu"
    init: str | None = None
    model: CTTConfig = CTTConfig()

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
    """The options of ``ctt-rl train-ctt`` / ``python -m ctt_rl.train.train_ctt``."""
    d = TrainConfig
    pos, nonneg = positive_int, nonnegative_int
    p.add_argument("--data", nargs="+", required=True, help="training dataset directories")
    p.add_argument("--val", nargs="+", default=[], help="validation dataset directories")
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument(
        "--steps",
        type=pos,
        default=None,
        help=f"optimizer steps in total (default: {d.steps}; with --resume: the run's). "
        "Another total on --resume extends the run, re-laying the LR schedule over it",
    )
    p.add_argument(
        "--batch-size", type=pos, default=d.batch_size, help="global batch (default: %(default)s)"
    )
    p.add_argument(
        "--lr", type=positive_float, default=d.lr, help="peak learning rate (default: %(default)s)"
    )
    p.add_argument(
        "--weight-decay",
        type=nonnegative_float,
        default=d.weight_decay,
        help="AdamW weight decay (default: %(default)s)",
    )
    p.add_argument(
        "--warmup", type=nonneg, default=d.warmup, help="warm-up steps (default: %(default)s)"
    )
    p.add_argument("--schedule", choices=("cosine", "constant"), default=d.schedule)
    p.add_argument(
        "--min-lr-ratio",
        type=nonnegative_float,
        default=d.min_lr_ratio,
        help="the cosine schedule's final learning rate over the peak (default: %(default)s)",
    )
    p.add_argument(
        "--grad-clip", type=nonnegative_float, default=d.grad_clip, help="0: no clipping"
    )
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument(
        "--eval-every",
        type=pos,
        default=d.eval_every,
        help="steps between validations (default: %(default)s)",
    )
    p.add_argument(
        "--ckpt-every",
        type=pos,
        default=d.ckpt_every,
        help="steps between checkpoints (default: %(default)s)",
    )
    p.add_argument(
        "--log-every",
        type=pos,
        default=d.log_every,
        help="steps between TensorBoard scalars (default: %(default)s)",
    )
    p.add_argument(
        "--val-batches",
        type=pos,
        default=d.val_batches,
        help="validation batches per evaluation (default: %(default)s)",
    )
    p.add_argument("--val-modes", type=pos, default=None, help="default: --num-modes")
    p.add_argument(
        "--threads",
        type=nonneg,
        default=None,
        help="torch intra-op threads (0 or unset: torch's default)",
    )
    p.add_argument("--device", choices=("cpu", "cuda"), default=d.device)
    p.add_argument("--resume", action="store_true", help="continue OUT/ckpt_last.pt")
    p.add_argument(
        "--init",
        default=None,
        help="warm-start from this checkpoint's weights (same model config); fresh optimizer",
    )
    p.add_argument("--stop-after", type=pos, default=None, help="stop (checkpointed) after N steps")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    g = p.add_argument_group("model (CTTConfig; defaults as there)")
    docs = attribute_docs(CTTConfig)
    for f in dataclasses.fields(CTTConfig):
        dest = f"model_{f.name}"
        what = docs.get(f.name, "").replace("``", "").replace("%", "%%")
        if isinstance(f.default, bool):
            if f.default:
                flag = _BOOL_FLAGS.get(f.name, "--no-" + f.name.replace("_", "-"))
                g.add_argument(
                    flag,
                    dest=dest,
                    action="store_const",
                    const=False,
                    default=None,
                    help=f"sets {f.name}=False; {f.name}: {what}",
                )
            else:
                flag = "--" + f.name.replace("_", "-")
                g.add_argument(
                    flag,
                    dest=dest,
                    action="store_const",
                    const=True,
                    default=None,
                    help=what,
                )
        else:
            g.add_argument(
                "--" + f.name.replace("_", "-"),
                dest=dest,
                type=type(f.default),
                default=None,
                metavar=type(f.default).__name__.upper(),
                help=f"{what} (default {f.default})",
            )


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The :class:`TrainConfig` of parsed :func:`add_train_arguments` options.

    ``--threads 0`` (like leaving it unset) keeps torch's default thread count:
    ``num_threads=None``. ``--steps`` left out is the run's total with ``--resume`` (read
    from ``OUT/ckpt_last.pt``), else :attr:`TrainConfig.steps`.

    Raises:
        CheckpointError: ``--resume`` without ``--steps`` and an unreadable checkpoint.
    """
    model = {
        f.name: getattr(args, f"model_{f.name}")
        for f in dataclasses.fields(CTTConfig)
        if getattr(args, f"model_{f.name}", None) is not None
    }
    return TrainConfig(
        data=tuple(args.data),
        val=tuple(args.val),
        out=str(args.out),
        steps=_steps_from_args(args),
        batch_size=args.batch_size,
        lr=args.lr,
        weight_decay=args.weight_decay,
        warmup=args.warmup,
        schedule=args.schedule,
        min_lr_ratio=args.min_lr_ratio,
        grad_clip=args.grad_clip,
        seed=args.seed,
        eval_every=args.eval_every,
        ckpt_every=args.ckpt_every,
        log_every=args.log_every,
        val_batches=args.val_batches,
        val_modes=args.val_modes,
        num_threads=args.threads or None,  # --threads 0: torch's default, as documented
        device=args.device,
        init=args.init,
        model=dataclasses.replace(CTTConfig(), **model),
    )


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

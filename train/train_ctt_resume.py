"""The log of a CTT training run and the checks of a resumed one.

:class:`RunLogger` writes ``log.jsonl`` and the TensorBoard scalars (and drops what an
interrupted run logged after its last checkpoint); :func:`check_resumable` refuses to
resume a run with other settings; :func:`note_new_total` says how the LR moves when a
resumed run gets another total of steps.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import Any

from ctt_rl.jsonio import jsonable
from ctt_rl.model.checkpoint import CheckpointError
from ctt_rl.train.train_ctt_config import PATH_SETTINGS, RESUMABLE, TrainConfig, lr_factor

__all__ = ["LOG", "TB_DIR", "RunLogger", "check_resumable", "note_new_total"]

LOG = "log.jsonl"


TB_DIR = "tb"


# ---------------------------------------------------------------------------- logging
class RunLogger:
    """JSONL log plus TensorBoard scalars (rank 0 only; a no-op elsewhere)."""

    def __init__(self, out: Path, start_step: int, enabled: bool):
        self.enabled = enabled
        self.writer = None
        self.path = out / LOG
        if not enabled:
            return
        out.mkdir(parents=True, exist_ok=True)
        if start_step > 0 and self.path.exists():
            # drop what an interrupted run logged after its last checkpoint
            keep = []
            for line in self.path.read_text().splitlines():
                try:
                    if json.loads(line).get("step", 0) <= start_step:
                        keep.append(line)
                except json.JSONDecodeError:
                    continue
            self.path.write_text("".join(k + "\n" for k in keep))
        elif start_step == 0:
            self.path.write_text("")
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # pragma: no cover - tensorboard is a dependency
            print(
                "warning: tensorboard is not installed; logging to log.jsonl only",
                file=sys.stderr,
            )
        else:
            # drop TensorBoard events an interrupted run wrote after ``start_step``
            self.writer = SummaryWriter(str(out / TB_DIR), purge_step=start_step + 1)

    def log(self, kind: str, step: int, scalars: dict[str, float]) -> None:
        """Append ``{kind, step, **scalars}`` to the log, ``kind/NAME`` to TensorBoard."""
        if not self.enabled:
            return
        with self.path.open("a") as f:
            f.write(json.dumps(jsonable({"kind": kind, "step": step, **scalars})) + "\n")
        if self.writer is not None:
            for k, v in scalars.items():
                self.writer.add_scalar(f"{kind}/{k}", v, step)

    def close(self) -> None:
        """Close the TensorBoard writer."""
        if self.writer is not None:
            self.writer.close()


def _resolved(value: Any) -> Any:
    """A path setting (a path, a list of them, or ``None``) with every path resolved."""
    if value is None:
        return None
    if isinstance(value, (list, tuple)):
        return [os.path.realpath(v) for v in value]
    return os.path.realpath(value)


def _same_setting(key: str, stored: Any, now: Any) -> bool:
    if key in PATH_SETTINGS:  # relative paths: against the current directory
        return _resolved(stored) == _resolved(now)
    return stored == now


def check_resumable(path: Path, stored: dict | None, cfg: TrainConfig) -> None:
    """A resumed run must ask for the settings ``stored`` in its checkpoint at ``path``.

    :data:`RESUMABLE` settings may differ; path settings compare as resolved paths.

    Raises:
        CheckpointError: naming every other setting, or for a checkpoint without one.
    """
    if stored is None:
        raise CheckpointError(f"{path}: not a training checkpoint (no train_config in meta)")
    now = cfg.to_dict()
    diff = [
        f"{k} (checkpoint {stored.get(k)!r}, now {now.get(k)!r})"
        for k in sorted(set(stored) | set(now))
        if k not in RESUMABLE and k != "model" and not _same_setting(k, stored.get(k), now.get(k))
    ]
    if diff:
        raise CheckpointError(
            f"{path}: the run was trained with other settings: {', '.join(diff)}; resume with "
            "the same settings or choose another --out"
        )


def note_new_total(stored: dict, cfg: TrainConfig, step: int, main: bool) -> None:
    """Say on stderr how a resumed run's LR moves when ``steps`` changed (cosine only)."""
    before = stored.get("steps")
    if not main or before == cfg.steps or cfg.schedule != "cosine" or step + 1 >= cfg.steps:
        return
    # the first resumed step runs at the checkpoint's LR; the scheduler sets the next one
    new = cfg.lr * lr_factor(step + 1, cfg)
    was = ""
    if isinstance(before, int):
        old = cfg.lr * lr_factor(step + 1, dataclasses.replace(cfg, steps=before))
        was = f" instead of {old:.3g}"
    print(
        f"train-ctt: note: resuming at step {step} with steps {cfg.steps} (the run had "
        f"{before}): the cosine schedule now ends at step {cfg.steps}; step {step + 2} runs "
        f"at LR {new:.3g}{was}",
        file=sys.stderr,
    )

"""Train the CTT on scene datasets: resumable, logged, optionally data parallel.

Usage::

    ctt-rl train-ctt --data data/train/merge data/train/highway --val data/val/merge
        --out runs/ctt --steps 2000 --batch-size 8 [--resume]   (one command line)
    python -m ctt_rl.train.train_ctt ...            # the same
    torchrun --standalone --nproc_per_node 2 -m ctt_rl.train.train_ctt ...   # 2 processes

Data: every training shard is loaded into memory as one :class:`~ctt_rl.scene.SceneBatch`.
Batches are drawn epoch by epoch from a permutation of all windows made by a
``torch.Generator`` seeded from ``(seed, epoch)``; the data position (epoch, index) is
part of the checkpoint. ``batch_size`` is the global batch: under ``torchrun`` each of the
``W`` processes takes every ``W``-th window of it, so the data seen do not depend on
``W``.

Loop: ``model.loss`` → backward → gradient clipping → AdamW (no decay on biases, norms)
→ LR schedule (linear warm-up, then cosine to ``min_lr_ratio`` or constant).

Outputs in ``out``::

    ckpt_last.pt, ckpt_step{N}.pt    checkpoints (every ckpt_every steps and at the end)
    log.jsonl                        one JSON record per log / validation event
    tb/                              TensorBoard scalars: train/<term>, train/loss,
                                     train/lr, train/steps_per_s, train/grad_norm,
                                     val/<metric>

``resume=True`` continues from ``ckpt_last.pt`` exactly: model, optimizer, scheduler,
Python / NumPy / torch RNG states, data position and step are restored, so N steps then
N resumed steps give the same parameters as 2N steps in one go (same thread count). The
settings must be those of the run (the data directories compare as resolved paths, so
``--data train`` resumes a run of ``--data /abs/train``), except for
:data:`~ctt_rl.train.train_ctt_config.RESUMABLE`.
``--resume`` without ``--steps`` keeps the run's total; another ``--steps`` extends (or
ends) the run there: the LR schedule is then laid over the new total from the step
reached, so a cosine schedule's LR jumps to the new curve (a note on stderr says by how
much); it equals a run started with that total only with the constant schedule.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from tqdm.auto import tqdm

from ctt_rl.data.dataset import DatasetError, SceneDataset, atomic_write_bytes
from ctt_rl.jsonio import jsonable, strict_json
from ctt_rl.metrics import MetricAccumulator
from ctt_rl.model.checkpoint import (
    CheckpointError,
    capture_rng_state,
    check_compatible,
    checkpoint_bytes,
    load_checkpoint,
    load_into,
    load_weights,
    restore_rng_state,
)
from ctt_rl.model.ctt import CTT, build_model
from ctt_rl.scene import SceneBatch, collate
from ctt_rl.train.options import module_main
from ctt_rl.train.train_ctt_config import (
    LAST,
    TrainConfig,
    add_train_arguments,
    config_from_args,
    lr_factor,
)
from ctt_rl.train.train_ctt_resume import RunLogger, check_resumable, note_new_total

__all__ = ["load_windows", "main", "run_from_args", "train"]


# ---------------------------------------------------------------------------- data
def load_windows(dirs: Sequence[str | os.PathLike]) -> SceneBatch:
    """Every window of the datasets ``dirs`` as one padded batch.

    Raises:
        DatasetError: naming the directory, for a missing, empty or incompatible dataset.
    """
    parts: list[SceneBatch] = []
    ref: tuple | None = None
    for d in dirs:
        ds = SceneDataset(d)
        if not ds.records:
            raise DatasetError(f"{d}: dataset has no windows")
        for k in range(ds.num_shards):
            b = ds.shard(k)
            key = (b.lane_xysc.shape[-2], b.num_hist, round(b.dt, 6))
            if ref is None:
                ref, ref_dir = key, d
            elif key != ref:
                raise DatasetError(
                    f"{d}: windows have (lane points, history, dt) = {key}, but {ref_dir} has "
                    f"{ref}; train on datasets made with the same settings"
                )
            parts.append(b)
    return collate(parts)


def _epoch_perm(n: int, seed: int, epoch: int) -> torch.Tensor:
    """The permutation of epoch ``epoch`` (a generator seeded from ``(seed, epoch)``)."""
    s = int(np.random.SeedSequence([int(seed), int(epoch)]).generate_state(1, np.uint64)[0])
    g = torch.Generator().manual_seed(s % (2**63))
    return torch.randperm(n, generator=g)


class _Sampler:
    """Batches of window indices, epoch after epoch; state ``{epoch, index, windows}``."""

    def __init__(self, n: int, batch_size: int, seed: int):
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self.epoch, self.index = 0, 0
        self._perm = _epoch_perm(n, seed, 0)

    def next(self) -> torch.Tensor:
        out, need = [], self.batch_size
        while need:
            if self.index == self.n:
                self.epoch, self.index = self.epoch + 1, 0
                self._perm = _epoch_perm(self.n, self.seed, self.epoch)
            take = min(need, self.n - self.index)
            out.append(self._perm[self.index : self.index + take])
            self.index += take
            need -= take
        return torch.cat(out)

    def state(self) -> dict:
        return {"epoch": self.epoch, "index": self.index, "windows": self.n}

    def load(self, state: dict, path: Path) -> None:
        if state.get("windows") != self.n:
            raise CheckpointError(
                f"{path}: the run was trained on {state.get('windows')} windows, the training "
                f"data now have {self.n}; resume with the same --data"
            )
        self.epoch, self.index = int(state["epoch"]), int(state["index"])
        self._perm = _epoch_perm(self.n, self.seed, self.epoch)


# ---------------------------------------------------------------------------- distributed
@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    created: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device: str) -> _Dist:
    """Join the process group when launched by torchrun (``RANK`` / ``WORLD_SIZE`` set)."""
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        return _Dist()
    rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    local = int(os.environ.get("LOCAL_RANK", rank))
    created = False
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device == "cuda" else "gloo")
        created = True
    return _Dist(rank, world, local, created)


class _LossModule(nn.Module):
    """``forward(batch) = model.loss(batch)``, so DistributedDataParallel syncs gradients."""

    def __init__(self, model: CTT):
        super().__init__()
        self.model = model

    def forward(self, batch: SceneBatch) -> tuple[torch.Tensor, dict[str, float]]:
        return self.model.loss(batch)


# ---------------------------------------------------------------------------- validation
def _val_indices(n: int, cfg: TrainConfig) -> torch.Tensor:
    """A fixed, seeded subset of ``val_batches * batch_size`` validation windows."""
    g = torch.Generator().manual_seed(int(cfg.seed) + 7919)
    return torch.randperm(n, generator=g)[: cfg.val_batches * cfg.batch_size].sort().values


@torch.no_grad()
def _validate(
    model: CTT, data: SceneBatch, idx: torch.Tensor, cfg: TrainConfig, device: torch.device
) -> dict[str, float]:
    was_training = model.training
    model.eval()
    acc = MetricAccumulator()
    losses = []
    k = cfg.val_modes or model.cfg.num_modes
    for i in range(0, len(idx), cfg.batch_size):
        batch = data[idx[i : i + cfg.batch_size]].to(device)
        acc.update(batch, model.predict(batch, num_modes=k))
        losses.append(float(model.loss(batch)[0]))
    model.train(was_training)
    out = acc.compute()
    out["loss"] = float(np.mean(losses)) if losses else math.nan
    return out


# ---------------------------------------------------------------------------- training
def _param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    decay, no_decay = [], []
    for _, p in model.named_parameters():
        if p.requires_grad:
            (decay if p.dim() >= 2 else no_decay).append(p)
    return [
        {"params": decay, "weight_decay": weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]


def train(
    cfg: TrainConfig,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
) -> dict:
    """Train (or resume training) a CTT as ``cfg`` says.

    Args:
        cfg: the run.
        resume: continue from ``cfg.out/ckpt_last.pt`` (required to exist); without it,
            ``cfg.out`` must not hold a run already.
        progress: show a progress bar (rank 0, stderr).
        stop_after: run at most this many steps in this call, then checkpoint and return
            (resume later); ``None`` runs to ``cfg.steps``.

    Returns:
        ``{"out", "step", "start_step", "steps_run", "checkpoint", "losses" (the total
        loss of every step run, averaged over processes), "final_loss" (mean of the last
        ``log_every``), "val" (last validation metrics or None), "train_windows",
        "val_windows", "world_size", "wall_s", "steps_per_s"}``.

    Raises:
        CheckpointError: resuming without a checkpoint, from a run with other settings
            (:data:`~ctt_rl.train.train_ctt_config.RESUMABLE` may differ; ``steps`` extends
            the run, module doc), or
            starting fresh over an existing run.
        DatasetError: for bad datasets.
        FloatingPointError: if the loss becomes non-finite.
    """
    t_start = time.perf_counter()
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    dist_ = _init_distributed(cfg.device)
    try:
        return _train(cfg, resume, progress, stop_after, dist_, t_start)
    finally:
        if dist_.created:
            dist.destroy_process_group()


def _train(
    cfg: TrainConfig,
    resume: bool,
    progress: bool,
    stop_after: int | None,
    dist_: _Dist,
    t_start: float,
) -> dict:
    out = Path(cfg.out)
    last = out / LAST
    if cfg.batch_size % dist_.world:
        raise ValueError(
            f"batch_size {cfg.batch_size} must be a multiple of the {dist_.world} processes"
        )
    if resume and not last.is_file():
        raise CheckpointError(f"{last}: no checkpoint to resume from")
    if not resume and last.exists():
        raise CheckpointError(
            f"{out}: already holds a training run ({LAST}); pass --resume to continue it or "
            "choose another --out"
        )
    if cfg.device == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("device 'cuda' asked for, but CUDA is not available")
        device = torch.device("cuda", dist_.local_rank)
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")

    data = load_windows(cfg.data)
    val = load_windows(cfg.val) if cfg.val else None
    val_idx = _val_indices(val.batch_size, cfg) if val is not None else None

    random.seed(cfg.seed)
    np.random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    model = build_model(
        cfg.model,
        lane_points=data.lane_xysc.shape[-2],
        num_hist=data.num_hist,
        num_fut=data.num_fut,
        dt=data.dt,
    ).to(device)
    opt = torch.optim.AdamW(_param_groups(model, cfg.weight_decay), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, cfg))
    sampler = _Sampler(data.batch_size, cfg.batch_size, cfg.seed)
    step = 0
    if resume:
        payload = load_checkpoint(last)  # CPU: RNG states must stay there
        check_resumable(last, payload.get("meta", {}).get("train_config"), cfg)
        check_compatible(model, payload, last)
        if payload.get("optimizer") is None or payload.get("scheduler") is None:
            raise CheckpointError(f"{last}: holds no optimizer / scheduler state to resume")
        load_weights(model, payload, last)
        opt.load_state_dict(payload["optimizer"])
        sched.load_state_dict(payload["scheduler"])
        sampler.load(payload["epoch_state"], last)
        step = int(payload["step"])
        restore_rng_state(payload["rng_state"])
        note_new_total(payload["meta"]["train_config"], cfg, step, dist_.main)
    elif cfg.init is not None:
        load_into(model, cfg.init)  # CheckpointError names the differing config keys
    start_step = step
    model.train()
    net: nn.Module = _LossModule(model)
    if dist_.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        # every parameter gets a gradient from model.loss, in the CTT and in the no-mode
        # baseline alike (tests/train/test_train_ctt.py checks it), so DDP needs no
        # find_unused_parameters graph traversal
        net = DistributedDataParallel(net, find_unused_parameters=False)

    logger = RunLogger(out, start_step, enabled=dist_.main)
    end = cfg.steps if stop_after is None else min(cfg.steps, step + max(0, stop_after))
    bar = tqdm(
        total=cfg.steps,
        initial=step,
        desc="train ctt",
        unit="step",
        disable=not (progress and dist_.main),
    )
    losses: list[float] = []
    interval: dict[str, list[float]] = {}
    t_last, s_last = time.perf_counter(), step
    last_val: dict | None = None
    ckpt_written: Path | None = None

    def checkpoint(at: int) -> Path:
        meta = {"train_config": cfg.to_dict(), "world_size": dist_.world}
        if last_val is not None:
            meta["val"] = jsonable(last_val)
        blob = checkpoint_bytes(
            model,
            optimizer=opt,
            scheduler=sched,
            step=at,
            epoch_state=sampler.state(),
            rng_state=capture_rng_state(),
            meta=meta,
        )
        path = out / f"ckpt_step{at}.pt"
        atomic_write_bytes(path, blob)
        atomic_write_bytes(last, blob)
        return path

    try:
        while step < end:
            idx = sampler.next()[dist_.rank :: dist_.world]
            batch = data[idx].to(device)
            total, terms = net(batch)
            opt.zero_grad(set_to_none=True)
            total.backward()
            max_norm = cfg.grad_clip if cfg.grad_clip > 0 else math.inf
            gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm)
            names = ["loss", "grad_norm", *sorted(terms)]
            vec = torch.tensor(
                [float(total.detach()), float(gnorm), *(terms[k] for k in sorted(terms))],
                dtype=torch.float64,
            )
            if dist_.world > 1:
                vec = vec.to(device)
                dist.all_reduce(vec)
                vec = vec.cpu() / dist_.world
            scalars = dict(zip(names, vec.tolist(), strict=True))
            if not math.isfinite(scalars["loss"]):
                raise FloatingPointError(
                    f"non-finite loss at step {step + 1} ({jsonable(scalars)}); resume from "
                    f"{last} with a lower --lr"
                )
            scalars["lr"] = opt.param_groups[0]["lr"]
            opt.step()
            sched.step()
            step += 1
            losses.append(scalars["loss"])
            for k, v in scalars.items():
                interval.setdefault(k, []).append(v)
            bar.set_postfix(loss=f"{scalars['loss']:.3f}", refresh=False)
            bar.update(1)
            if step % cfg.log_every == 0 or step == end:
                now = time.perf_counter()
                rec = {k: float(np.mean(v)) for k, v in interval.items()}
                rec["steps_per_s"] = (step - s_last) / max(now - t_last, 1e-9)
                logger.log("train", step, rec)
                interval = {}
                t_last, s_last = now, step
            paused = False
            if val is not None and (step % cfg.eval_every == 0 or step == cfg.steps):
                if dist_.main:
                    last_val = _validate(model, val, val_idx, cfg, device)
                    logger.log("val", step, last_val)
                    bar.set_postfix(
                        loss=f"{scalars['loss']:.3f}", val_loss=f"{last_val['loss']:.3f}"
                    )
                paused = True
            if step % cfg.ckpt_every == 0 or step == end:
                if dist_.main:
                    ckpt_written = checkpoint(step)
                paused = True
            if paused:
                t_last = time.perf_counter()
    finally:
        bar.close()
        logger.close()
    if dist_.world > 1:
        dist.barrier()
    wall = time.perf_counter() - t_start
    run = step - start_step
    tail = losses[-cfg.log_every :]
    return {
        "out": str(out),
        "step": step,
        "start_step": start_step,
        "steps_run": run,
        "checkpoint": str(last) if (ckpt_written or last.exists()) else None,
        "losses": losses,
        "final_loss": float(np.mean(tail)) if tail else None,
        "val": last_val,
        "train_windows": data.batch_size,
        "val_windows": val.batch_size if val is not None else 0,
        "world_size": dist_.world,
        "wall_s": wall,
        "steps_per_s": run / wall if wall > 0 else None,
    }


def run_from_args(args: argparse.Namespace) -> int:
    """Train as parsed options say; print one JSON summary line (rank 0)."""
    cfg = config_from_args(args)
    res = train(cfg, resume=args.resume, progress=not args.quiet, stop_after=args.stop_after)
    if int(os.environ.get("RANK", "0")) == 0:
        summary = {k: v for k, v in res.items() if k != "losses"}
        print(strict_json(summary))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m ctt_rl.train.train_ctt``; expected errors print one line, exit 2."""
    return module_main(
        argv,
        __doc__,
        add_train_arguments,
        run_from_args,
        prog="python -m ctt_rl.train.train_ctt",
        name="train-ctt",
        raw_description=True,
        errors=(DatasetError, FileNotFoundError, ValueError),
    )


if __name__ == "__main__":
    sys.exit(main())

"""Evaluate a CTT checkpoint on scene datasets, against baselines.

Usage::

    ctt-rl eval-ctt --ckpt runs/ctt/ckpt_last.pt --data data/val/merge --json
        [--baseline-ckpt runs/nomode/ckpt_last.pt] [--modes K] [--autoregressive]
        [--ranking marginal]

:func:`evaluate` runs a model over every window of some datasets (shard by shard, in
batches) and returns the :class:`~ctt_rl.metrics.MetricAccumulator` metrics;
:func:`eval_report` adds the baselines: constant velocity (always) and the no-mode
latent model (a checkpoint trained with ``--no-mode-supervision``: the one given, or,
evaluating the shipped CTT, the shipped one (:func:`~ctt_rl.pretrained.shipped_no_mode`)
unless ``--no-baseline``).
:func:`predict_latency` times one prediction call, one-shot and autoregressive.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from ctt_rl import pretrained
from ctt_rl.argtypes import nonnegative_int, positive_int
from ctt_rl.data.dataset import DatasetError, SceneDataset
from ctt_rl.jsonio import jsonable, strict_json
from ctt_rl.metrics import METRIC_KEYS, MetricAccumulator, constant_velocity
from ctt_rl.model.base import RANKINGS, SceneModel
from ctt_rl.model.checkpoint import CheckpointError
from ctt_rl.model.types import Prediction
from ctt_rl.scene import SceneBatch
from ctt_rl.train.options import module_main

__all__ = [
    "evaluate",
    "evaluate_predictor",
    "eval_report",
    "modes_used",
    "predict_latency",
    "add_eval_arguments",
    "run_from_args",
]

DEFAULT_BATCH = 16


def _batches(
    datasets: Sequence[SceneDataset], batch_size: int, max_batches: int | None
) -> Iterator[tuple[SceneDataset, SceneBatch]]:
    done = 0
    for ds in datasets:
        for k in range(ds.num_shards):
            shard = ds.shard(k)
            for i in range(0, shard.batch_size, batch_size):
                if max_batches is not None and done >= max_batches:
                    return
                yield ds, shard[i : i + batch_size]
                done += 1


def _num_batches(datasets: Sequence[SceneDataset], batch_size: int, max_batches: int | None) -> int:
    n = sum(-(-r["windows"] // batch_size) for ds in datasets for r in ds.records)
    return n if max_batches is None else min(n, max_batches)


def evaluate_predictor(
    predict: Callable[[SceneBatch], Prediction],
    dataset_dirs: Sequence[str | os.PathLike],
    *,
    batch_size: int = DEFAULT_BATCH,
    max_batches: int | None = None,
    progress: bool = True,
    device: torch.device | str | None = None,
    desc: str = "eval",
    frames: int | None = None,
) -> dict[str, float]:
    """Metrics of ``predict(batch) -> Prediction`` over every window of the datasets.

    Args:
        predict: the predictor.
        dataset_dirs: dataset directories (evaluated in order, shard by shard).
        batch_size: windows per call.
        max_batches: stop after this many batches (the first ones, in dataset order).
        progress: progress bar on stderr.
        device: move each batch there first.
        desc: progress bar label.
        frames: pad windows with fewer frames (e.g. short CommonRoad recordings) to this
            many; the padded future frames are invalid, so they are not scored.

    Returns:
        :meth:`MetricAccumulator.compute` (keys :data:`~ctt_rl.metrics.METRIC_KEYS`).

    Raises:
        DatasetError: for a missing or bad dataset, or datasets without a single window
            (nothing to evaluate).
        ValueError: naming the dataset, if its windows do not fit the predictor.
    """
    if batch_size < 1:
        raise ValueError("batch_size must be >= 1")
    if not dataset_dirs:
        raise ValueError("evaluation needs at least one dataset directory")
    datasets = [SceneDataset(d) for d in dataset_dirs]
    if not any(r["windows"] for ds in datasets for r in ds.records):
        names = ", ".join(str(ds.root) for ds in datasets)
        raise DatasetError(f"{names}: no windows to evaluate (the dataset is empty)")
    acc = MetricAccumulator()
    bar = tqdm(
        total=_num_batches(datasets, batch_size, max_batches),
        desc=desc,
        unit="batch",
        disable=not progress,
    )
    try:
        for ds, batch in _batches(datasets, batch_size, max_batches):
            if device is not None:
                batch = batch.to(device)
            if frames is not None and batch.num_frames < frames:
                batch = batch.pad(T=frames)
            try:
                pred = predict(batch)
            except ValueError as e:
                raise ValueError(f"{ds.root}: {e}") from e
            acc.update(batch, pred)
            bar.update(1)
    finally:
        bar.close()
    return acc.compute()


def evaluate(
    model: SceneModel,
    dataset_dirs: Sequence[str | os.PathLike],
    *,
    num_modes: int | None = None,
    batch_size: int = DEFAULT_BATCH,
    max_batches: int | None = None,
    autoregressive: bool = False,
    progress: bool = True,
    ranking: str = "scorer",
) -> dict[str, float]:
    """Metrics of ``model.predict`` over every window of the datasets.

    Args:
        model: the network (put in eval mode; restored afterwards).
        dataset_dirs: dataset directories.
        num_modes: ``K`` (default ``model.cfg.num_modes``).
        batch_size: windows per call.
        max_batches: stop after this many batches (the first ones, in dataset order).
        autoregressive: use the autoregressive decoder.
        progress: progress bar on stderr.
        ranking: how the CTT ranks its candidates (:data:`~ctt_rl.model.base.RANKINGS`).

    Windows with fewer future frames than the model predicts are padded (the padded
    frames are not scored); other mismatches are a ``ValueError`` naming the dataset.

    Returns:
        :meth:`MetricAccumulator.compute` (keys :data:`~ctt_rl.metrics.METRIC_KEYS`).
    """
    k = model.cfg.num_modes if num_modes is None else num_modes
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    try:
        return evaluate_predictor(
            lambda b: model.predict(b, num_modes=k, autoregressive=autoregressive, ranking=ranking),
            dataset_dirs,
            frames=model.num_hist + model.num_fut,
            batch_size=batch_size,
            max_batches=max_batches,
            progress=progress,
            device=device,
            desc="eval ctt",
        )
    finally:
        model.train(was_training)


def _load(ckpt: str | os.PathLike | SceneModel | None) -> tuple[SceneModel, str]:
    if isinstance(ckpt, SceneModel):
        return ckpt, "<model>"
    if ckpt is None:
        return pretrained.load_pretrained(), str(pretrained.PRETRAINED_PATH)
    return pretrained.load_pretrained(ckpt), str(ckpt)


def modes_used(model: SceneModel, num_modes: int | None) -> int:
    """The ``K`` that ``model.predict(..., num_modes=num_modes)`` returns.

    The CTT returns ``num_modes`` candidates (``None``: ``cfg.num_modes``); the no-mode
    baseline has only its ``cfg.num_modes`` latent codes, so it returns at most that many.
    """
    k = model.cfg.num_modes if num_modes is None else num_modes
    return k if model.cfg.mode_supervision else min(k, model.cfg.num_modes)


def eval_report(
    ckpt: str | os.PathLike | SceneModel | None,
    data_dirs: Sequence[str | os.PathLike],
    baseline_ckpt: str | os.PathLike | SceneModel | None = None,
    *,
    num_modes: int | None = None,
    batch_size: int = DEFAULT_BATCH,
    max_batches: int | None = None,
    autoregressive: bool = False,
    progress: bool = False,
    latency: bool = False,
    ranking: str = "scorer",
) -> dict[str, Any]:
    """The CTT's metrics next to the baselines', on the same windows.

    Args:
        ckpt: a checkpoint file (or a loaded model); ``None`` loads the shipped one
            (:func:`ctt_rl.pretrained.load_pretrained`).
        data_dirs: dataset directories.
        baseline_ckpt: a no-mode latent model's checkpoint (trained with
            ``mode_supervision=False``), or ``None``.
        num_modes: ``K`` for the CTT and the no-mode model (default: ``ckpt``'s
            ``cfg.num_modes``; a no-mode model has at most its ``num_modes`` codes, and
            its entry reports the ``K`` it used: :func:`modes_used`).
        batch_size: windows per call.
        max_batches: stop after this many batches (the first ones, in dataset order).
        autoregressive: use the autoregressive decoder (CTT and no-mode model).
        progress: progress bars on stderr.
        latency: add ``"latency"``: :func:`predict_latency` on the first batch.
        ranking: how the CTT ranks its candidate scene modes
            (:data:`~ctt_rl.model.base.RANKINGS`; the no-mode model ranks its codes by
            its own head either way).

    Returns:
        The CTT's metrics (:data:`~ctt_rl.metrics.METRIC_KEYS`), ``"checkpoint"``,
        ``"num_modes"`` (the ``K`` its predictions had), ``"autoregressive"``,
        ``"ranking"``, and ``"baselines":
        {"constant_velocity": {...}, "no_mode_latent": {...} or None}`` with the same
        metric keys.

    Raises:
        FileNotFoundError: no checkpoint given and none shipped, or a missing file.
        IsADirectoryError: a checkpoint path that is a directory.
        CheckpointError: a bad checkpoint, or a baseline that is not a no-mode model.
        DatasetError: a bad dataset, or no windows to evaluate.
    """
    model, name = _load(ckpt)
    baseline, base_name = (None, None) if baseline_ckpt is None else _load(baseline_ckpt)
    if baseline is not None and baseline.cfg.mode_supervision:
        raise CheckpointError(
            f"{base_name}: not a no-mode latent model (mode_supervision=True); train the "
            "baseline with --no-mode-supervision"
        )
    kw = {"batch_size": batch_size, "max_batches": max_batches, "progress": progress}
    k = model.cfg.num_modes if num_modes is None else num_modes
    report: dict[str, Any] = evaluate(
        model, data_dirs, num_modes=k, autoregressive=autoregressive, ranking=ranking, **kw
    )
    report.update(
        {
            "checkpoint": name,
            "num_modes": modes_used(model, k),
            "autoregressive": autoregressive,
            "ranking": ranking,
        }
    )
    # on the same (padded) windows as the model, so the numbers compare
    cv = evaluate_predictor(
        constant_velocity,
        data_dirs,
        desc="eval constant velocity",
        frames=model.num_hist + model.num_fut,
        **kw,
    )
    nm = None
    if baseline is not None:
        nm = evaluate(baseline, data_dirs, num_modes=k, autoregressive=autoregressive, **kw)
        nm["checkpoint"] = base_name
        nm["num_modes"] = modes_used(baseline, k)
    report["baselines"] = {"constant_velocity": cv, "no_mode_latent": nm}
    if latency:
        _, first = next(_batches([SceneDataset(data_dirs[0])], batch_size, 1))
        report["latency"] = predict_latency(model, first, repeats=3, num_modes=k)
    return report


@torch.no_grad()
def predict_latency(
    model: SceneModel,
    batch: SceneBatch,
    repeats: int = 5,
    *,
    num_modes: int | None = None,
    warmup: int = 1,
) -> dict[str, Any]:
    """Seconds per ``model.predict`` call on ``batch``, one-shot and autoregressive.

    Args:
        model: the network (put in eval mode; restored afterwards).
        batch: the scenes of one call.
        repeats: timed calls per decoder.
        num_modes: ``K`` (default ``model.cfg.num_modes``).
        warmup: untimed calls first, per decoder.

    Returns:
        ``{"one_shot_s", "autoregressive_s"}`` (median seconds per call),
        ``{"one_shot_min_s", "autoregressive_min_s"}``, and ``"batch_size"``,
        ``"num_modes"`` (the ``K`` predicted, :func:`modes_used`), ``"repeats"``,
        ``"threads"``.
    """
    if repeats < 1:
        raise ValueError("repeats must be >= 1")
    k = model.cfg.num_modes if num_modes is None else num_modes
    device = next(model.parameters()).device
    batch = batch.to(device)
    was_training = model.training
    model.eval()
    out: dict[str, Any] = {}
    try:
        for name, ar in (("one_shot", False), ("autoregressive", True)):
            times = []
            for i in range(warmup + repeats):
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                t = time.perf_counter()
                model.predict(batch, num_modes=k, autoregressive=ar)
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                if i >= warmup:
                    times.append(time.perf_counter() - t)
            out[f"{name}_s"] = statistics.median(times)
            out[f"{name}_min_s"] = min(times)
    finally:
        model.train(was_training)
    out.update(
        {
            "batch_size": batch.batch_size,
            "num_modes": modes_used(model, k),
            "repeats": repeats,
            "threads": torch.get_num_threads(),
        }
    )
    return out


# ---------------------------------------------------------------------------- CLI
def add_eval_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``ctt-rl eval-ctt``."""
    p.add_argument("--ckpt", type=Path, default=None, help="default: the shipped checkpoint")
    p.add_argument("--data", nargs="+", required=True, help="dataset directories")
    base = p.add_mutually_exclusive_group()
    base.add_argument(
        "--baseline-ckpt",
        type=Path,
        default=None,
        help="a no-mode model (default: with the shipped CTT, the shipped no-mode baseline "
        "when the package has one)",
    )
    base.add_argument("--no-baseline", action="store_true", help="no no-mode baseline")
    p.add_argument("--modes", type=positive_int, default=None, help="K (default: the model's)")
    p.add_argument("--autoregressive", action="store_true", help="autoregressive decoder")
    p.add_argument(
        "--ranking",
        choices=RANKINGS,
        default="scorer",
        help="rank the K modes by the joint scorer (the paper's) or by the factor marginals",
    )
    p.add_argument(
        "--batch-size",
        type=positive_int,
        default=DEFAULT_BATCH,
        help="windows per model call (default: %(default)s)",
    )
    p.add_argument(
        "--max-batches", type=positive_int, default=None, help="evaluate the first N batches"
    )
    p.add_argument("--latency", action="store_true", help="also time one prediction call")
    p.add_argument(
        "--threads",
        type=nonnegative_int,
        default=None,
        help="torch intra-op threads (0 or unset: torch's default)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def run_from_args(args: argparse.Namespace) -> int:
    """Evaluate as parsed options say and print the report."""
    if args.threads:
        torch.set_num_threads(args.threads)
    baseline = args.baseline_ckpt
    if baseline is None and args.ckpt is None and not args.no_baseline:
        baseline = pretrained.shipped_no_mode()
    report = eval_report(
        args.ckpt,
        args.data,
        baseline,
        num_modes=args.modes,
        batch_size=args.batch_size,
        max_batches=args.max_batches,
        autoregressive=args.autoregressive,
        progress=not args.quiet,
        latency=args.latency,
        ranking=args.ranking,
    )

    report = jsonable(report)
    if args.json:
        print(strict_json(report))
        return 0
    base = report["baselines"]
    cols = [("ctt", report), ("const-vel", base["constant_velocity"])]
    if base["no_mode_latent"] is not None:
        cols.append(("no-mode", base["no_mode_latent"]))
    print(f"checkpoint {report['checkpoint']}  K={report['num_modes']}  ranking={args.ranking}")
    print(f"{'metric':<16}" + "".join(f"{c:>12}" for c, _ in cols))
    for key in METRIC_KEYS:
        cells = []
        for _, r in cols:
            v = r.get(key)
            cells.append(f"{'-':>12}" if v is None else f"{v:>12.4g}")
        print(f"{key:<16}" + "".join(cells))
    if "latency" in report:
        lat = report["latency"]
        print(
            f"latency (B={lat['batch_size']}, K={lat['num_modes']}): one-shot "
            f"{lat['one_shot_s'] * 1e3:.1f} ms, "
            f"autoregressive {lat['autoregressive_s'] * 1e3:.1f} ms"
        )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m ctt_rl.train.eval_ctt``; expected errors print one line, exit 2."""
    return module_main(
        argv,
        __doc__,
        add_eval_arguments,
        run_from_args,
        prog="python -m ctt_rl.train.eval_ctt",
        name="eval-ctt",
        raw_description=True,
        errors=(DatasetError, OSError, ValueError),
    )


if __name__ == "__main__":
    sys.exit(main())

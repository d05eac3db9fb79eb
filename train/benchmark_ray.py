"""Ray executor of the benchmark grid (``ctt-rl benchmark --executor ray``).

Each run of the grid (a training seed with its evaluation, or a baseline's evaluation) is
one Ray task that builds it exactly as the local executor does, under the same on-disk
lock and cache (``OUT/runs``, ``OUT/locks``): a finished run is read back, not rebuilt,
whichever executor built it, and the driver assembles the same table. A training run
asks Ray for ``num_procs`` CPUs (its worker processes, one torch thread each), any other
run for one.

Ray is an optional extra (``pip install ctt-rl[cluster]``). Without ``address`` a local
Ray instance is started with this machine's CPUs (or ``num_cpus``); with one, the tasks
go to that cluster, whose nodes need ctt-rl installed and ``OUT`` on a file system they
all share (the runs are cached there, and the locks are ``fcntl`` locks on it).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

from ctt_rl.train.benchmark_config import BenchmarkConfig, run_lock

__all__ = ["run_units_ray"]

Unit = tuple[str, Callable[[], dict[str, Any]], int]
"""``(lock key, build function, CPUs)``: one run of the grid."""


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as e:  # the optional extra
        raise RuntimeError(
            "--executor ray needs Ray: pip install 'ctt-rl[cluster]' (or pip install ray); "
            "the default --executor local needs nothing more"
        ) from e
    return ray


def _build(cfg: BenchmarkConfig, key: str, build: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """One run, inside a Ray task: under the run's lock, as the local executor builds it."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)  # one torch thread per CPU of the task (train-rl's workers too)
    with run_lock(cfg, key, wait=True):
        return build()


def run_units_ray(
    cfg: BenchmarkConfig,
    units: list[Unit],
    say: Callable[[str], None],
    address: str | None = None,
    num_cpus: int | None = None,
) -> dict[str, dict[str, Any]]:
    """Build ``units`` as Ray tasks; return ``{key: result}`` once all have finished.

    Args:
        cfg: the benchmark (its ``out`` holds the cache and the locks).
        units: the runs to build.
        say: progress lines (each run as it finishes).
        address: a running Ray cluster (``ray.init(address=...)``); ``None``: a local
            instance, started here and shut down at the end.
        num_cpus: CPUs of the local instance (``None``: the machine's); ignored with
            ``address``.

    Raises:
        RuntimeError: if Ray is not installed.
        ValueError: if a unit asks for more CPUs than the local instance has.
    """
    ray = _import_ray()
    started = False
    if not ray.is_initialized():
        if address is None:
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
        started = True
    try:
        have = int(ray.cluster_resources().get("CPU", 0))
        need = max((cpus for _, _, cpus in units), default=0)
        if address is None and need > have:
            raise ValueError(
                f"a run needs {need} CPUs (--num-procs) but the local Ray instance has {have}"
            )
        task = ray.remote(_build)
        refs = {
            task.options(num_cpus=cpus, name=key).remote(cfg, key, build): key
            for key, build, cpus in units
        }
        out: dict[str, dict[str, Any]] = {}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            key = refs[ready[0]]
            out[key] = ray.get(ready[0])
            r = out[key]
            say(
                f"{key}: success {r['success_rate']:.2f}, collision {r['collision_rate']:.2f} (ray)"
            )
        return out
    finally:
        if started:
            ray.shutdown()

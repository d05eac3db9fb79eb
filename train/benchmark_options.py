"""The options of ``ctt-rl benchmark`` and the :class:`BenchmarkConfig` they make.

The options are generated from the config's fields (:mod:`ctt_rl.train.options`).
"""

from __future__ import annotations

import argparse

from ctt_rl.argtypes import positive_int
from ctt_rl.train.benchmark_config import SHIP, BenchmarkConfig
from ctt_rl.train.options import add_options, config_kwargs

__all__ = ["QUICK", "add_arguments", "config_from_args"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``ctt-rl benchmark``.

    One per :class:`BenchmarkConfig` field, and the run's ``--quick``, ``--ship`` and
    ``--json``.
    """
    add_options(p, BenchmarkConfig, track_given=True)
    p.add_argument("--quick", action="store_true", help="a reduced run of a few minutes")
    p.add_argument(
        "--ship",
        action="store_true",
        help=f"copy the finished {' / '.join(SHIP)} policies into the package (ctt_rl/policies)",
    )
    p.add_argument("--json", action="store_true", help='print {"rows": [...]} as one JSON object')
    p.add_argument(
        "--results",
        action="store_true",
        help="print the table of the runs already built (default --out: the committed "
        "full-budget benchmark, experiments/benchmark_r11), building nothing",
    )
    p.add_argument(
        "--executor",
        choices=("local", "ray"),
        default="local",
        help="local: the runs one after another in this process (processes started on one "
        "--out split them); ray: every run a Ray task (pip install 'ctt-rl[cluster]')",
    )
    p.add_argument(
        "--address",
        default=None,
        help="with --executor ray: a running Ray cluster (default: a local instance); its "
        "nodes need ctt-rl and --out on a shared file system",
    )
    p.add_argument(
        "--ray-cpus",
        type=positive_int,
        default=None,
        help="with --executor ray and no --address: CPUs of the local instance (default: all)",
    )


QUICK = {
    "scenarios": ("highway", "merge"),
    "seeds": 1,
    "budget": 256,
    "episodes": 8,
    "eval_every": 128,
    "eval_episodes": 4,
    "num_envs": 4,
    "num_procs": 1,
    "n_steps": None,
    "anchor_steps": 500,
    "use_shipped": True,
}


def config_from_args(args: argparse.Namespace) -> BenchmarkConfig:
    """The :class:`BenchmarkConfig` of parsed options.

    ``--quick`` sets the sizes of :data:`QUICK` wherever an option is not given on the
    command line, even with its default value (``--quick --scenarios roundabout`` runs
    the roundabout only, ``--quick --episodes 100`` evaluates 100 episodes).
    """
    kw = config_kwargs(args, BenchmarkConfig)
    if args.quick:  # reduced sizes, except for the options given on the command line
        given = getattr(args, "given", frozenset())
        kw.update({k: v for k, v in QUICK.items() if k not in given})
    return BenchmarkConfig(**kw)

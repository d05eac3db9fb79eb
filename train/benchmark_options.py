"""The options of ``ctt-rl benchmark`` and the :class:`BenchmarkConfig` they make."""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ctt_rl.argtypes import positive_int
from ctt_rl.envs.config import TRAFFIC_POLICIES, EnvConfig
from ctt_rl.train.benchmark_config import PLANNERS, SCENARIO_IDS, SHIP, BenchmarkConfig

__all__ = ["QUICK", "add_arguments", "config_from_args", "parse_env_fields"]


def parse_env_fields(items: Sequence[str]) -> dict[str, Any]:
    """``KEY=VALUE`` strings as :class:`EnvConfig` fields (values parsed as JSON, else text).

    Raises:
        ValueError: a malformed item or a key that is not an ``EnvConfig`` field.
    """
    names = {f.name for f in dataclasses.fields(EnvConfig)}
    fixed = {"scenario", "action_type", "traffic"}
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--env {item!r}: expected KEY=VALUE")
        if key not in names or key in fixed:
            valid = ", ".join(sorted(names - fixed))
            raise ValueError(f"--env {key!r} is not an environment field; valid: {valid}")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


class _Given(argparse.Action):
    """Store an option's value and record that it was given (``--quick`` keeps it)."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        setattr(namespace, self.dest, values)
        namespace.given = {*getattr(namespace, "given", ()), self.dest}


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``ctt-rl benchmark``."""
    d = BenchmarkConfig
    p.set_defaults(given=frozenset())
    p.add_argument(
        "--out",
        type=Path,
        default=Path("out/benchmark"),
        help="directory of the table and its run cache; rerunning fills in what is missing, "
        "and processes started on the same one share its runs; the table written holds the "
        "--scenarios and --planners of this invocation (default: %(default)s)",
    )
    p.add_argument(
        "--scenarios",
        action=_Given,
        nargs="+",
        default=list(d.scenarios),
        choices=list(SCENARIO_IDS),
        metavar="SCENARIO",
        help=f"any of {', '.join(SCENARIO_IDS)} (default: all)",
    )
    p.add_argument(
        "--planners",
        nargs="+",
        default=list(d.planners),
        choices=list(PLANNERS),
        metavar="PLANNER",
        help=f"any of {', '.join(PLANNERS)} (default: all)",
    )
    p.add_argument(
        "--seeds",
        action=_Given,
        type=positive_int,
        default=d.seeds,
        help="training seeds per RL planner, 0 .. SEEDS-1 (default: %(default)s)",
    )
    p.add_argument(
        "--budget",
        action=_Given,
        type=positive_int,
        default=d.budget,
        help="training decisions per run (default: %(default)s)",
    )
    p.add_argument(
        "--episodes",
        action=_Given,
        type=positive_int,
        default=d.episodes,
        help="held-out evaluation episodes per run, seeds 10 000 on (default: %(default)s)",
    )
    p.add_argument(
        "--eval-every",
        action=_Given,
        type=positive_int,
        default=d.eval_every,
        help="decisions between the periodic evaluations of the learning curves "
        "(default: %(default)s)",
    )
    p.add_argument(
        "--eval-episodes",
        action=_Given,
        type=positive_int,
        default=d.eval_episodes,
        help="episodes of each periodic evaluation (default: %(default)s)",
    )
    p.add_argument(
        "--num-envs",
        action=_Given,
        type=positive_int,
        default=d.num_envs,
        help="scenes per batch, in training and evaluation (default: %(default)s)",
    )
    p.add_argument(
        "--traffic",
        default=d.traffic,
        choices=TRAFFIC_POLICIES,
        help="traffic policy of our environments (default: %(default)s)",
    )
    p.add_argument(
        "--anchor-steps",
        action=_Given,
        type=positive_int,
        default=d.anchor_steps,
        help="training steps of highway-env's DQN recipe (default: %(default)s)",
    )
    p.add_argument(
        "--n-steps",
        type=positive_int,
        default=None,
        help="PPO rollout length per scene (default: the algorithm's, 128 for PPO)",
    )
    p.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an EnvConfig field for every environment, e.g. follow_guard=traffic (repeatable; "
        "an --out directory keeps the setting it was built with)",
    )
    p.add_argument("--no-gifs", action="store_true", help="write no GIF of an episode per planner")
    p.add_argument("--quick", action="store_true", help="a reduced run of a few minutes")
    p.add_argument(
        "--ship",
        action="store_true",
        help=f"copy the finished {' / '.join(SHIP)} policies into the package (ctt_rl/policies)",
    )
    p.add_argument("--json", action="store_true", help='print {"rows": [...]} as one JSON object')


QUICK = {
    "scenarios": ("highway", "merge"),
    "seeds": 1,
    "budget": 256,
    "episodes": 8,
    "eval_every": 128,
    "eval_episodes": 4,
    "num_envs": 4,
    "anchor_steps": 500,
    "use_shipped": True,
}


def config_from_args(args: argparse.Namespace) -> BenchmarkConfig:
    """The :class:`BenchmarkConfig` of parsed options.

    ``--quick`` sets the sizes of :data:`QUICK` wherever an option is not given on the
    command line, even with its default value (``--quick --scenarios roundabout`` runs
    the roundabout only, ``--quick --episodes 100`` evaluates 100 episodes).
    """
    kw: dict[str, Any] = {
        "out": str(args.out),
        "scenarios": tuple(args.scenarios),
        "planners": tuple(args.planners),
        "seeds": args.seeds,
        "budget": args.budget,
        "episodes": args.episodes,
        "eval_every": args.eval_every,
        "eval_episodes": args.eval_episodes,
        "num_envs": args.num_envs,
        "traffic": args.traffic,
        "anchor_steps": args.anchor_steps,
        "n_steps": args.n_steps,
        "gifs": not args.no_gifs,
        "env_kwargs": tuple(sorted(parse_env_fields(args.env).items())),
    }
    if args.quick:  # reduced sizes, except for the options given on the command line
        given = getattr(args, "given", frozenset())
        kw.update({k: v for k, v in QUICK.items() if k not in given})
    return BenchmarkConfig(**kw)

"""What a benchmark is: its scenarios and planners, :class:`BenchmarkConfig`, the run cache.

The planner table (:data:`PLANNERS`), the settings of one benchmark, and what the run
and output modules share about ``OUT``: the name of a cached held-out evaluation
(:func:`eval_file`), the lock a run is built under (:func:`run_lock`) and the decisions
a learning curve takes to reach a success level (:func:`first_reach`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ctt_rl.agents.baselines import BASELINE_ENV, PACED_MODE_ENV
from ctt_rl.agents.evaluate import EVAL_KEYS
from ctt_rl.agents.prior import PRIOR_ENV
from ctt_rl.argtypes import positive_int
from ctt_rl.envs.config import TRAFFIC_POLICIES, EnvConfig, revision_tag
from ctt_rl.train.options import option

__all__ = [
    "CI_RATES",
    "PLANNERS",
    "PLANNER_ENV",
    "PRIOR_PLANNERS",
    "ROW_KEYS",
    "SCENARIO_IDS",
    "SHIP",
    "BenchmarkConfig",
    "RunBusy",
    "eval_file",
    "first_reach",
    "parse_env_fields",
    "planner_env",
    "run_lock",
]

SCENARIO_IDS = {
    "highway": "ctt_rl/Highway-v0",
    "merge": "ctt_rl/Merge-v0",
    "roundabout": "ctt_rl/Roundabout-v0",
    "intersection": "ctt_rl/Intersection-v0",
}


PLANNERS: dict[str, tuple[str, str, str]] = {
    "mode_ppo": ("rl", "mode", "MaskablePPO"),
    "mode_ppo_prior": ("rl", "mode", "MaskablePPO"),
    "mode_pace_ppo": ("rl", "mode", "MaskablePPO"),
    "trajectory_ppo": ("rl", "trajectory", "PPO"),
    "trajectory_ppo_prior": ("rl", "trajectory", "PPO"),
    "trajectory_sac": ("rl", "trajectory", "SAC"),
    "control_ppo": ("rl", "control", "PPO"),
    "meta_dqn": ("rl", "meta", "DQN"),
    "ctt_greedy": ("rule", "mode", ""),
    "idm": ("rule", "control", ""),
    "random_mode": ("rule", "mode", ""),
    "ctt_plan": ("rule", "trajectory", ""),
    "constant_speed": ("rule", "trajectory", ""),
    "brake": ("rule", "trajectory", ""),
    "oracle": ("rule", "trajectory", ""),
    "mode_oracle": ("rule", "mode", ""),
    "mode_pace_oracle": ("rule", "mode", ""),
    "pdm_closed": ("rule", "trajectory", ""),
    "highway_env_dqn": ("anchor", "meta", "DQN"),
}
"""planner -> (kind, action type, algorithm)."""


PRIOR_PLANNERS = frozenset({"mode_ppo_prior", "trajectory_ppo_prior"})
"""RL planners whose policy starts from the CTT's prior (:mod:`ctt_rl.agents.prior`)."""


PLANNER_ENV: dict[str, dict[str, Any]] = {
    **{p: PRIOR_ENV[PLANNERS[p][1]] for p in PRIOR_PLANNERS if PLANNERS[p][1] in PRIOR_ENV},
    **BASELINE_ENV,
    "mode_pace_ppo": PACED_MODE_ENV,
}
"""planner -> :class:`EnvConfig` fields it needs (trained and evaluated with them)."""


def planner_env(cfg: BenchmarkConfig, planner: str) -> dict[str, Any]:
    """The benchmark's extra env fields plus the ones ``planner`` needs."""
    return {**dict(cfg.env_kwargs), **PLANNER_ENV.get(planner, {})}


CI_RATES = ("success_rate", "collision_rate", "at_fault_collision_rate")
"""The row rates that carry a 95 % Wilson interval (``KEY_ci95``, over the pooled episodes)."""

ROW_KEYS = (
    "scenario",
    "planner",
    *EVAL_KEYS,
    *(f"{k}_ci95" for k in CI_RATES),
    "decisions_to_80",
    "decisions_to_90",
    "train_wall_s",
    "budget",
    "seeds",
    "episodes",
)


SHIP = ("mode_ppo", "mode_ppo_prior", "trajectory_ppo")
"""The planners whose trained policies the package ships."""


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


def _env_items(items: Sequence[str]) -> tuple[tuple[str, Any], ...]:
    """``--env KEY=VALUE`` items as :attr:`BenchmarkConfig.env_kwargs`."""
    return tuple(sorted(parse_env_fields(items).items()))


_OUT_HELP = (
    "directory of the table and its run cache; rerunning fills in what is missing, and "
    "processes started on the same one share its runs; the table written holds the "
    "--scenarios and --planners of this invocation"
)


@dataclass(frozen=True)
class BenchmarkConfig:
    """One benchmark.

    Attributes:
        out: output and cache directory.
        scenarios: scenario names.
        planners: planner names (:data:`PLANNERS`).
        seeds: training seeds per RL planner, 0 .. seeds-1.
        budget: training decisions per RL run (the fixed decision budget).
        episodes: held-out evaluation episodes per planner and seed (episode seeds
            10 000 on).
        eval_every: decisions between the periodic evaluations of the learning curves
            (sample efficiency).
        eval_episodes: episodes of each periodic evaluation.
        num_envs: scenes per batch, in training and evaluation.
        num_procs: worker processes each training run's scenes are split over, one torch
            thread each (``train-rl --num-procs``). Not a setting of the table (a cached
            run may have used another): it changes the wall time and, where the CTT
            draws, which episodes a seed gives, not how they are distributed
            (:mod:`~ctt_rl.envs.procs`).
        traffic: traffic policy of our environments.
        anchor_steps: training steps of highway-env's DQN recipe.
        n_steps: PPO rollout length per scene (``None``: the algorithm's, 128 for PPO).
            The default recipe, 64 scenes of 32-decision rollouts in 2 workers (2 048
            decisions per update, as 16 x 128), steps 32 scenes per worker's batch and
            trains 1.8x faster than 16 x 128 on 2 cores (docs/PERFORMANCE.md).
        gifs: write a GIF per scenario and planner.
        use_shipped: evaluate the package's shipped policy (:mod:`ctt_rl.agents.shipped`)
            of an RL planner instead of training one, where it ships one (``--quick``).
        policies_dir: where the shipped policies are (``None``: the package's).
        env_kwargs: extra :class:`EnvConfig` fields (tests use small scenes).

    Each field but ``use_shipped`` and ``policies_dir`` is an option of ``ctt-rl
    benchmark`` (:mod:`ctt_rl.train.options`; its extras in the field's metadata).
    """

    out: str = option(type=Path, cli_default=Path("out/benchmark"), help=_OUT_HELP)
    scenarios: tuple[str, ...] = option(
        tuple(SCENARIO_IDS),
        choices=list(SCENARIO_IDS),
        metavar="SCENARIO",
        help=f"any of {', '.join(SCENARIO_IDS)} (default: all)",
    )
    planners: tuple[str, ...] = option(
        tuple(PLANNERS),
        choices=list(PLANNERS),
        metavar="PLANNER",
        help=f"any of {', '.join(PLANNERS)} (default: all)",
    )
    seeds: int = option(3, type=positive_int)
    budget: int = option(100_000, type=positive_int)
    episodes: int = option(100, type=positive_int)
    eval_every: int = option(5_000, type=positive_int)
    eval_episodes: int = option(50, type=positive_int)
    num_envs: int = option(64, type=positive_int)
    num_procs: int = option(2, type=positive_int)
    traffic: str = option("ctt", choices=TRAFFIC_POLICIES)
    anchor_steps: int = option(20_000, type=positive_int)
    n_steps: int | None = option(32, type=positive_int)
    gifs: bool = option(True, flag="--no-gifs", help="write no GIF of an episode per planner")
    use_shipped: bool = option(False, flag=None)
    policies_dir: str | None = option(None, flag=None)
    env_kwargs: tuple[tuple[str, Any], ...] = option(
        (),
        flag="--env",
        action="append",
        cli_default=[],
        metavar="KEY=VALUE",
        convert=_env_items,
        help="an EnvConfig field for every environment, e.g. follow_guard=traffic "
        "(repeatable; an --out directory keeps the setting it was built with)",
    )

    def __post_init__(self) -> None:
        bad = [p for p in self.planners if p not in PLANNERS]
        if bad:
            raise ValueError(f"unknown planner(s) {bad}; valid: {', '.join(PLANNERS)}")
        bad = [s for s in self.scenarios if s not in SCENARIO_IDS]
        if bad:
            raise ValueError(f"unknown scenario(s) {bad}; valid: {', '.join(SCENARIO_IDS)}")
        counts = ("seeds", "budget", "episodes", "eval_every", "eval_episodes", "num_envs")
        for name in (*counts, "num_procs", "anchor_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.n_steps is not None and self.n_steps < 1:
            raise ValueError(f"n_steps must be >= 1, got {self.n_steps}")
        if self.num_procs > self.num_envs:
            raise ValueError(
                f"num_procs={self.num_procs} exceeds num_envs={self.num_envs} (scenes per worker)"
            )
        # each planner's environment, as it will be built: bad --env fields (or ones a
        # planner's own fields clash with) fail now, before settings.json ties the --out
        for scenario in self.scenarios:
            for planner in self.planners:
                kind, action_type, _ = PLANNERS[planner]
                if kind == "anchor":
                    continue
                try:
                    EnvConfig(
                        scenario=scenario,
                        action_type=action_type,
                        traffic=self.traffic,
                        **planner_env(self, planner),
                    )
                except (TypeError, ValueError) as e:
                    raise ValueError(f"{planner} on {scenario}: {e}") from None


def eval_file(cfg: BenchmarkConfig, scenario: str, action_type: str) -> str:
    """File name of a cached held-out evaluation: its size and the env revision tag."""
    return f"eval_{cfg.episodes}_{revision_tag(scenario, action_type)}.json"


def first_reach(curve: list[dict], level: float) -> float | None:
    """Decisions of the first row of a learning curve whose success rate reaches ``level``.

    ``None`` if no row does.
    """
    for row in curve:
        if row["success_rate"] >= level:
            return float(row["decisions"])
    return None


class RunBusy(Exception):
    """Another benchmark process holds this run's lock (it is training or evaluating it)."""


@contextlib.contextmanager
def run_lock(cfg: BenchmarkConfig, key: str, wait: bool) -> Iterator[None]:
    """Hold ``OUT/locks/KEY.lock`` (``fcntl.flock``) while a run is built.

    Two benchmark processes on one ``--out`` then split its runs between them instead of
    training the same one twice; the lock goes with the process, so a killed run leaves
    no stale lock behind.

    Raises:
        RunBusy: if ``wait`` is false and another process holds the lock.
    """
    path = Path(cfg.out) / "locks" / f"{key}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            raise RunBusy(key) from None
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)

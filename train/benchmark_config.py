"""What a benchmark is: its scenarios and planners, :class:`BenchmarkConfig`, the run cache.

The planner table (:data:`PLANNERS`), the settings of one benchmark, and what the run
and output modules share about ``OUT``: the name of a cached held-out evaluation
(:func:`eval_file`), the lock a run is built under (:func:`run_lock`) and the decisions
a learning curve takes to reach a success level (:func:`first_reach`).
"""

from __future__ import annotations

import contextlib
import fcntl
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ctt_rl.agents.baselines import BASELINE_ENV
from ctt_rl.agents.evaluate import EVAL_KEYS
from ctt_rl.agents.prior import PRIOR_ENV
from ctt_rl.envs.config import EnvConfig, revision_tag

__all__ = [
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
    "highway_env_dqn": ("anchor", "meta", "DQN"),
}
"""planner -> (kind, action type, algorithm)."""


PRIOR_PLANNERS = frozenset({"mode_ppo_prior", "trajectory_ppo_prior"})
"""RL planners whose policy starts from the CTT's prior (:mod:`ctt_rl.agents.prior`)."""


PLANNER_ENV: dict[str, dict[str, Any]] = {
    **{p: PRIOR_ENV[PLANNERS[p][1]] for p in PRIOR_PLANNERS if PLANNERS[p][1] in PRIOR_ENV},
    **BASELINE_ENV,
}
"""planner -> :class:`EnvConfig` fields it needs (trained and evaluated with them)."""


def planner_env(cfg: BenchmarkConfig, planner: str) -> dict[str, Any]:
    """The benchmark's extra env fields plus the ones ``planner`` needs."""
    return {**dict(cfg.env_kwargs), **PLANNER_ENV.get(planner, {})}


ROW_KEYS = (
    "scenario",
    "planner",
    *EVAL_KEYS,
    "decisions_to_80",
    "decisions_to_90",
    "train_wall_s",
    "seeds",
    "episodes",
)


SHIP = ("mode_ppo", "mode_ppo_prior", "trajectory_ppo")
"""The planners whose trained policies the package ships."""


@dataclass(frozen=True)
class BenchmarkConfig:
    """One benchmark.

    Attributes:
        out: output and cache directory.
        scenarios: scenario names.
        planners: planner names (:data:`PLANNERS`).
        seeds: training seeds per RL planner.
        budget: training decisions per RL run (the fixed decision budget).
        episodes: held-out evaluation episodes per planner and seed.
        eval_every: decisions between periodic evaluations (sample efficiency).
        eval_episodes: episodes per periodic evaluation.
        num_envs: scenes per training batch.
        traffic: traffic policy of our environments.
        anchor_steps: training steps of the highway-env DQN recipe.
        n_steps: PPO rollout length per scene (``None``: the factory's 128); small
            budgets need short rollouts to get more than a handful of updates.
        gifs: write a GIF per scenario and planner.
        use_shipped: evaluate the package's shipped policy (:mod:`ctt_rl.pretrained`)
            of an RL planner instead of training one, where it ships one (``--quick``).
        policies_dir: where the shipped policies are (``None``: the package's).
        env_kwargs: extra :class:`EnvConfig` fields (tests use small scenes).
    """

    out: str
    scenarios: tuple[str, ...] = tuple(SCENARIO_IDS)
    planners: tuple[str, ...] = tuple(PLANNERS)
    seeds: int = 3
    budget: int = 100_000
    episodes: int = 100
    eval_every: int = 5_000
    eval_episodes: int = 20
    num_envs: int = 8
    traffic: str = "ctt"
    anchor_steps: int = 20_000
    n_steps: int | None = None
    gifs: bool = True
    use_shipped: bool = False
    policies_dir: str | None = None
    env_kwargs: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        bad = [p for p in self.planners if p not in PLANNERS]
        if bad:
            raise ValueError(f"unknown planner(s) {bad}; valid: {', '.join(PLANNERS)}")
        bad = [s for s in self.scenarios if s not in SCENARIO_IDS]
        if bad:
            raise ValueError(f"unknown scenario(s) {bad}; valid: {', '.join(SCENARIO_IDS)}")
        counts = ("seeds", "budget", "episodes", "eval_every", "eval_episodes", "num_envs")
        for name in (*counts, "anchor_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.n_steps is not None and self.n_steps < 1:
            raise ValueError(f"n_steps must be >= 1, got {self.n_steps}")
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

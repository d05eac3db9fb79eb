"""Sanity gates of the traffic and the score (``ctt-rl bench --sanity``).

Before a benchmark number is trusted, the environment must pass checks whose right answer
is known, on ``episodes`` held-out episodes per scenario with CTT traffic
(:func:`~ctt_rl.agents.evaluate.evaluate`, seeds from ``seed``):

* ``brake_hit``: an ego that stops in its lane (``brake``) is hit (a collision it is not
  at fault in, :mod:`ctt_rl.envs.fault`) in at most 1 % of the episodes: the traffic
  must not drive into a car that brakes and stands (the ego's own collisions while it
  slows on the trajectory actions' 2 m/s² ramp, into a junction's crossing traffic, are
  its fault and counted in its ``collision_rate``);
* ``idm_traffic_collisions``: with an IDM ego, traffic crashes into traffic in at most
  1 % of the episodes;
* ``constant_speed_success`` and ``random_mode_success``: below 90 % (the scenario is
  not solved without planning);
* ``oracle_success`` at least 95 % and ``oracle_at_fault`` at most 1 %: the privileged
  look-ahead planner (:mod:`ctt_rl.agents.oracle`) solves the scenario (it is slow:
  about 12 simulator copies per decision; ``oracle=False`` leaves it out).

Every rate comes with its 95 % Wilson interval. A gate passes on its observed rate. The
baselines of a scenario play the same held-out starts, simulated once
(:class:`~ctt_rl.agents.evaluate.HeldOutStarts`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from ctt_rl.agents.baselines import BASELINE_ENV, baseline
from ctt_rl.agents.evaluate import HeldOutStarts, evaluate, wilson_interval
from ctt_rl.envs.config import EnvConfig

__all__ = ["GATES", "SANITY_SCENARIOS", "sanity_gates"]

SANITY_SCENARIOS = ("highway", "merge", "roundabout", "intersection")

GATES: dict[str, tuple[str, str, str, float]] = {
    "brake_hit": ("brake", "hit_rate", "<=", 0.01),
    "idm_traffic_collisions": ("idm", "traffic_collision_rate", "<=", 0.01),
    "constant_speed_success": ("constant_speed", "success_rate", "<", 0.90),
    "random_mode_success": ("random_mode", "success_rate", "<", 0.90),
    "oracle_success": ("oracle", "success_rate", ">=", 0.95),
    "oracle_at_fault": ("oracle", "at_fault_collision_rate", "<=", 0.01),
}
"""gate -> (baseline, the evaluate() rate, comparison, threshold)."""


_OPS = {
    "<=": lambda v, t: v <= t,
    "<": lambda v, t: v < t,
    ">=": lambda v, t: v >= t,
}


def sanity_gates(
    episodes: int = 100,
    scenarios: Sequence[str] = SANITY_SCENARIOS,
    seed: int = 10_000,
    num_envs: int = 8,
    progress: bool = True,
    oracle: bool = True,
    **overrides: Any,
) -> dict[str, Any]:
    """Every gate of every scenario (module doc).

    Args:
        episodes: held-out episodes per scenario and baseline.
        scenarios: the scenarios.
        seed: the held-out seed of :func:`~ctt_rl.agents.evaluate.evaluate`.
        num_envs: scenes per batch.
        progress: progress bars (stderr).
        oracle: include the oracle's gates.
        **overrides: further :class:`~ctt_rl.envs.config.EnvConfig` fields (e.g.
            ``follow_guard``), applied to every run.

    Returns:
        ``{"scenarios": {scenario: {gate: {"value", "ci95", "threshold", "op", "pass"}}},
        "passed": bool, "episodes", "seed", "overrides"}``; each scenario also carries
        ``"runs"``: the baselines' whole :func:`evaluate` results.
    """
    out: dict[str, Any] = {}
    ok = True
    for sc in scenarios:
        runs: dict[str, dict[str, float]] = {}
        gates: dict[str, Any] = {}
        held_out = HeldOutStarts()  # the baselines play the same starts: drawn once
        for gate, (name, key, op, threshold) in GATES.items():
            if name == "oracle" and not oracle:
                continue
            if name not in runs:
                policy, action_type = baseline(name)
                fields = {**BASELINE_ENV.get(name, {}), **overrides}
                cfg = EnvConfig(scenario=sc, action_type=action_type, traffic="ctt", **fields)
                label = f"{sc} {name}" if progress else False
                runs[name] = evaluate(
                    policy,
                    cfg,
                    episodes=episodes,
                    seed=seed,
                    num_envs=num_envs,
                    progress=label,
                    held_out=held_out,
                )
            value = runs[name][key]
            passed = _OPS[op](value, threshold)
            ok &= passed
            gates[gate] = {
                "value": value,
                "ci95": wilson_interval(value, episodes),
                "op": op,
                "threshold": threshold,
                "pass": passed,
            }
        out[sc] = {**gates, "runs": runs}
    return {
        "scenarios": out,
        "passed": ok,
        "episodes": episodes,
        "seed": seed,
        "overrides": overrides,
    }

"""How much of the CTT's own plan the ``trajectory`` action space can express.

``plan_prior`` (:class:`~ctt_rl.envs.config.EnvConfig`) fits the ego's plan in the CTT's
most likely scene mode into a trajectory action (``[target speed, lateral target]``,
:func:`~ctt_rl.envs.lane_plans.plan_action`), and ``ctt_plan`` plays that action.
This diagnostic runs ``ctt_plan`` on held-out episodes and changes what the ego then
executes, to separate the traffic model's plan from the action space it is squeezed
into:

* ``fitted``: the fitted action, as ``ctt_plan`` plays it;
* ``exact``: the CTT's plan itself (positions and speeds; not a trajectory action);
* ``ctt_path``: the plan's positions with the fitted action's speed profile;
* ``ctt_speed``: the fitted action's lane path with the plan's speeds.

The ego's plan is swapped through the public ``ego_plan`` argument of
:meth:`~ctt_rl.envs.core.DrivingCore.step` (via :func:`evaluate`), the fit errors are read
from :attr:`~ctt_rl.envs.core.DrivingCore.plan_fit_error`. It also reports the fit's mean
distance over the decisions (median, 90th percentile and
the share above 2 m). ``python experiments/diagnose_plan_prior.py --scenario
intersection --variants fitted exact``.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from ctt_rl.agents.baselines import Baseline, baseline
from ctt_rl.agents.evaluate import evaluate
from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore

__all__ = ["VARIANTS", "diagnose", "main"]

VARIANTS = ("fitted", "exact", "ctt_path", "ctt_speed")


def _ego_plan(variant: str) -> Callable[[DrivingCore], Any] | None:
    """The ``ego_plan`` hook of :func:`evaluate` that executes ``variant`` of the CTT's plan.

    The parts of the CTT's most likely plan the variant takes (positions, speeds) replace
    those of the fitted action's lane path (:meth:`DrivingCore.step`'s ``ego_plan``).
    """
    if variant == "fitted":
        return None

    def plan(core: DrivingCore) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        ep = core.episode
        assert ep is not None
        xy = ep.ml_plan_xy if variant in ("exact", "ctt_path") else None
        speed = ep.ml_plan_speed if variant in ("exact", "ctt_speed") else None
        return xy, speed

    return plan


def _recording(policy: Baseline, fit_errors: list[float]) -> Baseline:
    """``policy``, recording the plan prior's fit error of every scene fitted for it."""

    def act(core: DrivingCore, rng: np.random.Generator) -> np.ndarray:
        err = core.plan_fit_error  # NaN where the latest observation fitted no plan
        fit_errors.extend(err[~torch.isnan(err)].tolist())
        return policy(core, rng)

    return act


def diagnose(
    scenario: str, variant: str, *, episodes: int = 100, num_envs: int = 8, **env: Any
) -> dict[str, Any]:
    """Held-out metrics of ``ctt_plan`` executed as ``variant``, and the fit errors.

    Args:
        scenario: a simulated scenario.
        variant: one of :data:`VARIANTS`.
        episodes: held-out episodes (the benchmark's seeds, 10 000 on).
        num_envs: scenes run at once.
        **env: further :class:`EnvConfig` fields (tests use small scenes).

    Raises:
        ValueError: an unknown variant.
    """
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; valid: {', '.join(VARIANTS)}")
    cfg = EnvConfig(scenario=scenario, action_type="trajectory", plan_prior=True, **env)
    errors: list[float] = []
    res = evaluate(
        _recording(baseline("ctt_plan")[0], errors),
        cfg,
        episodes=episodes,
        num_envs=num_envs,
        ego_plan=_ego_plan(variant),
    )
    e = np.asarray(errors)
    fit = {
        "fit_decisions": int(e.size),
        "fit_median_m": float(np.median(e)) if e.size else float("nan"),
        "fit_p90_m": float(np.quantile(e, 0.9)) if e.size else float("nan"),
        "fit_over_2m": float((e > 2.0).mean()) if e.size else float("nan"),
    }
    return {"scenario": scenario, "variant": variant, **res, **fit}


def main(argv: Sequence[str] | None = None) -> int:
    """Print one JSON line per variant."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--scenario", required=True)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    for v in args.variants:
        res = diagnose(args.scenario, v, episodes=args.episodes, num_envs=args.num_envs)
        print(json.dumps(res, default=float), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

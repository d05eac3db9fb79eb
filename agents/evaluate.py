"""Evaluate a policy on held-out episodes of a driving scenario (batched).

``evaluate(policy, cfg, episodes=100, seed=10_000)`` runs ``episodes`` episodes in
``num_envs`` scenes at once; episode ``i`` starts from ``SeedSequence([seed, i])``, so
the same seed gives the same held-out starts for every planner. Exactly the episodes
``0 .. episodes - 1`` are scored: a finished scene starts the next episode while any are
left. ``policy`` is a rule baseline (``policy(core, rng) -> actions``) or an SB3 model
(:func:`sb3_policy`).

The closed-loop score ``cls`` of an episode follows nuPlan's CLS (Dauner et al. 2023,
the nuPlan challenge's closed-loop score) on the metrics this simulator has::

    cls = [no at-fault collision] × [drivable-area compliant] × ddc × [progress_ratio >= 0.2]
          × (5 ttc_ok + 5 progress_ratio + 2 comfortable) / 12

with ``ddc`` the driving-direction compliance (1 below 2 m driven against the lane's
direction, 0.5 below 6 m, else 0), ``ttc_ok`` the time to collision never below 0.95 s,
``progress_ratio`` the route progress over the scenario's goal distance (at most 1; nuPlan
divides by the logged expert's), ``comfortable`` the episode's mean ``|jerk|`` at most
4.13 m/s³ (nuPlan's bound on the largest). nuPlan's speed-limit term is left out: the
maps have no limits.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore

__all__ = [
    "EVAL_KEYS",
    "JERK_BOUND",
    "TTC_THRESHOLD",
    "closed_loop_score",
    "evaluate",
    "sb3_policy",
    "wilson_interval",
]

EVAL_KEYS = (
    "success_rate",
    "collision_rate",
    "at_fault_collision_rate",
    "hit_rate",
    "offroad_rate",
    "progress_m",
    "mean_speed",
    "jerk",
    "mode_consistency",
    "traffic_collision_rate",
    "traffic_collisions_per_1000_vs",
    "guard_rate",
    "progress_ratio",
    "driving_direction_compliance",
    "ttc_compliance",
    "cls",
)


TTC_THRESHOLD = 0.95
"""nuPlan's least acceptable time to collision [s]."""
JERK_BOUND = 4.13
"""nuPlan's comfort bound on ``|jerk|`` [m/s³]."""


def closed_loop_score(m: dict[str, float]) -> dict[str, float]:
    """The driving-direction compliance, TTC compliance and ``cls`` of one episode.

    Args:
        m: the episode's metrics (:func:`~ctt_rl.envs.rewards.metrics` of its agent).

    Returns:
        ``{"driving_direction_compliance", "ttc_compliance", "cls"}`` (module doc).
    """
    wrong = m["wrong_way_m"]
    ddc = 1.0 if wrong < 2.0 else 0.5 if wrong < 6.0 else 0.0
    ttc_ok = float(m["min_ttc"] >= TTC_THRESHOLD)
    ratio = m["progress_ratio"]
    comfortable = float(m["jerk"] <= JERK_BOUND)
    gate = (1.0 - m["at_fault_collision"]) * (1.0 - m["off_road"]) * ddc * float(ratio >= 0.2)
    score = gate * (5 * ttc_ok + 5 * ratio + 2 * comfortable) / 12
    return {"driving_direction_compliance": ddc, "ttc_compliance": ttc_ok, "cls": score}


def wilson_interval(rate: float, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a rate observed in ``n`` trials (default: 95 %).

    Args:
        rate: the observed fraction in ``[0, 1]``.
        n: trials (``0``: the whole ``[0, 1]``).
        z: the normal quantile (1.96: 95 %).

    Returns:
        ``(low, high)``.
    """
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f"rate {rate} is not in [0, 1]")
    if n <= 0:
        return 0.0, 1.0
    z2 = z * z
    centre = (rate + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(rate * (1 - rate) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def sb3_policy(model: Any, deterministic: bool = True) -> Callable:
    """A ``policy(core, rng)`` from an SB3 model (MaskablePPO gets the action masks)."""
    maskable = type(model).__name__ == "MaskablePPO"

    def act(core: DrivingCore, rng: np.random.Generator) -> np.ndarray:
        obs = {k: v[:, 0] for k, v in core.observe().items()}
        kw = {"action_masks": core.action_masks()[:, 0]} if maskable else {}
        a, _ = model.predict(obs, deterministic=deterministic, **kw)
        a = np.asarray(a)
        return a.reshape(core.num_envs, 1, *a.shape[1:])

    return act


def evaluate(
    policy: Callable[[DrivingCore, np.random.Generator], np.ndarray],
    cfg: EnvConfig,
    *,
    episodes: int = 100,
    seed: int = 10_000,
    num_envs: int = 8,
    model: Any = None,
    ego_plan: Callable[[DrivingCore], Any] | None = None,
    progress: bool | str = False,
) -> dict[str, float]:
    """Mean metrics over ``episodes`` held-out episodes (module doc).

    ``ego_plan(core)``, called after ``policy`` at every decision, gives the plan the
    ego executes instead of its action's lane path (:meth:`DrivingCore.step`'s
    ``ego_plan``; ``None`` keeps the lane path), for diagnostics. ``progress``: a
    progress bar of the finished episodes on stderr (a string: its label).

    Returns:
        :data:`EVAL_KEYS` plus ``episodes`` and ``eval_decisions``: rates in ``[0, 1]``
        (``at_fault_collision_rate``: :mod:`ctt_rl.envs.fault`; ``hit_rate``: collisions
        the ego was not at fault in, it was hit),
        ``progress_m`` [m], ``mean_speed`` progress / episode time [m/s], ``jerk`` mean
        ``|jerk|`` [m/s³], ``mode_consistency`` (NaN for other action types),
        ``traffic_collision_rate`` the episodes in which traffic crashed into traffic,
        ``traffic_collisions_per_1000_vs`` such crashes per 1 000 traffic vehicle-seconds,
        ``guard_rate`` the follow guard's interventions per traffic car-step;
        ``progress_ratio``, ``driving_direction_compliance``, ``ttc_compliance`` and
        ``cls``: means over the episodes (:func:`closed_loop_score`).
    """
    if cfg.num_controlled != 1:
        raise ValueError("evaluate() scores single-ego environments")
    b = min(num_envs, episodes)
    core = DrivingCore(cfg, b, model=model)  # default: envs.models.shared_model
    rng = np.random.default_rng(seed)

    def start(i: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([seed, i]))

    core.reset([start(i) for i in range(b)])
    episode = np.arange(b)  # the episode each scene plays; -1 once it has none left
    next_ep = b
    rows: dict[int, dict[str, float]] = {}
    decisions = 0
    bar = tqdm(
        total=episodes,
        desc=progress if isinstance(progress, str) else "evaluate",
        unit="episode",
        disable=not progress,
        leave=False,
    )
    while (episode >= 0).any():
        active = episode >= 0
        actions = policy(core, rng)
        plan = ego_plan(core) if ego_plan is not None else None
        _, _, term, trunc, info = core.step(actions, ego_plan=plan)
        decisions += int(active.sum())
        done = np.flatnonzero((term[:, 0] | trunc) & active)
        for i in done:
            m = {k: float(v[i, 0]) for k, v in info["metrics"].items()}
            t = max(float(core.ep_t[i]) * cfg.dt, cfg.dt)
            rows[int(episode[i])] = {
                **m,
                **closed_loop_score(m),
                "mean_speed": m["progress_m"] / t,
            }
        bar.update(len(done))
        # exactly `episodes` episodes: finished scenes take the next ones while any are
        # left, the rest stop (done scenes are not stepped)
        reset = list(done[: max(0, episodes - next_ep)])
        episode[done] = -1
        if reset:
            episode[reset] = np.arange(next_ep, next_ep + len(reset))
            core.reset([start(int(episode[i])) for i in reset], reset)
            next_ep += len(reset)
    bar.close()
    assert sorted(rows) == list(range(episodes))
    rows = [rows[i] for i in range(episodes)]

    def mean(key: str) -> float:
        vals = [r[key] for r in rows if key in r]
        return float(np.mean(vals)) if vals else float("nan")

    return {
        "success_rate": mean("success"),
        "collision_rate": mean("collision"),
        "at_fault_collision_rate": mean("at_fault_collision"),
        "hit_rate": float(np.mean([r["collision"] and not r["at_fault_collision"] for r in rows])),
        "offroad_rate": mean("off_road"),
        "progress_m": mean("progress_m"),
        "mean_speed": mean("mean_speed"),
        "jerk": mean("jerk"),
        "mode_consistency": mean("mode_consistency"),
        "traffic_collision_rate": float(np.mean([r["traffic_collisions"] > 0 for r in rows])),
        "traffic_collisions_per_1000_vs": 1000.0
        * sum(r["traffic_collisions"] for r in rows)
        / max(sum(r["traffic_vehicle_s"] for r in rows), 1e-9),
        "guard_rate": mean("guard_rate"),
        "progress_ratio": mean("progress_ratio"),
        "driving_direction_compliance": mean("driving_direction_compliance"),
        "ttc_compliance": mean("ttc_compliance"),
        "cls": mean("cls"),
        "episodes": float(len(rows)),
        "eval_decisions": float(decisions),
    }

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

Every key of :data:`CI_MEANS` (a mean over the episodes of a per-episode value, ``cls``
included: it is scored per episode) comes with its 95 % percentile-bootstrap interval
``KEY_ci95 = [low, high]`` over the episodes (:func:`bootstrap_interval`, 2 000
resamples, seed 0: the same episodes give the same interval). Rates of episodes get
Wilson intervals instead (:func:`wilson_interval`; the benchmark rows carry them).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.episode import start_bank_key
from ctt_rl.envs.held_out import held_out_start
from ctt_rl.envs.scenarios import Start

__all__ = [
    "CI_MEANS",
    "EVAL_KEYS",
    "JERK_BOUND",
    "TTC_THRESHOLD",
    "bootstrap_interval",
    "closed_loop_score",
    "evaluate",
    "held_out_expert",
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
    "restarts_per_1000_vs",
    "removed_per_1000_vs",
    "progress_ratio",
    "driving_direction_compliance",
    "ttc_compliance",
    "cls",
)

CI_MEANS = (
    "progress_m",
    "mean_speed",
    "jerk",
    "mode_consistency",
    "guard_rate",
    "progress_ratio",
    "driving_direction_compliance",
    "cls",
)
"""The :data:`EVAL_KEYS` that are means over the episodes of a real per-episode value.

:func:`evaluate` gives each a 95 % percentile-bootstrap interval ``KEY_ci95`` over the
episodes (:func:`bootstrap_interval`). Not here: the rates of episodes with an event
(``success_rate``, ``collision_rate``, ``hit_rate``, ``ttc_compliance``, ...; Wilson
intervals, :func:`wilson_interval`), ``traffic_collisions_per_1000_vs``,
``restarts_per_1000_vs`` and ``removed_per_1000_vs`` (ratios of sums over the episodes,
not means of per-episode values).
"""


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


_BOOTSTRAP_CHUNK = 1 << 20
"""Resampled values drawn per vectorised batch in :func:`bootstrap_interval` (memory)."""


def bootstrap_interval(
    values: Sequence[float] | np.ndarray,
    *,
    resamples: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile-bootstrap interval of the mean of ``values`` (default: 95 %).

    Draws ``resamples`` samples of ``n`` values with replacement (one seeded
    :class:`numpy.random.Generator`, vectorised in batches of about 2**20 values), takes
    each one's mean, and returns the ``(1 - level) / 2`` and ``(1 + level) / 2``
    quantiles of those means (linear interpolation), clipped to ``[min, max]`` of the
    values (where every mean lies; a constant sample gives exactly ``(c, c)``). The
    result depends only on the values, their order, ``resamples``, ``level`` and
    ``seed``.

    Non-finite values (NaN, ±inf) are dropped first: the interval is that of the finite
    values' mean. With no finite value it is ``(nan, nan)``, as :func:`evaluate`'s mean
    of no values is NaN. One finite value gives a zero-width interval at it (a bootstrap
    cannot see the spread of one value).

    Args:
        values: the per-episode values, shape ``(n,)``, in their unit (the interval is
            in the same unit).
        resamples: bootstrap resamples (at least 1).
        level: the coverage, in ``(0, 1)``.
        seed: the resampling generator's seed.

    Returns:
        ``(low, high)``, floats with ``low <= high``.

    Raises:
        ValueError: ``values`` not one-dimensional, ``resamples < 1`` or ``level``
            outside ``(0, 1)``.
    """
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"values must be one-dimensional, got shape {x.shape}")
    if resamples < 1:
        raise ValueError(f"resamples {resamples} is not at least 1")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level {level} is not in (0, 1)")
    x = x[np.isfinite(x)]
    n = x.size
    if n == 0:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = np.empty(resamples)
    batch = max(1, _BOOTSTRAP_CHUNK // n)  # resamples per draw: (batch, n) indices
    for start in range(0, resamples, batch):
        m = min(batch, resamples - start)
        means[start : start + m] = x[rng.integers(0, n, size=(m, n))].mean(axis=1)
    alpha = (1.0 - level) / 2.0
    low, high = np.clip(np.quantile(means, [alpha, 1.0 - alpha]), x.min(), x.max())
    return float(low), float(high)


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


class HeldOutStarts:
    """Held-out episode starts, simulated once and handed out again (repeated evaluations).

    Episode ``i`` of an evaluation with ``seed`` draws its start from the generator
    ``SeedSequence([seed, i])``, so a training run's periodic evaluations simulate the
    same warm-ups every time. Passed to :func:`evaluate`, this keeps each start and its
    generator as they are after the draw, and hands out copies of both: the evaluation
    is the same bit for bit, without simulating the start again. Entries are keyed by
    the start settings (:func:`~ctt_rl.envs.episode.start_bank_key`), ``seed`` and ``i``,
    and come from disk where another evaluation on the machine drew them
    (:func:`~ctt_rl.envs.held_out.held_out_start`).
    """

    def __init__(self) -> None:
        self._memo: dict[tuple[str, int, int], tuple[Start, np.random.Generator]] = {}

    def __len__(self) -> int:
        return len(self._memo)

    def draw(self, cfg: EnvConfig, seed: int, i: int) -> tuple[Start, np.random.Generator]:
        """Episode ``i``'s start and its generator after the draw (copies of both).

        Args:
            cfg: the settings, ``start_bank=0`` (held-out starts are always fresh).
            seed: the evaluation's seed.
            i: the episode.
        """
        if cfg.start_bank:
            raise ValueError("held-out starts are drawn fresh: pass cfg with start_bank=0")
        bank = start_bank_key(cfg)
        key = (json.dumps(bank, sort_keys=True), int(seed), int(i))
        if key not in self._memo:
            self._memo[key] = held_out_start(bank, seed, i)
        start, rng = self._memo[key]
        return copy.deepcopy(start), copy.deepcopy(rng)


def held_out_expert(cfg: EnvConfig) -> str:
    """``"all"`` where ``cfg``'s held-out starts must be finished by the logged expert.

    That is ``cfg.expert_starts == "all"``, and ``"held_out"`` (the default) in episodes
    of the scenario's length or longer: in a shortened episode (``episode_sec`` below the
    scenario's, as tests and quick runs have) no route can be finished, so its starts are
    drawn without the condition. Else ``"off"``.
    """
    if cfg.expert_starts == "all":
        return "all"
    full = cfg.episode_sec is None or cfg.episode_sec >= cfg.spec.episode_sec
    return "all" if cfg.expert_starts == "held_out" and full else "off"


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
    episode_values: bool = False,
    held_out: HeldOutStarts | None = None,
    watch: Callable[[DrivingCore, np.ndarray, np.ndarray, dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Mean metrics over ``episodes`` held-out episodes (module doc).

    The episodes' starts are drawn fresh from ``seed`` whatever ``cfg.start_bank`` says
    (a start bank is a training set, :mod:`~ctt_rl.envs.start_bank`), and they are
    starts whose logged expert finishes its route in time where :func:`held_out_expert`
    says so (:func:`~ctt_rl.envs.scenarios.sample_start`'s ``expert_finishes``): a
    held-out episode is one that can be won. Drawn starts are kept on disk
    (:func:`~ctt_rl.envs.held_out.held_out_start`), so each is simulated once per machine.

    ``ego_plan(core)``, called after ``policy`` at every decision, gives the plan the
    ego executes instead of its action's lane path (:meth:`DrivingCore.step`'s
    ``ego_plan``; ``None`` keeps the lane path), for diagnostics. ``progress``: a
    progress bar of the finished episodes on stderr (a string: its label).
    ``episode_values``: also return the per-episode values behind the intervals (for
    pooling the episodes of several evaluations, as the benchmark does over seeds).
    ``held_out``: keeps the starts for the next evaluation with the same seed and start
    settings, and replays those it kept (:class:`HeldOutStarts`; the same results).
    ``watch(core, episode, done, info)``, called after every step (for diagnostics:
    ``experiments/traffic_r11/replay_episodes.py``), sees the core, each scene's episode
    ``(B,)`` int (-1: none left), the scenes whose episode ended in the step and the
    step's ``info``; it must not change the core.

    Returns:
        :data:`EVAL_KEYS` plus ``episodes`` and ``eval_decisions``: rates in ``[0, 1]``
        (``at_fault_collision_rate``: :mod:`ctt_rl.envs.fault`; ``hit_rate``: collisions
        the ego was not at fault in, it was hit),
        ``progress_m`` [m], ``mean_speed`` progress / episode time [m/s], ``jerk`` mean
        ``|jerk|`` [m/s³], ``mode_consistency`` (NaN for other action types),
        ``traffic_collision_rate`` the episodes in which traffic crashed into traffic,
        ``traffic_collisions_per_1000_vs`` such crashes per 1 000 traffic vehicle-seconds,
        ``guard_rate`` the follow guard's interventions per traffic car-step,
        ``restarts_per_1000_vs`` stalled and wrong-way traffic plans restarted
        (:func:`~ctt_rl.envs.restart.restart_plans`) per 1 000 traffic vehicle-seconds,
        ``removed_per_1000_vs`` gridlocked traffic cars taken off the road
        (:func:`~ctt_rl.envs.inflow.remove_gridlocked`) per 1 000 traffic vehicle-seconds;
        ``progress_ratio``, ``driving_direction_compliance``, ``ttc_compliance`` and
        ``cls``: means over the episodes (:func:`closed_loop_score`).
        For each key of :data:`CI_MEANS`, ``KEY_ci95``: ``[low, high]`` (a list of two
        floats, the key's unit), its 95 % bootstrap interval over the episodes
        (:func:`bootstrap_interval`, defaults; ``[nan, nan]`` where the key has no
        finite value, e.g. ``mode_consistency`` of other action types). With
        ``episode_values``, also ``"episode_values"``: ``{key: [value of episode 0, 1,
        ...]}`` for the keys of :data:`CI_MEANS` (length ``episodes``; empty where the
        metric does not exist).
    """
    if cfg.num_controlled != 1:
        raise ValueError("evaluate() scores single-ego environments")
    # held out: fresh starts, never a bank's
    cfg = dataclasses.replace(cfg, start_bank=0, expert_starts=held_out_expert(cfg))
    b = min(num_envs, episodes)
    core = DrivingCore(cfg, b, model=model)  # default: envs.models.shared_model
    rng = np.random.default_rng(seed)
    held = HeldOutStarts() if held_out is None else held_out

    def start(eps: Sequence[int], indices: list[int] | None = None) -> None:
        """Reset ``indices`` (default all) to the starts of episodes ``eps``."""
        drawn = [held.draw(cfg, seed, i) for i in eps]
        core.reset([g for _, g in drawn], indices, starts=[s for s, _ in drawn])

    start(range(b))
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
        if watch is not None:
            watch(core, episode.copy(), done, info)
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
            start([int(episode[i]) for i in reset], reset)
            next_ep += len(reset)
    bar.close()
    assert sorted(rows) == list(range(episodes))
    rows = [rows[i] for i in range(episodes)]

    def mean(key: str) -> float:
        vals = [r[key] for r in rows if key in r]
        return float(np.mean(vals)) if vals else float("nan")

    # the per-episode values behind each mean of CI_MEANS (its row key is its metric's)
    values = {key: [r[key] for r in rows if key in r] for key in CI_MEANS}
    res: dict[str, Any] = {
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
        "restarts_per_1000_vs": 1000.0
        * sum(r["restarts"] for r in rows)
        / max(sum(r["traffic_vehicle_s"] for r in rows), 1e-9),
        "removed_per_1000_vs": 1000.0
        * sum(r["removed"] for r in rows)
        / max(sum(r["traffic_vehicle_s"] for r in rows), 1e-9),
        "progress_ratio": mean("progress_ratio"),
        "driving_direction_compliance": mean("driving_direction_compliance"),
        "ttc_compliance": mean("ttc_compliance"),
        "cls": mean("cls"),
        "episodes": float(len(rows)),
        "eval_decisions": float(decisions),
    }
    for key, vals in values.items():
        res[f"{key}_ci95"] = list(bootstrap_interval(vals))
    if episode_values:
        res["episode_values"] = values
    return res

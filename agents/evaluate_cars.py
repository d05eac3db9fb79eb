"""Held-out evaluation of ``k`` controlled cars per scene (multi-agent planning).

``evaluate_cars(policy, cfg, episodes)`` plays ``episodes`` scenes of ``cfg``
(``num_controlled = k``) with ``policy(core, rng) -> (B, k)`` actions for all ``k`` cars
and scores every car: success, collision and at-fault collision rates over the
``episodes * k`` cars, and the throughput, cars that reached the end of their route per
minute of simulated time. Episode ``i`` starts from ``SeedSequence([seed, i])`` (drawn
with :func:`~ctt_rl.envs.episode.draw_starts`, no start bank, no expert filter), so every
planner evaluated with the same ``seed`` meets the same starts.

:func:`shared_policy` turns an SB3 model trained on
:class:`~ctt_rl.envs.sb3_shared.SharedPolicyVecEnv` into such a policy: every car acts on
its own observation with the same network.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
from tqdm import tqdm

from ctt_rl.agents.evaluate import wilson_interval
from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.episode import draw_starts

__all__ = ["evaluate_cars", "shared_policy"]


def shared_policy(model: Any, deterministic: bool = True) -> Callable:
    """A ``policy(core, rng) -> (B, k)`` of one SB3 model acting for every controlled car."""
    maskable = type(model).__name__ == "MaskablePPO"

    def act(core: DrivingCore, rng: np.random.Generator) -> np.ndarray:
        b, k = core.num_envs, core.k
        obs = {n: v.reshape(b * k, *v.shape[2:]) for n, v in core.observe().items()}
        kw = {"action_masks": core.action_masks().reshape(b * k, -1)} if maskable else {}
        a, _ = model.predict(obs, deterministic=deterministic, **kw)
        a = np.asarray(a)
        return a.reshape(b, k, *a.shape[1:])

    return act


def evaluate_cars(
    policy: Callable,
    cfg: EnvConfig,
    episodes: int = 100,
    num_envs: int = 16,
    seed: int = 10_000,
    progress: bool | str = False,
) -> dict[str, Any]:
    """Per-car rates and throughput of ``policy`` over ``episodes`` scenes (module doc).

    Returns:
        ``{"cars", "episodes", "success_rate", "collision_rate",
        "at_fault_collision_rate"}`` with ``KEY_ci95`` Wilson intervals over the cars,
        ``"throughput_per_min"`` (cars that reached their route's end per simulated
        minute, all scenes pooled) and ``"sim_minutes"``.

    Raises:
        ValueError: ``episodes`` or ``num_envs`` below 1.
    """
    if episodes < 1 or num_envs < 1:
        raise ValueError(f"episodes and num_envs must be >= 1, got {episodes}, {num_envs}")
    cfg = dataclasses.replace(cfg, start_bank=0, expert_starts="off")
    b, k = min(num_envs, episodes), cfg.num_controlled
    core = DrivingCore(cfg, b)
    rng = np.random.default_rng(seed)

    def start(eps: list[int], indices: list[int] | None = None) -> None:
        gens = [np.random.default_rng(np.random.SeedSequence([seed, i])) for i in eps]
        core.reset(gens, indices, starts=draw_starts(cfg, gens))

    start(list(range(b)))
    episode, next_ep = np.arange(b), b
    cars: list[dict[str, float]] = []
    seconds = 0.0
    bar = tqdm(total=episodes, desc=str(progress or "evaluate"), disable=not progress, leave=False)
    while (episode >= 0).any():
        active = episode >= 0
        _, _, _, _, info = core.step(policy(core, rng))
        done = np.flatnonzero(core.scene_done.numpy() & active)
        for i in done:
            for j in range(k):
                cars.append({n: float(v[i, j]) for n, v in info["metrics"].items()})
            seconds += float(core.ep_t[i]) * cfg.dt
        bar.update(len(done))
        reset = [int(i) for i in done[: max(0, episodes - next_ep)]]
        episode[done] = -1
        if reset:
            episode[reset] = np.arange(next_ep, next_ep + len(reset))
            start([int(episode[i]) for i in reset], reset)
            next_ep += len(reset)
    bar.close()
    n = len(cars)
    res: dict[str, Any] = {"cars": n, "episodes": episodes}
    for key, metric in (
        ("success_rate", "success"),
        ("collision_rate", "collision"),
        ("at_fault_collision_rate", "at_fault_collision"),
    ):
        rate = float(np.mean([c[metric] for c in cars]))
        res[key], res[f"{key}_ci95"] = rate, list(wilson_interval(rate, n))
    res["sim_minutes"] = seconds / 60.0
    res["throughput_per_min"] = sum(c["success"] for c in cars) / max(seconds / 60.0, 1e-9)
    return res

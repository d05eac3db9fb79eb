"""How often a chosen, unmasked ``mode`` action is carried out (``ctt-rl bench --consistency``).

Plays ``episodes`` held-out episodes per scenario (seeds from
:data:`HELD_OUT_SEED`, which neither ``ctt-rl fit-mask`` nor training draws) with
``mode`` actions and CTT traffic under one ``mode_mask``. The ego picks uniformly among
the actions the mask leaves (``policy="random"``) or the one of the highest prior
(``"prior"``). Each decision counts as carried out when the executed plan ends on the
chosen lane and passes the relevant agent on the chosen side
(``DrivingCore.last_consistency``'s ``lane`` and ``homotopy``); ``tracked`` adds that
the car stayed within ``consistency_tol`` of that plan.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ctt_rl.agents.baselines import ctt_greedy, random_mode
from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.models import shared_model

__all__ = ["HELD_OUT_SEED", "mode_consistency"]

HELD_OUT_SEED = 20_000
"""First seed of the held-out episodes (scene ``i`` of batch ``j``: ``[HELD_OUT_SEED, j, i]``)."""


def mode_consistency(
    scenario: str,
    episodes: int = 100,
    mode_mask: str | None = None,
    scenes: int = 8,
    policy: str = "random",
    progress: bool = True,
    **overrides: Any,
) -> dict[str, float]:
    """Carried-out rates of ``episodes`` held-out ``mode`` episodes of ``scenario``.

    Args:
        scenario: the scenario.
        episodes: episodes played (in batches of ``scenes``; finished scenes are not
            restarted once ``episodes`` have started).
        mode_mask: ``EnvConfig.mode_mask`` (``None``: its default).
        scenes: scenes per batch.
        policy: ``"random"`` (uniform among the unmasked actions) or ``"prior"``.
        progress: show a progress bar.
        **overrides: further :class:`~ctt_rl.envs.config.EnvConfig` fields.

    Returns:
        ``{"decisions", "carried_out", "lane", "homotopy", "tracked", "episodes",
        "decisions_per_s", "mode_mask"}``: rates over the decisions of the episodes.

    Raises:
        ValueError: an unknown ``policy``.
    """
    if policy not in ("random", "prior"):
        raise ValueError(f"policy {policy!r}: choose 'random' or 'prior'")
    fields = dict(overrides)
    if mode_mask is not None:
        fields["mode_mask"] = mode_mask
    cfg = EnvConfig(scenario=scenario, action_type="mode", traffic="ctt", **fields)
    b = min(scenes, episodes)
    core = DrivingCore(cfg, b, model=shared_model(cfg.checkpoint))
    rng = np.random.default_rng([HELD_OUT_SEED, 1])
    started = b
    core.reset([np.random.default_rng([HELD_OUT_SEED, 0, i]) for i in range(b)])
    active = np.ones(b, dtype=bool)
    counts = dict.fromkeys(("decisions", "lane", "homotopy", "carried_out", "tracked"), 0)
    finished = 0
    wall = 0.0
    bar = tqdm(total=episodes, desc=f"consistency {scenario}", disable=not progress, leave=False)
    while finished < episodes:
        a = (random_mode if policy == "random" else ctt_greedy)(core, rng)[:, 0]
        stepped = (~core.scene_done.numpy()) & active & ~core.episode.done[:, 0].numpy()
        t = time.perf_counter()
        core.step(a[:, None])
        wall += time.perf_counter() - t
        c = core.last_consistency
        assert c is not None
        lane, hom, trk = (c[k][:, 0].numpy() & stepped for k in ("lane", "homotopy", "tracking"))
        counts["decisions"] += int(stepped.sum())
        counts["lane"] += int(lane.sum())
        counts["homotopy"] += int(hom.sum())
        counts["carried_out"] += int((lane & hom).sum())
        counts["tracked"] += int((lane & hom & trk).sum())
        done = np.flatnonzero(core.scene_done.numpy() & active)
        if done.size:
            finished += done.size
            bar.update(done.size)
            restart = [int(i) for i in done[: max(0, episodes - started)]]
            active[[i for i in done if i not in restart]] = False
            if restart:
                rngs = [
                    np.random.default_rng([HELD_OUT_SEED, started + j]) for j in range(len(restart))
                ]
                core.reset(rngs, restart)
                started += len(restart)
            if not active.any():
                break
    bar.close()
    n = max(counts["decisions"], 1)
    out: dict[str, Any] = {k: counts[k] / n for k in ("lane", "homotopy", "carried_out", "tracked")}
    out.update(
        decisions=counts["decisions"],
        episodes=finished,
        decisions_per_s=counts["decisions"] / max(wall, 1e-9),
        mode_mask=cfg.mode_mask,
    )
    return out

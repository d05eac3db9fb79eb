"""Gymnasium ids of the driving environments (light: imports only gymnasium)."""

from __future__ import annotations

import gymnasium as gym

__all__ = ["ENV_IDS", "register_envs"]

ENV_IDS: dict[str, str] = {
    "ctt_rl/Highway-v0": "highway",
    "ctt_rl/Merge-v0": "merge",
    "ctt_rl/Roundabout-v0": "roundabout",
    "ctt_rl/Intersection-v0": "intersection",
    "ctt_rl/NGSIM-v0": "ngsim",
}
"""Environment id -> scenario."""


def register_envs() -> None:
    """Register :data:`ENV_IDS` (idempotent); ``scenario`` is fixed by the id.

    Every id passes its own ``env_id`` to the entry points, which reject a ``scenario``
    keyword contradicting it (``gym.make`` would otherwise let it override the id's).
    """
    for env_id, scenario in ENV_IDS.items():
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point="ctt_rl.envs.gym_env:DrivingEnv",
            vector_entry_point="ctt_rl.envs.gym_env:DrivingVectorEnv",
            kwargs={"scenario": scenario, "env_id": env_id},
        )

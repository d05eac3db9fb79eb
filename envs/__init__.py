"""Environments: batched simulator, traffic policies, Gymnasium/PettingZoo adapters.

Importing this package registers the Gymnasium ids ``ctt_rl/Highway-v0``,
``ctt_rl/Merge-v0``, ``ctt_rl/Roundabout-v0``, ``ctt_rl/Intersection-v0`` and
``ctt_rl/NGSIM-v0`` (``import ctt_rl`` does too); the simulator loads on first use.
"""

from typing import Any

from ctt_rl.envs.registration import ENV_IDS, register_envs

register_envs()


def parallel_env(**kwargs: Any) -> Any:
    """PettingZoo ``ParallelEnv``: :class:`ctt_rl.envs.pz.DrivingParallelEnv` (its args)."""
    from ctt_rl.envs.pz import DrivingParallelEnv

    return DrivingParallelEnv(**kwargs)


__all__ = ["ENV_IDS", "parallel_env", "register_envs"]

"""ctt-rl: driving RL environments and a planner benchmark around CTT.

``import ctt_rl`` registers the Gymnasium environment ids (``ctt_rl/Highway-v0`` ...);
the heavy modules (torch, highway-env) load when an environment is made.
``ctt_rl.load_pretrained()`` loads the shipped CTT, ``ctt_rl.load_policy(scenario,
planner)`` a shipped RL policy (both lazily, from :mod:`ctt_rl.pretrained` and
:mod:`ctt_rl.agents.shipped`).
"""

from typing import Any

__version__ = "0.1.0"
__all__ = ["load_policy", "load_pretrained", "shipped_policies"]


def __getattr__(name: str) -> Any:
    if name == "load_pretrained":
        from ctt_rl.pretrained import load_pretrained

        return load_pretrained
    if name in __all__:
        from ctt_rl.agents import shipped

        return getattr(shipped, name)
    raise AttributeError(f"module 'ctt_rl' has no attribute {name!r}")


def _register() -> None:
    try:
        import gymnasium  # noqa: F401
    except ImportError:  # pragma: no cover - gymnasium is a dependency
        return
    from ctt_rl.envs.registration import register_envs

    register_envs()


_register()

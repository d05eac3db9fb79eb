"""ctt-rl: driving RL environments and a planner benchmark around CTT.

``import ctt_rl`` registers the Gymnasium environment ids (``ctt_rl/Highway-v0`` ...);
the heavy modules (torch, highway-env) load when an environment is made.
"""

__version__ = "0.1.0"


def _register() -> None:
    try:
        import gymnasium  # noqa: F401
    except ImportError:  # pragma: no cover - gymnasium is a dependency
        return
    from ctt_rl.envs.registration import register_envs

    register_envs()


_register()

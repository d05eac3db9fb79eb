"""SB3 algorithms set up for the driving environments (one place for their settings).

``make_model(algo, env)`` builds ``PPO`` / ``MaskablePPO`` (``mode``), ``PPO`` / ``SAC``
(``trajectory``, ``control``) or ``DQN`` (``meta``) with the
:class:`~ctt_rl.agents.extractor.SceneEncoder` features extractor; ``prior_logits=True``
anchors a ``mode`` policy's logits on the CTT's prior, or a ``trajectory`` PPO policy's
mean on the CTT's plan (:mod:`ctt_rl.agents.prior`).
"""

from __future__ import annotations

from typing import Any

from ctt_rl.agents.extractor import SceneEncoder
from ctt_rl.agents.prior import MaskablePriorPolicy, PlanPriorPolicy, PriorPolicy

__all__ = ["ALGOS", "algo_class", "make_model"]

ALGOS: dict[str, tuple[str, ...]] = {
    "PPO": ("mode", "trajectory", "control", "meta"),
    "MaskablePPO": ("mode",),
    "SAC": ("trajectory", "control"),
    "DQN": ("meta", "mode"),
}
"""algorithm -> action types it supports."""


def algo_class(algo: str) -> type:
    """The SB3 (or sb3-contrib) class of ``algo``.

    Raises:
        ValueError: naming the valid algorithms.
    """
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; valid: {', '.join(ALGOS)}")
    if algo == "MaskablePPO":
        from sb3_contrib import MaskablePPO

        return MaskablePPO
    import stable_baselines3 as sb3

    return getattr(sb3, algo)


def make_model(
    algo: str,
    env: Any,
    action_type: str,
    *,
    seed: int = 0,
    d_model: int = 64,
    tensorboard_log: str | None = None,
    prior_logits: bool = False,
    **kwargs: Any,
) -> Any:
    """A fresh model for ``env`` (a Gymnasium env or SB3 VecEnv of our driving envs).

    Args:
        algo: a key of :data:`ALGOS`.
        env: the environment.
        action_type: its action type (checked against the algorithm).
        seed: model seed.
        d_model: width of the features extractor.
        tensorboard_log: TensorBoard directory.
        prior_logits: start from the CTT's prior (:mod:`ctt_rl.agents.prior`): logits
            ``log prior + f(s)`` (``mode`` actions, PPO / MaskablePPO) or the Gaussian's
            mean ``plan_prior + g(s)`` (``trajectory`` actions, PPO; the env must be
            made with ``plan_prior=True``).
        **kwargs: passed to the algorithm (override the defaults below).

    Raises:
        ValueError: for an algorithm that cannot act in ``action_type``, or
            ``prior_logits`` outside PPO / MaskablePPO on ``mode`` and PPO on
            ``trajectory``.
    """
    if action_type not in ALGOS.get(algo, ()):
        raise ValueError(
            f"{algo} cannot act in action_type={action_type!r}; it supports "
            f"{', '.join(ALGOS.get(algo, ())) or 'nothing here'}"
        )
    policy: Any = "MultiInputPolicy"
    if prior_logits:
        ok = (action_type == "mode" and algo in ("PPO", "MaskablePPO")) or (
            action_type == "trajectory" and algo == "PPO"
        )
        if not ok:
            raise ValueError(
                "prior_logits needs mode actions with PPO or MaskablePPO, or trajectory "
                f"actions with PPO; got {algo} on action_type={action_type!r}"
            )
        if action_type == "trajectory":
            policy = PlanPriorPolicy
        else:
            policy = MaskablePriorPolicy if algo == "MaskablePPO" else PriorPolicy
    policy_kwargs = {
        "features_extractor_class": SceneEncoder,
        "features_extractor_kwargs": {"d_model": d_model},
        "net_arch": [64, 64],
    }
    defaults: dict[str, Any] = {}
    # off-policy updates per collected transition stay those of one scene whatever the
    # number of scenes: SB3 counts gradient steps per vector step (of num_envs
    # transitions), so without this 64 scenes would train 64x less per decision
    num_envs = max(1, int(getattr(env, "num_envs", 1)))
    if algo in ("PPO", "MaskablePPO"):
        defaults = {"n_steps": 128, "batch_size": 64, "n_epochs": 4, "learning_rate": 3e-4}
    elif algo == "SAC":  # one gradient step per transition (SB3's default for one env)
        defaults = {
            "learning_starts": 200,
            "batch_size": 64,
            "buffer_size": 50_000,
            "train_freq": 1,
            "gradient_steps": num_envs,
        }
    elif algo == "DQN":  # one gradient step per 4 transitions (SB3's default for one env)
        defaults = {
            "learning_starts": 200,
            "batch_size": 32,
            "buffer_size": 20_000,
            "target_update_interval": 50,
            "exploration_fraction": 0.3,
            "train_freq": 4,
            "gradient_steps": num_envs,
        }
    cls = algo_class(algo)
    return cls(
        policy,
        env,
        seed=seed,
        policy_kwargs=policy_kwargs,
        tensorboard_log=tensorboard_log,
        device="cpu",
        verbose=0,
        **{**defaults, **kwargs},
    )

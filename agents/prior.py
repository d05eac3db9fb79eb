"""Policies that learn on top of the CTT's prior (residual logits, residual mean).

A plain policy over the ``mode`` actions starts uniform: for its first thousands of
decisions it plays random scene modes, although every observation carries the CTT's
probability of each mode (``obs["mode_prior"]``). The policies here start from that
prior instead. Their action logits are

    ``logits(a | s) = log max(prior(a | s), PRIOR_FLOOR) + f_theta(s)[a]``,

with ``f_theta`` the usual SB3 action head (orthogonal init with gain 0.01, so
``f_theta ≈ 0`` at the start). A fresh policy therefore samples modes from the CTT's
prior, and its deterministic action is the prior's most likely feasible mode, which is
what :func:`ctt_rl.agents.baselines.baseline` ``("ctt_greedy")`` plays; training learns
the correction ``f_theta``. It is the residual / prior-anchored form of policies learned
on top of a behaviour model. The value head is the usual one.

The prior enters through the features: :class:`~ctt_rl.agents.extractor.SceneEncoder`
puts ``mode_prior`` in its last ``n`` feature columns, and the actor's latent carries
their log next to its hidden units to the action head.

The trajectory-level counterpart is :class:`PlanPriorPolicy` (PPO on ``trajectory``
actions of an env made with ``plan_prior=True``): its Gaussian's mean is

    ``mean(s) = plan_prior(s) + g_theta(s)``,

``plan_prior`` being the CTT's most likely plan for the ego as a trajectory action, with
``g_theta ≈ 0`` at the start (same init); its deterministic action is then what
:func:`ctt_rl.agents.baselines.baseline` ``("ctt_plan")`` plays. Its exploration noise
starts at ``PLAN_PRIOR_STD`` instead of SB3's 1: a standard deviation of 1 on
``[-1, 1]`` actions would drown the prior the way a uniform categorical drowns the mode
prior.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from sb3_contrib.common.maskable.policies import MaskableMultiInputActorCriticPolicy
from stable_baselines3.common.distributions import DiagGaussianDistribution
from stable_baselines3.common.policies import MultiInputActorCriticPolicy
from torch import nn

__all__ = [
    "PLAN_PRIOR_STD",
    "PRIOR_ENV",
    "PRIOR_FLOOR",
    "MaskablePriorPolicy",
    "PlanPriorPolicy",
    "PriorPolicy",
    "is_prior_policy",
]

PRIOR_FLOOR = 1e-3
"""Smallest prior probability a feasible mode keeps (its log is -6.9): the correction
can still raise a mode the CTT finds unlikely."""

PRIOR_ENV: dict[str, dict[str, Any]] = {"trajectory": {"plan_prior": True}}
"""action type -> :class:`~ctt_rl.envs.config.EnvConfig` fields its prior policy needs."""

PLAN_PRIOR_STD = 0.3
"""Initial standard deviation of :class:`PlanPriorPolicy`'s actions (action units: 0.3
lane widths laterally, 18 % of the target-speed range)."""


class _PriorLatent(nn.Module):
    """Wraps an SB3 ``MlpExtractor``: the actor's latent gets the prior appended.

    ``latent_dim_pi`` stays the wrapped extractor's, which is what the action head is
    built for; the policy splits the appended columns off again.

    Args:
        inner: the wrapped extractor.
        n_prior: prior columns at the end of the features.
        log: append ``log max(prior, PRIOR_FLOOR)`` (probabilities) instead of the prior.
    """

    def __init__(self, inner: nn.Module, n_prior: int, log: bool = True) -> None:
        super().__init__()
        self.inner = inner
        self.n_prior = n_prior
        self.log = log
        self.latent_dim_pi = inner.latent_dim_pi
        self.latent_dim_vf = inner.latent_dim_vf

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(latent_pi (B, latent_dim_pi + n), latent_vf (B, latent_dim_vf))``."""
        return self.forward_actor(features), self.forward_critic(features)

    def forward_actor(self, features: torch.Tensor) -> torch.Tensor:
        """The actor's hidden units, then the (log) prior (``n`` columns)."""
        prior = features[..., -self.n_prior :]
        if self.log:
            prior = prior.clamp_min(PRIOR_FLOOR).log()
        return torch.cat([self.inner.forward_actor(features), prior], -1)

    def forward_critic(self, features: torch.Tensor) -> torch.Tensor:
        """The critic's latent, unchanged."""
        return self.inner.forward_critic(features)


class _PriorLogits:
    """Mixin for an SB3 actor-critic policy over ``Discrete(n)`` mode actions."""

    def _build_mlp_extractor(self) -> None:
        super()._build_mlp_extractor()  # type: ignore[misc]
        n_actions = int(self.action_space.n)  # type: ignore[attr-defined]
        n_prior = getattr(self.features_extractor, "n_prior", 0)  # type: ignore[attr-defined]
        if n_prior != n_actions:
            raise ValueError(
                "a prior policy needs features ending in the mode prior, one column per "
                f"action (SceneEncoder on a 'mode' env): got {n_prior} prior columns for "
                f"{n_actions} actions"
            )
        if not self.share_features_extractor:  # type: ignore[attr-defined]
            raise ValueError("a prior policy needs share_features_extractor=True")
        self.mlp_extractor = _PriorLatent(self.mlp_extractor, n_actions)

    def _get_action_dist_from_latent(self, latent_pi: torch.Tensor) -> Any:
        n = self.mlp_extractor.n_prior
        hidden, log_prior = latent_pi[..., :-n], latent_pi[..., -n:]
        logits = self.action_net(hidden) + log_prior  # type: ignore[attr-defined]
        return self.action_dist.proba_distribution(action_logits=logits)  # type: ignore[attr-defined]


class MaskablePriorPolicy(_PriorLogits, MaskableMultiInputActorCriticPolicy):
    """MaskablePPO's Dict-observation policy with prior-anchored logits (module doc)."""


class PriorPolicy(_PriorLogits, MultiInputActorCriticPolicy):
    """PPO's Dict-observation policy with prior-anchored logits (module doc)."""


class PlanPriorPolicy(MultiInputActorCriticPolicy):
    """PPO's ``trajectory`` policy with its mean anchored on ``plan_prior`` (module doc).

    Args:
        *args: as :class:`MultiInputActorCriticPolicy`.
        log_std_init: initial log standard deviation (default ``log PLAN_PRIOR_STD``).
        **kwargs: as :class:`MultiInputActorCriticPolicy`.
    """

    def __init__(self, *args: Any, log_std_init: float | None = None, **kwargs: Any) -> None:
        if log_std_init is None:
            log_std_init = math.log(PLAN_PRIOR_STD)
        super().__init__(*args, log_std_init=log_std_init, **kwargs)

    def _build_mlp_extractor(self) -> None:
        super()._build_mlp_extractor()
        if not isinstance(self.action_dist, DiagGaussianDistribution):
            raise ValueError("a plan prior policy needs a Box action space (trajectory actions)")
        n_actions = int(np.prod(self.action_space.shape))
        extractor = self.features_extractor
        n_prior = getattr(extractor, "n_prior", 0)
        if getattr(extractor, "prior_key", None) != "plan_prior" or n_prior != n_actions:
            raise ValueError(
                "a plan prior policy needs features ending in the CTT's plan as an action "
                "(SceneEncoder on a trajectory env made with plan_prior=True); got the "
                f"prior {getattr(extractor, 'prior_key', None)!r} with {n_prior} columns "
                f"for {n_actions} actions"
            )
        if not self.share_features_extractor:
            raise ValueError("a prior policy needs share_features_extractor=True")
        self.mlp_extractor = _PriorLatent(self.mlp_extractor, n_actions, log=False)

    def _get_action_dist_from_latent(self, latent_pi: torch.Tensor) -> Any:
        n = self.mlp_extractor.n_prior
        hidden, prior = latent_pi[..., :-n], latent_pi[..., -n:]
        mean = self.action_net(hidden) + prior
        return self.action_dist.proba_distribution(mean, self.log_std)


def is_prior_policy(policy: object) -> bool:
    """Whether ``policy`` (an SB3 policy) is anchored on the CTT's prior."""
    return isinstance(policy, (_PriorLogits, PlanPriorPolicy))

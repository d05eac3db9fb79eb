"""Mode policies that learn on top of the CTT's prior (residual logits).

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
"""

from __future__ import annotations

from typing import Any

import torch
from sb3_contrib.common.maskable.policies import MaskableMultiInputActorCriticPolicy
from stable_baselines3.common.policies import MultiInputActorCriticPolicy
from torch import nn

__all__ = ["PRIOR_FLOOR", "MaskablePriorPolicy", "PriorPolicy", "is_prior_policy"]

PRIOR_FLOOR = 1e-3
"""Smallest prior probability a feasible mode keeps (its log is -6.9): the correction
can still raise a mode the CTT finds unlikely."""


class _PriorLatent(nn.Module):
    """Wraps an SB3 ``MlpExtractor``: the actor's latent gets ``log prior`` appended.

    ``latent_dim_pi`` stays the wrapped extractor's, which is what the action head is
    built for; the policy splits the appended columns off again.
    """

    def __init__(self, inner: nn.Module, n_prior: int) -> None:
        super().__init__()
        self.inner = inner
        self.n_prior = n_prior
        self.latent_dim_pi = inner.latent_dim_pi
        self.latent_dim_vf = inner.latent_dim_vf

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(latent_pi (B, latent_dim_pi + n), latent_vf (B, latent_dim_vf))``."""
        return self.forward_actor(features), self.forward_critic(features)

    def forward_actor(self, features: torch.Tensor) -> torch.Tensor:
        """The actor's hidden units, then ``log max(prior, PRIOR_FLOOR)`` (``n`` columns)."""
        prior = features[..., -self.n_prior :]
        return torch.cat(
            [self.inner.forward_actor(features), prior.clamp_min(PRIOR_FLOOR).log()], -1
        )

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


def is_prior_policy(policy: object) -> bool:
    """Whether ``policy`` (an SB3 policy) has prior-anchored logits."""
    return isinstance(policy, _PriorLogits)

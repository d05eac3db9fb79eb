"""A permutation-invariant SB3 features extractor for the driving Dict observation.

The observation is :meth:`ctt_rl.envs.core.DrivingCore.observe`'s.

The ego features are embedded by an MLP; every observed agent (``agents``, ``(A, 7)``)
and every observed lane (``lanes``, ``(L, P, 5)`` flattened per lane) is embedded by a
shared MLP, and the ego embedding queries each set with multi-head attention (absent
rows, whose ``present`` channel is 0, are masked out). The output concatenates the ego
embedding, the two pooled set embeddings and the CTT prior the observation carries:
``mode_prior`` (``mode`` actions: the probability of each mode) or ``plan_prior``
(``trajectory`` with ``plan_prior=True``: the CTT's plan as an action), in the last
columns. Reordering agents or lanes does not change the features.
"""

from __future__ import annotations

import gymnasium as gym
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

__all__ = ["PRIOR_KEYS", "SceneEncoder"]

PRIOR_KEYS = ("mode_prior", "plan_prior")
"""Observation keys of the CTT's prior, appended to the features as they are."""


def _mlp(d_in: int, d: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d), nn.ReLU(), nn.Linear(d, d), nn.ReLU())


class _Pool(nn.Module):
    """Attention pooling of a set with a query (masked rows ignored; empty set: zeros)."""

    def __init__(self, d: int, heads: int) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)

    def forward(self, q: torch.Tensor, x: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        empty = ~present.any(-1)  # (B,)
        pad = ~present
        pad = torch.where(empty[:, None], torch.zeros_like(pad), pad)  # avoid all-masked NaN
        out, _ = self.attn(q[:, None], x, x, key_padding_mask=pad, need_weights=False)
        return torch.where(empty[:, None], 0.0, out[:, 0])


class SceneEncoder(BaseFeaturesExtractor):
    """Ego MLP + attention-pooled agents and lanes (module doc).

    Args:
        observation_space: the env's Dict space (keys ``ego``, ``agents``, ``lanes``
            and optionally one of :data:`PRIOR_KEYS`).
        d_model: embedding width.
        heads: attention heads.
    """

    def __init__(self, observation_space: gym.spaces.Dict, d_model: int = 64, heads: int = 4):
        spaces = observation_space.spaces
        for key in ("ego", "agents", "lanes"):
            if key not in spaces:
                raise ValueError(f"SceneEncoder needs the {key!r} observation (got {list(spaces)})")
        priors = [k for k in PRIOR_KEYS if k in spaces]
        if len(priors) > 1:
            raise ValueError(f"SceneEncoder takes one prior observation, got {priors}")
        prior_key = priors[0] if priors else None
        n_prior = spaces[prior_key].shape[0] if prior_key else 0
        super().__init__(observation_space, features_dim=3 * d_model + n_prior)
        self.prior_key = prior_key
        self.ego = _mlp(spaces["ego"].shape[0], d_model)
        self.agent = _mlp(spaces["agents"].shape[-1], d_model)
        lp, lf = spaces["lanes"].shape[-2:]
        self.lane = _mlp(lp * lf, d_model)
        self.agent_pool = _Pool(d_model, heads)
        self.lane_pool = _Pool(d_model, heads)
        self.n_prior = n_prior

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """``(B, features_dim)`` features of a batch of observations."""
        e = self.ego(obs["ego"])
        agents = obs["agents"]
        a = self.agent_pool(e, self.agent(agents), agents[..., 0] > 0.5)
        lanes = obs["lanes"]
        lane_tok = self.lane(lanes.flatten(-2))
        l_ = self.lane_pool(e, lane_tok, lanes[..., 0].amax(-1) > 0.5)
        parts = [e, a, l_]
        if self.prior_key:
            parts.append(obs[self.prior_key])
        return torch.cat(parts, -1)

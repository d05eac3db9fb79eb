"""The energy-based joint scene-mode scorer ``g(SM)`` of the CTT (DESIGN §3).

Each candidate's factors are embedded onto the encoder's pooled edges (an agent's chosen
lane through its agent-lane edge and lane token, the null lane through a learned
vector; a pair's homotopy one-hot onto its pooled a2a edge), a few GNN rounds (attention
pooling over the agents, an edge update between rounds) mix them, and the agents'
outputs are averaged to one unnormalised log-likelihood per candidate. The model classes
combine :class:`Scorer` by inheritance, so its layers (``g_al``, ``g_aa``, ``g_null``,
``g_pool_aa``, ``g_upd_aa``, ``g_out``) are the model's own attributes.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ctt_rl.model.config import CTTConfig
from ctt_rl.model.encoder import NEG, Encoded
from ctt_rl.model.layers import MLP, AttnPool, EdgeUpdate, masked_mean
from ctt_rl.model.sampler import Candidates
from ctt_rl.modes import Homotopy
from ctt_rl.scene import SceneBatch

__all__ = ["Scorer"]


class Scorer(nn.Module):
    """The joint scorer part of a CTT model; the model calls :meth:`_init_scorer`."""

    cfg: CTTConfig

    def _init_scorer(self) -> None:
        """Create the scorer's layers (``cfg.scorer_rounds`` pooling rounds)."""
        d, e, h = self.cfg.d_model, self.cfg.d_edge, self.cfg.heads
        # edge updates between rounds, so rounds - 1 of them
        rounds = self.cfg.scorer_rounds
        self.g_al = MLP(2 * e + d, d)
        self.g_aa = nn.Linear(2 * e + len(Homotopy), e)
        self.g_null = nn.Parameter(torch.zeros(d))
        self.g_pool_aa = nn.ModuleList([AttnPool(d, e, h) for _ in range(rounds)])
        self.g_upd_aa = nn.ModuleList([EdgeUpdate(d, e) for _ in range(rounds - 1)])
        self.g_out = MLP(d, 1)

    def score_modes(self, batch: SceneBatch, enc: Encoded, cand: Candidates) -> torch.Tensor:
        """Unnormalised joint log-likelihood ``g(SM)`` of each candidate.

        Args:
            batch: the scenes.
            enc: their encoding.
            cand: ``K`` candidates per scene.

        Returns:
            ``(B, K)``; ``-1e9`` for invalid candidates.
        """
        b, k, n = cand.final_lane.shape
        m = batch.num_lanes
        # a2l factors: each agent's chosen lane enters through its (pooled) agent-lane edge
        # and lane token; the null lane through a learned embedding. Only the chosen
        # lane's edge differs between candidates, so the other M - 1 are not rebuilt.
        null = (cand.final_lane == m)[..., None]
        if m > 0:
            li = cand.final_lane.clamp(max=m - 1)
            bi = torch.arange(b, device=li.device)[:, None, None]
            ni = torch.arange(n, device=li.device)[None, None, :]
            chosen = torch.cat([enc.pooled_al[bi, ni, li], enc.x_l[bi, li]], -1)
            lane_in = self.g_al(chosen).masked_fill(null, 0.0)
        else:
            lane_in = 0.0
        x = enc.x_a[:, None, :, -1].expand(-1, k, -1, -1) + lane_in + self.g_null * null
        e_aa = self.g_aa(
            torch.cat(
                [enc.pooled_aa[:, None].expand(-1, k, -1, -1, -1), F.one_hot(cand.a2a, 3).float()],
                -1,
            )
        )
        m_aa = (enc.valid_now[:, :, None] & enc.valid_now[:, None, :])[:, None]
        for r in range(self.cfg.scorer_rounds):
            x = self.g_pool_aa[r](x, e_aa, m_aa)
            if r < self.cfg.scorer_rounds - 1:
                e_aa = self.g_upd_aa[r](x, x, e_aa)
        g = masked_mean(self.g_out(x), enc.valid_now[:, None], 2)[..., 0]
        return g.masked_fill(~cand.valid, NEG)

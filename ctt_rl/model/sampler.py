"""Importance sampling of candidate scene modes from the factor marginals (DESIGN §3).

A scene mode has ``N`` agent factors (each agent's final lane, ``M + 1`` values with the
null lane last) and ``N (N - 1) / 2`` pair factors (each pair's homotopy, ``S``, ``CW``,
``CCW``). :func:`sample_modes` scores every factor by how undecided its marginal is and
how close it is to the ego (and to a lane / to the other agent), enumerates the
``cfg.free_factors`` best over their ``cfg.values_per_factor`` most likely values, fixes
every other factor to its argmax, and keeps the ``K`` combinations with the largest sum
of marginal log-probabilities. It is deterministic: it enumerates, it does not draw.

Only combinations that can be among the ``K`` best are enumerated (:func:`combinations`):
each factor's values are sorted by log-probability, so a combination using value index
``i_f`` of factor ``f`` is beaten by every combination with indices ``<= i_f`` in every
factor, ``prod(i_f + 1) - 1`` of them; those with ``prod(i_f + 1) > K`` cannot be among
the ``K`` best but by a tie. With 6 free factors of 5 values and ``K = 3`` that is 13
combinations instead of ``5^6 = 15 625``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from functools import lru_cache

import torch
import torch.nn.functional as F

from ctt_rl.geometry import project_to_polyline
from ctt_rl.model.config import CTTConfig
from ctt_rl.model.encoder import NEG
from ctt_rl.modes import Homotopy
from ctt_rl.scene import LaneRelation, SceneBatch

__all__ = ["Candidates", "combinations", "sample_modes", "pairs_to_matrix"]

EGO_SCALE = 30.0
"""Distance to the ego [m] over which a factor's score falls by ``e``."""
LANE_SCALE = 10.0
"""Agent-lane distance [m] over which an agent factor's score falls by ``e``."""
LANE_CAP = 50
"""Agent-lane distances are capped here [m] before scoring."""
PAIR_SCALE = 20.0
"""Agent-agent distance [m] over which a pair factor's score falls by ``e``."""
FAR = 1e6
"""Distance [m] standing for "no lane" (padded lanes, scenes without lanes)."""


@dataclass
class Candidates:
    """``K`` candidate scene modes per scene.

    Attributes:
        final_lane: ``(B, K, N)`` int64 (``M`` = null).
        a2a: ``(B, K, N, N)`` int64, symmetric, diagonal ``S``.
        valid: ``(B, K)`` bool.
        marginal_logp: ``(B, K)`` sum of marginal log-probabilities of the factors.
    """

    final_lane: torch.Tensor
    a2a: torch.Tensor
    valid: torch.Tensor
    marginal_logp: torch.Tensor


def pairs_to_matrix(
    pairs: torch.Tensor, n: int, iu: torch.Tensor, ju: torch.Tensor
) -> torch.Tensor:
    """``(..., P)`` values of the pairs ``(iu, ju)`` as a symmetric ``(..., N, N)`` matrix.

    Entries of no pair (the diagonal included) are 0.
    """
    out = pairs.new_zeros(*pairs.shape[:-1], n, n)
    out[..., iu, ju] = pairs
    out[..., ju, iu] = pairs
    return out


@lru_cache(maxsize=64)
def combinations(nf: int, w: int, k: int) -> torch.Tensor:
    """The value indices of the combinations that can be among the ``k`` best (module doc).

    Args:
        nf: free factors.
        w: values per factor, sorted by log-probability (index 0 the most likely).
        k: combinations kept.

    Returns:
        ``(C, nf)`` int64, every ``i`` in ``[0, w)^nf`` with ``prod(i + 1) <= k``, in
        ``torch.cartesian_prod``'s order (the last factor fastest); ``(1, 0)`` for
        ``nf = 0``. Shared: do not modify.
    """
    if nf < 0 or w < 1 or k < 1:
        raise ValueError(f"need nf >= 0, w >= 1, k >= 1; got {nf}, {w}, {k}")
    keep = [
        c
        for c in itertools.product(range(min(w, k)), repeat=nf)
        if math.prod(i + 1 for i in c) <= k
    ]
    return torch.tensor(keep, dtype=torch.int64).reshape(len(keep), nf)


@torch.no_grad()
def sample_modes(
    cfg: CTTConfig,
    batch: SceneBatch,
    a2l_logits: torch.Tensor,
    a2a_logits: torch.Tensor,
    valid_now: torch.Tensor,
    k: int,
    condition: tuple[torch.Tensor, torch.Tensor] | None = None,
    gt: tuple[torch.Tensor, torch.Tensor] | None = None,
    diverse_lanes: bool = False,
) -> Candidates:
    """Importance-sample ``k`` candidate scene modes per scene (see the module).

    Args:
        cfg: ``free_factors`` and ``values_per_factor`` are read.
        batch: the scenes (current positions, lanes and lane relations are read).
        a2l_logits: ``(B, N, M + 1)`` marginal final-lane logits (null last).
        a2a_logits: ``(B, N, N, 3)`` marginal homotopy logits (pairs ``i < j`` read).
        valid_now: ``(B, N)`` agents present at the current frame; the others get the
            null lane and ``S`` and add nothing to ``marginal_logp``.
        k: candidates per scene (always ``k``; invalid copies pad a scene with fewer
            combinations).
        condition: ``(final_lane (B, N), a2a (B, N, N))`` int64, ``-1`` = free; every
            candidate honours the fixed factors.
        gt: ground-truth factors, put at index 0 (training); samples equal to it are
            dropped.
        diverse_lanes: give the GT lane's left/right neighbours its probability.

    Returns:
        :class:`Candidates`, ordered by ``marginal_logp`` (after ``gt``, if given).
    """
    b, n = valid_now.shape
    m = a2l_logits.shape[-1] - 1
    dev = valid_now.device
    lp_l = a2l_logits.float().log_softmax(-1)  # (B, N, M+1)
    lp_h = a2a_logits.float().log_softmax(-1)  # (B, N, N, 3)
    if diverse_lanes and gt is not None and m > 0:
        gl = gt[0].clamp(max=m)
        rel = F.pad(batch.lane_relation, (0, 1, 0, 1))  # null row/col: NONE
        side = rel.gather(1, gl[..., None].expand(-1, -1, m + 1))  # (B, N, M+1)
        side = (side == LaneRelation.LEFT) | (side == LaneRelation.RIGHT)
        glp = lp_l.gather(-1, gl[..., None])
        lp_l = torch.where(side, torch.maximum(lp_l, glp), lp_l)
    # factor list: N agent factors then the N(N-1)/2 pairs i < j
    iu, ju = torch.triu_indices(n, n, 1, device=dev)
    v = cfg.values_per_factor
    va = min(v, m + 1)
    vh = min(v, len(Homotopy))
    top_l = lp_l.topk(va, -1)  # (B, N, va)
    pair_lp = lp_h[:, iu, ju]  # (B, P, 3)
    top_h = pair_lp.topk(vh, -1)
    w = max(va, vh)
    vals = torch.cat(
        [F.pad(top_l.indices, (0, w - va)), F.pad(top_h.indices, (0, w - vh))], 1
    )  # (B, F_all, w)
    lps = torch.cat(
        [
            F.pad(top_l.values, (0, w - va), value=NEG),
            F.pad(top_h.values, (0, w - vh), value=NEG),
        ],
        1,
    )
    score = _factor_scores(batch, lp_l, pair_lp, iu, ju)
    ok = torch.cat([valid_now, valid_now[:, iu] & valid_now[:, ju]], 1)
    if condition is not None:
        c_l, c_h = condition
        fixed = torch.cat([c_l >= 0, c_h[:, iu, ju] >= 0], 1)
        ok = ok & ~fixed
    score = score.masked_fill(~ok, -1.0)
    nf = min(cfg.free_factors, score.shape[1])
    free = score.topk(nf, -1).indices  # (B, nf)
    free_ok = score.gather(1, free) >= 0
    # base assignment: argmax, or the condition
    base_l = lp_l.argmax(-1)
    base_h = pair_lp.argmax(-1)
    if condition is not None:
        base_l = torch.where(c_l >= 0, c_l, base_l)
        cp = c_h[:, iu, ju]
        base_h = torch.where(cp >= 0, cp, base_h)
    base = torch.cat([base_l, base_h], 1)  # (B, F_all)
    # enumerate the free factors' values that can make the k best
    grid = combinations(nf, w, k).to(dev)  # (C, nf)
    fv = vals.gather(1, free[..., None].expand(-1, -1, w))  # (B, nf, w)
    fl = lps.gather(1, free[..., None].expand(-1, -1, w))
    fl = torch.where(
        free_ok[..., None], fl, torch.where(torch.arange(w, device=dev) == 0, 0.0, NEG)
    )
    combo_lp = (
        fl[:, torch.arange(nf, device=dev)[None, :], grid].sum(-1)
        if nf
        else torch.zeros(b, 1, device=dev)
    )
    combo_lp = combo_lp.reshape(b, -1)  # (B, C)
    kk = min(k, combo_lp.shape[1])
    top_lp, top_idx = combo_lp.topk(kk, -1)
    if kk < k:
        # fewer combinations than k (few agents / lanes): always return k candidates,
        # padded with invalid copies of the best one (Prediction: (B, K) mode_valid)
        top_idx = torch.cat([top_idx, top_idx[:, :1].expand(-1, k - kk)], 1)
        top_lp = F.pad(top_lp, (0, k - kk), value=NEG)
        kk = k
    pick = grid[top_idx]  # (B, kk, nf)
    assign = base[:, None].expand(-1, kk, -1).clone()  # (B, kk, F_all)
    if nf:
        chosen = fv[torch.arange(b, device=dev)[:, None, None], torch.arange(nf, device=dev), pick]
        use = free_ok[:, None].expand(-1, kk, -1)
        cur = assign.gather(2, free[:, None].expand(-1, kk, -1))
        assign.scatter_(2, free[:, None].expand(-1, kk, -1), torch.where(use, chosen, cur))
    cvalid = top_lp > NEG / 2
    cand_l = assign[..., :n]
    cand_h = pairs_to_matrix(assign[..., n:], n, iu, ju)
    # the marginal log-probability of every factor of each candidate
    cand_lp = lp_l[:, None].expand(-1, kk, -1, -1).gather(-1, cand_l[..., None])[..., 0]
    cand_lp = (cand_lp * valid_now[:, None]).sum(-1)
    ph = pair_lp[:, None].expand(-1, kk, -1, -1).gather(-1, assign[..., n:, None])[..., 0]
    pv = (valid_now[:, iu] & valid_now[:, ju])[:, None]
    cand_lp = cand_lp + (ph * pv).sum(-1)
    # invalid agents: null lane, S
    cand_l = torch.where(valid_now[:, None], cand_l, torch.full_like(cand_l, m))
    pair_valid = valid_now[:, :, None] & valid_now[:, None, :]
    cand_h = torch.where(pair_valid[:, None], cand_h, torch.zeros_like(cand_h))
    if gt is not None:
        g_l, g_h = gt
        same = (cand_l == g_l[:, None]).all(-1) & (cand_h == g_h[:, None]).flatten(2).all(-1)
        cvalid = cvalid & ~same
        cand_l = torch.cat([g_l[:, None], cand_l], 1)[:, :k]
        cand_h = torch.cat([g_h[:, None], cand_h], 1)[:, :k]
        g_lp = (lp_l.gather(-1, g_l[..., None])[..., 0] * valid_now).sum(-1)
        g_ph = pair_lp.gather(-1, g_h[:, iu, ju][..., None])[..., 0]  # (B, P)
        g_lp = g_lp + (g_ph * pv[:, 0]).sum(-1)
        cand_lp = torch.cat([g_lp[:, None], cand_lp], 1)[:, :k]
        cvalid = torch.cat([torch.ones_like(cvalid[:, :1]), cvalid], 1)[:, :k]
    return Candidates(cand_l, cand_h, cvalid, cand_lp)


def _factor_scores(
    batch: SceneBatch,
    lp_l: torch.Tensor,
    pair_lp: torch.Tensor,
    iu: torch.Tensor,
    ju: torch.Tensor,
) -> torch.Tensor:
    """``(B, N + P)`` score of every factor: entropy x proximity, agents then pairs.

    An agent factor's entropy is weighted by ``exp(-d_ego / EGO_SCALE)`` and
    ``exp(-min(d_lane, LANE_CAP) / LANE_SCALE)`` (``d_lane``: to the nearest valid lane),
    a pair's by ``exp(-min d_ego / EGO_SCALE)`` and ``exp(-d_pair / PAIR_SCALE)``.

    Args:
        batch: the scenes.
        lp_l: ``(B, N, M + 1)`` final-lane log-marginals.
        pair_lp: ``(B, P, 3)`` homotopy log-marginals of the pairs ``(iu, ju)``.
        iu: ``(P,)`` first agent of each pair.
        ju: ``(P,)`` its second agent.
    """
    xy = batch.agent_xy[:, :, batch.current]
    d_ego = (xy - xy[:, :1]).norm(dim=-1)  # (B, N)
    ent_l = -(lp_l.exp() * lp_l).sum(-1)
    ent_h = -(pair_lp.exp() * pair_lp).sum(-1)
    proj = project_to_polyline(xy[:, :, None], batch.lane_xy[:, None])  # (B, N, M)
    d_lane = proj.distance.masked_fill(~batch.lane_valid[:, None], FAR)
    d_lane = F.pad(d_lane, (0, 1), value=FAR).amin(-1)  # FAR also when M = 0
    d_lane = torch.where(torch.isfinite(d_lane), d_lane, torch.full_like(d_lane, FAR))
    d_pair = (xy[:, iu] - xy[:, ju]).norm(dim=-1)
    score_a = (
        ent_l * torch.exp(-d_ego / EGO_SCALE) * torch.exp(-d_lane.clamp(max=LANE_CAP) / LANE_SCALE)
    )
    near = torch.minimum(d_ego[:, iu], d_ego[:, ju])
    score_p = ent_h * torch.exp(-near / EGO_SCALE) * torch.exp(-d_pair / PAIR_SCALE)
    return torch.cat([score_a, score_p], 1)

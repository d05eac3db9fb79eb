"""The Categorical Traffic Transformer (DESIGN §3).

Pipeline: relative features → encoder (factorised edge-augmented attention over time,
agents and lanes, interleaved with GNN edge and node updates) → marginal mode heads
(a2l with a fixed null logit, a2a symmetrised) → importance sampler (enumerates the most
uncertain factors near the ego, keeps the top ``K``) → energy-based joint scorer ``g(SM)``
→ decoder conditioned on the scene mode through its edges (one-shot with ``R``
refinement rounds, or autoregressive) → unicycle dynamics.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from ctt_rl.geometry import project_to_polyline, rotate, wrap_angle
from ctt_rl.model.config import CTTConfig
from ctt_rl.model.dynamics import DynamicsBounds, rollout
from ctt_rl.model.features import (
    A2A_FEATURES,
    A2L_FEATURES,
    AGENT_FEATURES,
    L2L_FEATURES,
    a2a_edges,
    a2l_edges,
    agent_features,
    l2l_edges,
    lane_feature_size,
    lane_features,
)
from ctt_rl.model.layers import MLP, AttnPool, EdgeAttention, EdgeUpdate, masked_mean
from ctt_rl.model.types import Prediction
from ctt_rl.modes import Homotopy, final_lane_mode, homotopy, label_scene_modes
from ctt_rl.scene import LaneRelation, Scene, SceneBatch

__all__ = ["CTT", "Encoded", "Candidates", "Proposal", "RANKINGS"]

NEG = -1e9

RANKINGS = ("scorer", "marginal")
"""How :meth:`CTT.predict` ranks its ``K`` candidate scene modes: ``"scorer"`` by the
energy-based joint scorer ``g(SM)`` (the paper's, the default), ``"marginal"`` by the sum
of the factors' marginal log-probabilities (the importance sampler's own order)."""


@dataclass
class Encoded:
    """Encoder outputs of a batch (``Th`` history frames).

    Attributes:
        x_a: ``(B, N, Th, D)`` agent tokens.
        x_l: ``(B, M, D)`` lane tokens.
        e_aa: ``(B, Th, N, N, E)`` a2a edges; ``m_aa`` their mask.
        e_al: ``(B, Th, N, M, E)`` a2l edges (zero in the rows of invalid agent
            frames, which the encoder skips); ``m_al`` their mask.
        valid_now: ``(B, N)`` agents valid at the current frame.
        a2l_logits: ``(B, N, M + 1)`` marginal final-lane logits (null last, fixed 0;
            uniform in the no-mode baseline).
        a2a_logits: ``(B, N, N, 3)`` symmetric marginal homotopy logits (uniform in the
            no-mode baseline).
        pooled_al: ``(B, N, M, 2E)``; pooled_aa: ``(B, N, N, 2E)`` time-pooled edges.
    """

    x_a: torch.Tensor
    x_l: torch.Tensor
    e_aa: torch.Tensor
    m_aa: torch.Tensor
    e_al: torch.Tensor
    m_al: torch.Tensor
    valid_now: torch.Tensor
    a2l_logits: torch.Tensor
    a2a_logits: torch.Tensor
    pooled_al: torch.Tensor
    pooled_aa: torch.Tensor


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


@dataclass
class Proposal:
    """``K`` ranked candidate scene modes per scene, not decoded yet (:meth:`CTT.propose`).

    Attributes:
        final_lane: ``(B, K, N)`` int64 (``M`` = null).
        a2a: ``(B, K, N, N)`` int64, symmetric, diagonal ``S``.
        log_prob: ``(B, K)`` float32 log-probability of each candidate (``-inf`` where
            ``mode_valid`` is false).
        mode_valid: ``(B, K)`` bool.
        enc: the scenes' encoding, for :meth:`CTT.decode`.
    """

    final_lane: torch.Tensor
    a2a: torch.Tensor
    log_prob: torch.Tensor
    mode_valid: torch.Tensor
    enc: Encoded

    def pick(self, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The factors of candidates ``index`` (``(B, J)`` int64) to decode.

        Returns:
            ``final_lane (B, J, N)`` and ``a2a (B, J, N, N)``.
        """
        rows = torch.arange(index.shape[0], device=index.device)[:, None]
        return self.final_lane[rows, index], self.a2a[rows, index]


class _Block(nn.Module):
    """One encoder block: T, A, L, A→L, L→A attention; GNN edge and node updates.

    ``update_aa=False`` drops the a2a edge update (the no-mode baseline's last block:
    nothing reads its updated a2a edges there, so its weights would never train).
    """

    def __init__(self, cfg: CTTConfig, update_aa: bool = True):
        super().__init__()
        d, e, h = cfg.d_model, cfg.d_edge, cfg.heads
        self.t_att = EdgeAttention(d, 0, h, cfg.dropout)
        self.aa_att = EdgeAttention(d, e, h, cfg.dropout)
        self.ll_att = EdgeAttention(d, e, h, cfg.dropout)
        self.al_att = EdgeAttention(d, e, h, cfg.dropout)
        self.la_att = EdgeAttention(d, e, h, cfg.dropout)
        self.aa_upd = EdgeUpdate(d, e) if update_aa else None
        self.al_upd = EdgeUpdate(d, e)
        self.al_pool = AttnPool(d, e, h)

    def forward(self, enc: dict, masks: dict) -> dict:
        """One block.

        The agent-lane edges come packed: ``enc["e_al"]`` is ``(R, M, E)``, one row per
        valid (scene, history frame, agent) of ``masks["rows"]`` (:class:`_Rows`), so the
        per-edge work of the A→L update and pooling skips the padded agent slots and
        frames (about half of a highway batch's). Those rows cannot reach a valid output
        (every attention over agents or frames masks them), so packing changes no
        output of a valid row, bit for bit.
        """
        x_a, x_l, e_aa, e_al, e_ll = enc["x_a"], enc["x_l"], enc["e_aa"], enc["e_al"], enc["e_ll"]
        rows: _Rows = masks["rows"]
        x_a = self.t_att(x_a, x_a, masks["tt"])  # (B, N, Th, D) over time
        xt = x_a.transpose(1, 2)  # (B, Th, N, D)
        xt = self.aa_att(xt, xt, masks["aa"], e_aa)
        x_l = self.ll_att(x_l, x_l, masks["ll"], e_ll)
        xt = self.al_att(xt, x_l[:, None], masks["al"], rows.unpack(e_al))
        now = rows.unpack(e_al, frame=-1)  # (B, N, M, E)
        x_l = self.la_att(x_l, xt[:, -1], masks["al"][:, -1].transpose(1, 2), now.transpose(1, 2))
        if self.aa_upd is not None:
            e_aa = self.aa_upd(xt, xt, e_aa)
        x_r = rows.pack(xt)  # (R, D)
        l_r = x_l[rows.scene]  # (R, M, D), each row's scene's lanes
        e_al = self.al_upd(x_r[:, None], l_r, e_al[:, None])[:, 0]
        x_r = self.al_pool(x_r, e_al, rows.pack(masks["al"]))
        xt = rows.scatter(xt, x_r)
        return {"x_a": xt.transpose(1, 2), "x_l": x_l, "e_aa": e_aa, "e_al": e_al, "e_ll": e_ll}


class _Rows:
    """The valid (scene, history frame, agent) rows of ``(B, Th, N, ...)`` tensors.

    Args:
        valid: ``(B, Th, N)`` bool.
    """

    def __init__(self, valid: torch.Tensor):
        self.shape = valid.shape
        self.index = valid.flatten().nonzero().flatten()  # (R,) into B * Th * N
        th, n = valid.shape[1:]
        self.scene = self.index // (th * n)  # (R,)
        self.frame = self.index // n % th

    def pack(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, Th, N, ...) -> (R, ...)``."""
        return x.flatten(0, 2)[self.index]

    def unpack(self, x: torch.Tensor, frame: int | None = None) -> torch.Tensor:
        """``(R, ...) -> (B, Th, N, ...)``, zeros in the other rows.

        With ``frame`` only that history frame: ``(B, N, ...)``.
        """
        b, th, n = self.shape
        if frame is not None and not -th <= frame < th:
            raise IndexError(f"frame {frame} out of range for {th} history frames")
        if frame is None:
            out = x.new_zeros(b * th * n, *x.shape[1:])
            return out.index_copy(0, self.index, x).view(b, th, n, *x.shape[1:])
        sel = self.frame == frame % th
        out = x.new_zeros(b * n, *x.shape[1:])
        flat = self.scene[sel] * n + self.index[sel] % n
        return out.index_copy(0, flat, x[sel]).view(b, n, *x.shape[1:])

    def scatter(self, full: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``full (B, Th, N, ...)`` with its valid rows replaced by ``x (R, ...)``."""
        return full.flatten(0, 2).index_copy(0, self.index, x).view_as(full)


class CTT(nn.Module):
    """The Categorical Traffic Transformer.

    Args:
        cfg: architecture and loss settings.
        lane_points: ``P``, points per lane segment of the data.
        num_hist: history frames of the data.
        num_fut: future frames of the data.
        dt: frame step [s].
    """

    def __init__(
        self,
        cfg: CTTConfig | None = None,
        lane_points: int = 20,
        num_hist: int = 6,
        num_fut: int = 20,
        dt: float = 0.2,
    ):
        super().__init__()
        cfg = cfg or CTTConfig()
        self.cfg, self.lane_points, self.num_hist, self.num_fut, self.dt = (
            cfg,
            lane_points,
            num_hist,
            num_fut,
            dt,
        )
        d, e, h = cfg.d_model, cfg.d_edge, cfg.heads
        self.bounds = DynamicsBounds()
        # encoder
        self.agent_in = MLP(AGENT_FEATURES, d)
        self.lane_in = MLP(lane_feature_size(lane_points), d)
        self.hist_time = nn.Parameter(torch.randn(num_hist, d) * 0.02)
        self.aa_in = MLP(A2A_FEATURES, e)
        self.al_in = MLP(A2L_FEATURES, e)
        self.ll_in = MLP(L2L_FEATURES, e)
        # The no-mode baseline reads neither the marginal heads nor the last block's
        # a2a edges (its decoder rebuilds its own edges): it has neither, so every
        # parameter of either model is trained.
        self.blocks = nn.ModuleList(
            [
                _Block(cfg, update_aa=cfg.mode_supervision or i < cfg.enc_blocks - 1)
                for i in range(cfg.enc_blocks)
            ]
        )
        if cfg.mode_supervision:
            # marginal heads
            self.a2l_head = MLP(2 * d + 2 * e, 1, d)
            self.a2a_head = MLP(2 * d + 2 * e, len(Homotopy), d)
            # joint scorer g(SM): edge updates between rounds, so rounds - 1 of them
            rounds = cfg.scorer_rounds
            self.g_al = MLP(2 * e + d, d)
            self.g_aa = nn.Linear(2 * e + len(Homotopy), e)
            self.g_null = nn.Parameter(torch.zeros(d))
            self.g_pool_aa = nn.ModuleList([AttnPool(d, e, h) for _ in range(rounds)])
            self.g_upd_aa = nn.ModuleList([EdgeUpdate(d, e) for _ in range(rounds - 1)])
            self.g_out = MLP(d, 1)
        else:
            self.latent = nn.Parameter(torch.randn(cfg.num_modes, d) * 0.1)
            self.latent_head = MLP(d, cfg.num_modes)
        # decoder
        self.num_keys = math.ceil(num_fut / cfg.dec_stride)
        self.fut_time = nn.Parameter(torch.randn(self.num_keys, d) * 0.02)
        self.dec_in = MLP(2 * d + 1, d)
        self.dec_aa = MLP(A2A_FEATURES + len(Homotopy) + 1, e)
        self.dec_al = MLP(A2L_FEATURES + 2, e)
        self.dec_t = nn.ModuleList([EdgeAttention(d, 0, h) for _ in range(cfg.dec_layers)])
        self.dec_a = nn.ModuleList([EdgeAttention(d, e, h) for _ in range(cfg.dec_layers)])
        self.dec_l = nn.ModuleList([EdgeAttention(d, e, h) for _ in range(cfg.dec_layers)])
        self.dec_out = MLP(d, 2 * cfg.dec_stride)

    # ------------------------------------------------------------------ encoder
    def check_batch(self, batch: SceneBatch) -> None:
        """Raise ``ValueError`` if the batch does not match the model's data settings."""
        got = (batch.lane_xysc.shape[-2], batch.num_hist, batch.num_fut, round(batch.dt, 6))
        want = (self.lane_points, self.num_hist, self.num_fut, round(self.dt, 6))
        if got != want:
            raise ValueError(
                f"batch has (lane points, history, future, dt) = {got}; the model was built for "
                f"{want}"
            )

    def encode(self, batch: SceneBatch) -> Encoded:
        """Run the encoder and the marginal heads."""
        self.check_batch(batch)
        th = batch.num_hist
        valid_h = batch.agent_valid[..., :th]
        x_a = self.agent_in(agent_features(batch)) + self.hist_time
        x_a = x_a * valid_h[..., None]
        x_l = self.lane_in(lane_features(batch))
        e_aa, m_aa = a2a_edges(
            batch.agent_xy[..., :th, :],
            batch.agent_heading[..., :th],
            batch.agent_speed[..., :th],
            valid_h,
            batch.agent_length,
            batch.agent_width,
        )
        e_al, m_al = a2l_edges(
            batch.agent_xy[..., :th, :],
            batch.agent_heading[..., :th],
            valid_h,
            batch.lane_xy,
            batch.lane_valid,
        )
        e_ll, m_ll = l2l_edges(batch)
        tt = valid_h[..., :, None] & valid_h[..., None, :]
        rows = _Rows(valid_h.transpose(1, 2))
        masks = {"tt": tt, "aa": m_aa, "al": m_al, "ll": m_ll, "rows": rows}
        enc = {
            "x_a": x_a,
            "x_l": x_l,
            "e_aa": self.aa_in(e_aa),
            "e_al": self.al_in(rows.pack(e_al)),
            "e_ll": self.ll_in(e_ll),
        }
        for blk in self.blocks:
            enc = blk(enc, masks)
        x_a, x_l, e_aa = enc["x_a"], enc["x_l"], enc["e_aa"]
        e_al = rows.unpack(enc["e_al"])
        pooled_al = torch.cat([masked_mean(e_al, m_al, 1), e_al[:, -1]], -1)
        pooled_aa = torch.cat([masked_mean(e_aa, m_aa, 1), e_aa[:, -1]], -1)
        a2l_logits, a2a_logits = self._marginal_logits(
            batch, x_a[:, :, -1], x_l, pooled_al, pooled_aa
        )
        return Encoded(
            x_a,
            x_l,
            e_aa,
            m_aa,
            e_al,
            m_al,
            batch.agent_valid[..., th - 1],
            a2l_logits,
            a2a_logits,
            pooled_al,
            pooled_aa,
        )

    def _marginal_logits(
        self,
        batch: SceneBatch,
        x_now: torch.Tensor,
        x_l: torch.Tensor,
        pooled_al: torch.Tensor,
        pooled_aa: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Marginal heads: ``(B, N, M + 1)`` a2l logits, ``(B, N, N, 3)`` symmetric a2a.

        The no-mode baseline has no heads: uniform logits (padded lanes excluded).
        """
        n, m = x_now.shape[1], x_l.shape[1]
        if not self.cfg.mode_supervision:
            lane_logit = x_now.new_zeros(x_now.shape[0], n, m)
            lane_logit = lane_logit.masked_fill(~batch.lane_valid[:, None], NEG)
            a2l_logits = _append_null(lane_logit)
            return a2l_logits, x_now.new_zeros(x_now.shape[0], n, n, len(Homotopy))
        lane_logit = self.a2l_head(
            torch.cat(
                [
                    x_now[:, :, None].expand(-1, -1, m, -1),
                    x_l[:, None].expand(-1, n, -1, -1),
                    pooled_al,
                ],
                -1,
            )
        )[..., 0]
        lane_logit = lane_logit.masked_fill(~batch.lane_valid[:, None], NEG)
        a2l_logits = _append_null(lane_logit)
        hh = self.a2a_head(
            torch.cat(
                [
                    x_now[:, :, None].expand(-1, -1, n, -1),
                    x_now[:, None].expand(-1, n, -1, -1),
                    pooled_aa,
                ],
                -1,
            )
        )
        a2a_logits = (hh + hh.transpose(1, 2)) / 2
        return a2l_logits, a2a_logits

    # ------------------------------------------------------------------ sampler
    @torch.no_grad()
    def sample_modes(
        self,
        batch: SceneBatch,
        enc: Encoded,
        k: int,
        condition: tuple[torch.Tensor, torch.Tensor] | None = None,
        gt: tuple[torch.Tensor, torch.Tensor] | None = None,
        diverse_lanes: bool = False,
    ) -> Candidates:
        """Importance-sample ``k`` candidate scene modes per scene.

        Factors are scored by closeness to the ego, agent-lane (or agent-agent) distance
        and the entropy of their marginal; the ``free_factors`` best are enumerated over
        their ``values_per_factor`` most likely values, every other factor takes its
        argmax (or its condition), and the ``k`` combinations with the largest sum of
        marginal log-probabilities are kept.

        Args:
            batch: the scenes.
            enc: their encoding.
            k: candidates per scene (always ``k``; invalid copies pad a scene with fewer
                combinations).
            condition: ``(final_lane (B, N), a2a (B, N, N))`` int64, ``-1`` = free; every
                candidate honours the fixed factors.
            gt: ground-truth factors, put at index 0 (training); samples equal to it are
                dropped.
            diverse_lanes: give the GT lane's left/right neighbours its probability.

        Returns:
            :class:`Candidates`.
        """
        b, n = enc.valid_now.shape
        m = enc.a2l_logits.shape[-1] - 1
        dev = enc.valid_now.device
        lp_l = enc.a2l_logits.float().log_softmax(-1)  # (B, N, M+1)
        lp_h = enc.a2a_logits.float().log_softmax(-1)  # (B, N, N, 3)
        if diverse_lanes and gt is not None and m > 0:
            gl = gt[0].clamp(max=m)
            rel = F.pad(batch.lane_relation, (0, 1, 0, 1))  # null row/col: NONE
            side = rel.gather(1, gl[..., None].expand(-1, -1, m + 1))  # (B, N, M+1)
            side = (side == LaneRelation.LEFT) | (side == LaneRelation.RIGHT)
            glp = lp_l.gather(-1, gl[..., None])
            lp_l = torch.where(side, torch.maximum(lp_l, glp), lp_l)
        # factor list: N agent factors then the N(N-1)/2 pairs i < j
        iu, ju = torch.triu_indices(n, n, 1, device=dev)
        v = self.cfg.values_per_factor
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
        # scores: uncertainty x proximity to the ego (x agent-lane / agent-agent proximity)
        xy = batch.agent_xy[:, :, batch.current]
        d_ego = (xy - xy[:, :1]).norm(dim=-1)  # (B, N)
        ent_l = -(lp_l.exp() * lp_l).sum(-1)
        ent_h = -(pair_lp.exp() * pair_lp).sum(-1)
        proj = project_to_polyline(xy[:, :, None], batch.lane_xy[:, None])  # (B, N, M)
        d_lane = proj.distance.masked_fill(~batch.lane_valid[:, None], 1e6)
        d_lane = F.pad(d_lane, (0, 1), value=1e6).amin(-1)  # 1e6 also when M = 0
        d_lane = torch.where(torch.isfinite(d_lane), d_lane, torch.full_like(d_lane, 1e6))
        d_pair = (xy[:, iu] - xy[:, ju]).norm(dim=-1)
        score_a = ent_l * torch.exp(-d_ego / 30.0) * torch.exp(-d_lane.clamp(max=50) / 10.0)
        near = torch.minimum(d_ego[:, iu], d_ego[:, ju])
        score_p = ent_h * torch.exp(-near / 30.0) * torch.exp(-d_pair / 20.0)
        score = torch.cat([score_a, score_p], 1)
        ok = torch.cat([enc.valid_now, enc.valid_now[:, iu] & enc.valid_now[:, ju]], 1)
        if condition is not None:
            c_l, c_h = condition
            fixed = torch.cat([c_l >= 0, c_h[:, iu, ju] >= 0], 1)
            ok = ok & ~fixed
        score = score.masked_fill(~ok, -1.0)
        nf = min(self.cfg.free_factors, score.shape[1])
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
        # enumerate the free factors' values
        grid = torch.cartesian_prod(*[torch.arange(w, device=dev)] * nf) if nf else None
        if grid is None or nf == 0:
            grid = torch.zeros(1, 0, dtype=torch.int64, device=dev)
        elif nf == 1:
            grid = grid[:, None]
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
            chosen = fv[
                torch.arange(b, device=dev)[:, None, None], torch.arange(nf, device=dev), pick
            ]
            use = free_ok[:, None].expand(-1, kk, -1)
            cur = assign.gather(2, free[:, None].expand(-1, kk, -1))
            assign.scatter_(2, free[:, None].expand(-1, kk, -1), torch.where(use, chosen, cur))
        cvalid = top_lp > NEG / 2
        cand_l = assign[..., :n]
        cand_h = self._pairs_to_matrix(assign[..., n:], n, iu, ju)
        # the marginal log-probability of every factor of each candidate
        cand_lp = lp_l[:, None].expand(-1, kk, -1, -1).gather(-1, cand_l[..., None])[..., 0]
        cand_lp = (cand_lp * enc.valid_now[:, None]).sum(-1)
        ph = pair_lp[:, None].expand(-1, kk, -1, -1).gather(-1, assign[..., n:, None])[..., 0]
        pv = (enc.valid_now[:, iu] & enc.valid_now[:, ju])[:, None]
        cand_lp = cand_lp + (ph * pv).sum(-1)
        # invalid agents: null lane, S
        cand_l = torch.where(enc.valid_now[:, None], cand_l, torch.full_like(cand_l, m))
        pair_valid = enc.valid_now[:, :, None] & enc.valid_now[:, None, :]
        cand_h = torch.where(pair_valid[:, None], cand_h, torch.zeros_like(cand_h))
        if gt is not None:
            g_l, g_h = gt
            same = (cand_l == g_l[:, None]).all(-1) & (cand_h == g_h[:, None]).flatten(2).all(-1)
            cvalid = cvalid & ~same
            cand_l = torch.cat([g_l[:, None], cand_l], 1)[:, :k]
            cand_h = torch.cat([g_h[:, None], cand_h], 1)[:, :k]
            g_lp = (lp_l.gather(-1, g_l[..., None])[..., 0] * enc.valid_now).sum(-1)
            g_ph = pair_lp.gather(-1, g_h[:, iu, ju][..., None])[..., 0]  # (B, P)
            g_lp = g_lp + (g_ph * pv[:, 0]).sum(-1)
            cand_lp = torch.cat([g_lp[:, None], cand_lp], 1)[:, :k]
            cvalid = torch.cat([torch.ones_like(cvalid[:, :1]), cvalid], 1)[:, :k]
        return Candidates(cand_l, cand_h, cvalid, cand_lp)

    @staticmethod
    def _pairs_to_matrix(
        pairs: torch.Tensor, n: int, iu: torch.Tensor, ju: torch.Tensor
    ) -> torch.Tensor:
        out = pairs.new_zeros(*pairs.shape[:-1], n, n)
        out[..., iu, ju] = pairs
        out[..., ju, iu] = pairs
        return out

    # ------------------------------------------------------------------ joint scorer
    def score_modes(self, batch: SceneBatch, enc: Encoded, cand: Candidates) -> torch.Tensor:
        """Unnormalised joint log-likelihood ``g(SM)`` of each candidate.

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

    # ------------------------------------------------------------------ decoder
    def _current_state(self, batch: SceneBatch) -> tuple[torch.Tensor, ...]:
        c = batch.current
        return batch.agent_xy[:, :, c], batch.agent_heading[:, :, c], batch.agent_speed[:, :, c]

    def _constant_velocity(self, batch: SceneBatch, k: int) -> tuple[torch.Tensor, ...]:
        xy0, h0, v0 = self._current_state(batch)
        t = torch.arange(1, self.num_fut + 1, device=xy0.device, dtype=xy0.dtype) * self.dt
        d = (
            torch.stack([torch.cos(h0), torch.sin(h0)], -1)[..., None, :]
            * (v0[..., None] * t)[..., None]
        )
        xy = xy0[..., None, :] + d
        h = h0[..., None].expand(-1, -1, self.num_fut)
        v = v0[..., None].expand(-1, -1, self.num_fut)
        return tuple(z[:, None].expand(-1, k, *z.shape[1:]) for z in (xy, h, v))

    def decode(
        self,
        batch: SceneBatch,
        enc: Encoded,
        final_lane: torch.Tensor | None,
        a2a: torch.Tensor | None,
        latent: torch.Tensor | None = None,
        autoregressive: bool = False,
    ) -> dict[str, torch.Tensor]:
        """Decode every agent's future under each of ``K`` scene modes.

        Args:
            batch: the scenes.
            enc: their encoding.
            final_lane: ``(B, K, N)`` final-lane factors (``None`` with ``latent``).
            a2a: ``(B, K, N, N)`` homotopy factors (``None`` with ``latent``).
            latent: ``(B, K, D)`` latent codes of the no-mode baseline.
            autoregressive: decode key frame by key frame instead of one-shot.

        Returns:
            ``xy (B, K, N, Tf, 2)``, ``heading``, ``speed``, ``accel``, ``yaw_rate``
            ``(B, K, N, Tf)``.
        """
        cfg = self.cfg
        b, n = enc.valid_now.shape
        k = final_lane.shape[1] if final_lane is not None else latent.shape[1]
        m = batch.num_lanes
        dev = enc.x_l.device
        xy0, h0, v0 = self._current_state(batch)
        valid = enc.valid_now[:, None].expand(-1, k, -1)
        # the lanes each agent sees: the nearest ones, its chosen lane always included
        proj = project_to_polyline(xy0[:, :, None], batch.lane_xy[:, None])
        dist = proj.distance.masked_fill(~batch.lane_valid[:, None], 1e6)[:, None].expand(
            -1, k, -1, -1
        )
        nl = min(cfg.dec_lanes, m)
        if final_lane is not None and m > 0:
            chosen = F.one_hot(final_lane, m + 1)[..., :m].bool()
            dist = dist.masked_fill(chosen, -1.0)
        lane_idx = (
            dist.topk(nl, -1, largest=False).indices
            if nl
            else torch.zeros(b, k, n, 0, dtype=torch.long, device=dev)
        )
        bi = torch.arange(b, device=dev)[:, None, None, None]
        sel_xy = batch.lane_xy[bi, lane_idx]  # (B, K, N, L, P, 2)
        sel_valid = batch.lane_valid[bi, lane_idx] & valid[..., None]
        sel_tok = enc.x_l[bi, lane_idx]  # (B, K, N, L, D)
        if final_lane is not None and m > 0:
            is_chosen = (lane_idx == final_lane[..., None]).float()
            lane_tok = enc.x_l[bi[..., 0], final_lane.clamp(max=m - 1)]
            null = (final_lane == m)[..., None].float()
            lane_tok = lane_tok * (1 - null)
        else:
            is_chosen = torch.zeros(lane_idx.shape, device=dev)
            lane_tok = torch.zeros(b, k, n, cfg.d_model, device=dev)
            null = torch.ones(b, k, n, 1, device=dev)
        x_now = enc.x_a[:, None, :, -1].expand(-1, k, -1, -1)
        y0 = self.dec_in(torch.cat([x_now, lane_tok, null], -1))
        if latent is not None:
            y0 = y0 + latent[:, :, None]
        y0 = y0[..., None, :] + self.fut_time  # (B, K, N, Tk, D)
        hist = enc.x_a[:, None].expand(-1, k, -1, -1, -1)  # (B, K, N, Th, D)
        h_onehot = (
            F.one_hot(a2a, 3).float() if a2a is not None else torch.zeros(b, k, n, n, 3, device=dev)
        )
        aux = self._constant_velocity(batch, k)
        tk, s = self.num_keys, cfg.dec_stride
        key_frames = torch.clamp(torch.arange(tk, device=dev) * s + s - 1, max=self.num_fut - 1)
        th = enc.x_a.shape[2]
        mask_hist = (
            enc.x_a.new_ones(b, k, n, tk, th, dtype=torch.bool)
            & (batch.agent_valid[:, None, :, None, :th])
        )
        steps = range(tk) if autoregressive else range(cfg.refine_rounds)
        controls = torch.zeros(b, k, n, tk, 2 * s, device=dev)
        for r in steps:
            y = y0
            if autoregressive:
                causal = (
                    torch.arange(tk, device=dev)[None, :] <= torch.arange(tk, device=dev)[:, None]
                )
            else:
                causal = torch.ones(tk, tk, dtype=torch.bool, device=dev)
            mask_t = torch.cat([mask_hist, causal.expand(b, k, n, tk, tk)], -1)
            a_xy, a_h, a_v = (
                z[..., key_frames, :] if z.dim() == 5 else z[..., key_frames] for z in aux
            )
            e_aa, m_aa = a2a_edges(
                a_xy.flatten(0, 1),
                a_h.flatten(0, 1),
                a_v.flatten(0, 1),
                valid.flatten(0, 1)[..., None].expand(-1, -1, tk),
                batch.agent_length.repeat_interleave(k, 0),
                batch.agent_width.repeat_interleave(k, 0),
            )
            e_aa = e_aa.unflatten(0, (b, k))  # (B, K, Tk, N, N, F)
            m_aa = m_aa.unflatten(0, (b, k))
            hom_m = homotopy(
                torch.cat([xy0[:, None, :, None].expand(-1, k, -1, -1, -1), aux[0]], 3),
                valid[..., None].expand(-1, -1, -1, self.num_fut + 1),
            )[1]
            hom_m = hom_m.gather(
                -1,
                (a2a if a2a is not None else torch.zeros(b, k, n, n, dtype=torch.long, device=dev))[
                    ..., None
                ],
            )
            e_aa = self.dec_aa(
                torch.cat(
                    [
                        e_aa,
                        h_onehot[:, :, None].expand(-1, -1, tk, -1, -1, -1),
                        hom_m[:, :, None].expand(-1, -1, tk, -1, -1, -1).clamp(-3, 3),
                    ],
                    -1,
                )
            )
            e_al, m_al = a2l_edges(
                a_xy, a_h, valid[..., None].expand(-1, -1, -1, tk), sel_xy, sel_valid
            )
            # e_al: (B, K, Tk, N, L, F) -> per agent (B, K, N, Tk, L, F)
            fin = project_to_polyline(aux[0][..., -1, None, :], sel_xy)  # (B, K, N, L)
            on_margin = torch.minimum(
                (1.8 - fin.lateral.abs()) / 1.8, (fin.length - fin.s) / 30.0
            ).clamp(-3, 3)
            e_al = e_al.transpose(2, 3)
            m_al = m_al.transpose(2, 3)
            e_al = self.dec_al(
                torch.cat(
                    [
                        e_al,
                        is_chosen[:, :, :, None, :, None].expand(*e_al.shape[:-1], 1),
                        on_margin[:, :, :, None, :, None].expand(*e_al.shape[:-1], 1),
                    ],
                    -1,
                )
            )
            for li in range(cfg.dec_layers):
                ctx = torch.cat([hist, y], 3)
                y = self.dec_t[li](y, ctx, mask_t)
                yt = y.transpose(2, 3)  # (B, K, Tk, N, D)
                yt = self.dec_a[li](yt, yt, m_aa, e_aa)
                y = yt.transpose(2, 3)
                y = self.dec_l[li](y, sel_tok, m_al, e_al)
            out = self.dec_out(y)  # (B, K, N, Tk, 2s)
            if autoregressive:
                controls = torch.where((torch.arange(tk, device=dev) == r)[:, None], out, controls)
            else:
                controls = out
            traj = self._integrate(controls, xy0, h0, v0, k)
            aux = tuple(z.detach() for z in traj[:3])
        xy, heading, speed, accel, yaw = traj
        return {"xy": xy, "heading": heading, "speed": speed, "accel": accel, "yaw_rate": yaw}

    def _integrate(self, controls: torch.Tensor, xy0, h0, v0, k: int) -> tuple[torch.Tensor, ...]:
        b, _, n, tk, _ = controls.shape
        c = controls.unflatten(-1, (self.cfg.dec_stride, 2)).flatten(3, 4)[..., : self.num_fut, :]
        start = (z[:, None].expand(-1, k, *z.shape[1:]) for z in (xy0, h0, v0))
        xy0k, h0k, v0k = start
        if self.cfg.use_dynamics:
            lo, hi = self.bounds.accel
            accel = (lo + hi) / 2 + (hi - lo) / 2 * torch.tanh(c[..., 0])
            # [-0.5, 0.5] rad/s, then clamped to the speed-dependent limit in rollout
            yaw = 0.5 * torch.tanh(c[..., 1])
            # Integrate the displacement from the origin and add the (possibly large,
            # hundreds of metres) start position once: accumulating the steps onto world
            # coordinates rounds at every step (float32 ulp ~6e-5 m at 1 km) and breaks
            # the rigid-motion invariance of the outputs.
            rel, heading, speed = rollout(
                torch.zeros_like(xy0k), h0k, v0k, accel, yaw, self.dt, self.bounds
            )
            return xy0k[..., None, :] + rel, heading, speed, accel, yaw
        # ablation: position increments in the agent's current frame
        step = rotate(c * 2.0, h0k[..., None])
        xy = xy0k[..., None, :] + step.cumsum(-2)
        # headings and speeds from the increments themselves, not from differences of
        # the (large) world positions, which cancel in float32
        speed = step.norm(dim=-1) / self.dt
        # A (near-)zero increment has no direction: atan2(0, 0) = 0 would be a world-frame
        # heading (e.g. the undecoded keys of the autoregressive decoder, whose controls
        # are still 0), breaking invariance, and its gradient is NaN. Such steps keep the
        # previous heading (the current one at the start).
        moving = speed > 1e-3
        safe = torch.where(moving[..., None], step, torch.ones_like(step))
        raw = torch.atan2(safe[..., 1], safe[..., 0])
        prev, hs = h0k, []
        for t in range(raw.shape[-1]):
            prev = torch.where(moving[..., t], raw[..., t], prev)
            hs.append(prev)
        heading = wrap_angle(torch.stack(hs, -1))
        zeros = torch.zeros_like(speed)
        return xy, heading, speed, zeros, zeros

    # ------------------------------------------------------------------ losses
    def ground_truth(self, batch: SceneBatch) -> tuple[torch.Tensor, ...]:
        """GT factors ``(final_lane (B, N), a2a (B, N, N), final_valid (B, N), a2a_valid)``."""
        modes = label_scene_modes(batch)
        m = batch.num_lanes
        fl = torch.where(modes.final_valid, modes.final_lane, torch.full_like(modes.final_lane, m))
        # Only pairs of agents present now are modelled (the sampler gives the others S,
        # the encoder has no current token for them); an agent that appears later would
        # otherwise get a homotopy label and a2a loss from its future alone.
        now = batch.agent_valid[:, :, batch.current]
        hvalid = modes.a2a_valid & now[:, :, None] & now[:, None, :]
        gh = torch.where(hvalid, modes.a2a, torch.zeros_like(modes.a2a))
        return fl, gh, modes.final_valid, hvalid

    def loss(self, batch: SceneBatch) -> tuple[torch.Tensor, dict[str, float]]:
        """Total training loss and every term by name.

        Terms: ``a2l``, ``a2a`` (marginal cross-entropy), ``sm`` (joint scorer
        cross-entropy over the candidates, GT at index 0), ``xy``, ``yaw``
        (reconstruction under the GT mode), ``a2l_con``, ``a2a_con`` (ReLU of minus the
        margin of the conditioned class, over the decoded modes), ``effort``, ``jerk``,
        ``collision`` (regularisation). The no-mode baseline has ``xy``, ``yaw``,
        ``latent`` and the regularisers.
        """
        if not self.cfg.mode_supervision:
            return self._latent_loss(batch)
        cfg = self.cfg
        enc = self.encode(batch)
        gl, gh, fvalid, hvalid = self.ground_truth(batch)
        n = gl.shape[1]
        upper = torch.triu(torch.ones(n, n, dtype=torch.bool, device=gl.device), 1)
        pv = hvalid & upper
        terms: dict[str, torch.Tensor] = {}
        terms["a2l"] = _masked_ce(enc.a2l_logits, gl, fvalid)
        terms["a2a"] = _masked_ce(enc.a2a_logits, gh, pv)
        cand = self.sample_modes(
            batch, enc, cfg.train_modes, gt=(gl, gh), diverse_lanes=cfg.diverse_lane_samples
        )
        g = self.score_modes(batch, enc, cand)
        terms["sm"] = F.cross_entropy(g, torch.zeros(g.shape[0], dtype=torch.long, device=g.device))
        kd = min(1 + cfg.decode_train_modes, cand.final_lane.shape[1])
        dec = self.decode(batch, enc, cand.final_lane[:, :kd], cand.a2a[:, :kd])
        dec_valid = cand.valid[:, :kd]
        terms.update(self._trajectory_terms(batch, enc, dec, 0))
        con_l, con_h = self._consistency(
            batch, enc, dec, cand.final_lane[:, :kd], cand.a2a[:, :kd], dec_valid
        )
        terms["a2l_con"], terms["a2a_con"] = con_l, con_h
        total = (
            cfg.w_a2l * terms["a2l"]
            + cfg.w_a2a * terms["a2a"]
            + cfg.w_sm * terms["sm"]
            + cfg.w_xy * terms["xy"]
            + cfg.w_yaw * terms["yaw"]
            + cfg.w_con * (terms["a2l_con"] + terms["a2a_con"])
            + cfg.w_effort * terms["effort"]
            + cfg.w_jerk * terms["jerk"]
            + cfg.w_collision * terms["collision"]
        )
        return total, {k: float(v.detach()) for k, v in terms.items()}

    def _trajectory_terms(
        self, batch: SceneBatch, enc: Encoded, dec: dict, k: int | torch.Tensor
    ) -> dict:
        """Reconstruction of mode ``k`` (an int, or ``(B,)`` indices) and the regularisers."""
        c = batch.current
        b = batch.batch_size
        idx = torch.as_tensor(k, device=dec["xy"].device).expand(b)
        bi = torch.arange(b, device=idx.device)
        xy, head = dec["xy"][bi, idx], dec["heading"][bi, idx]
        gt_xy, gt_h = batch.agent_xy[:, :, c + 1 :], batch.agent_heading[:, :, c + 1 :]
        fv = batch.agent_valid[:, :, c + 1 :] & enc.valid_now[..., None]
        err = F.smooth_l1_loss(xy, gt_xy, reduction="none").sum(-1)

        yaw_err = wrap_angle(head - gt_h).abs()
        cnt = fv.sum().clamp_min(1)
        terms = {"xy": (err * fv).sum() / cnt, "yaw": (yaw_err * fv).sum() / cnt}
        now = enc.valid_now[:, None, :, None]
        cnt_all = (now.expand_as(dec["accel"])).sum().clamp_min(1)
        terms["effort"] = ((dec["accel"] / 3) ** 2 + (dec["yaw_rate"] / 0.5) ** 2).mul(
            now
        ).sum() / cnt_all
        jerk = (dec["accel"][..., 1:] - dec["accel"][..., :-1]) / self.dt / 10
        terms["jerk"] = (jerk**2).mul(now).sum() / cnt_all
        # soft collision penalty between the decoded agents of mode k: each box is covered
        # by three discs of half its width along its length (one disc per car missed
        # nose-to-tail overlaps of 5 m cars)
        width, length = batch.agent_width, batch.agent_length
        off = ((length - width).clamp_min(0) / 2)[..., None] * xy.new_tensor([-1.0, 0.0, 1.0])
        u = torch.stack([torch.cos(head), torch.sin(head)], -1)  # (B, N, Tf, 2)
        discs = xy[:, :, None] + off[..., None, None] * u[:, :, None]  # (B, N, 3, Tf, 2)
        d = (discs[:, :, :, None, None] - discs[:, None, None]).norm(dim=-1)  # (B,N,3,N,3,Tf)
        r = (width[:, :, None] + width[:, None]) / 2 + 0.2  # (B, N, N)
        n = xy.shape[1]
        pair = (
            enc.valid_now[:, :, None]
            & enc.valid_now[:, None]
            & ~torch.eye(n, dtype=torch.bool, device=xy.device)
        )
        pen = F.relu(r[:, :, None, :, None, None] - d).amax((2, 4)) * pair[..., None]
        terms["collision"] = pen.sum() / pair.sum().clamp_min(1) / self.num_fut
        return terms

    def _consistency(
        self, batch, enc, dec, final_lane, a2a, mode_valid
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """ReLU(-margin) of each decoded mode's conditioned a2l and a2a classes."""
        from ctt_rl.modes import A2L, a2l_margins

        c = batch.current
        xy, head = dec["xy"], dec["heading"]
        lanes = batch.lane_xy[:, None]
        on = a2l_margins(xy[..., -1:, :], head[..., -1:], lanes, batch.lane_valid[:, None])[
            ..., 0, :, A2L.ON
        ]
        _, lm = final_lane_mode(on)  # (B, K, N, M+1)
        ml = lm.gather(-1, final_lane[..., None])[..., 0]
        now = enc.valid_now[:, None] & mode_valid[..., None]
        con_l = (F.relu(-ml) * now).sum() / now.sum().clamp_min(1)
        k = xy.shape[1]
        full = torch.cat([batch.agent_xy[:, None, :, c : c + 1].expand(-1, k, -1, -1, -1), xy], 3)
        fvalid = enc.valid_now[:, None, :, None].expand(-1, k, -1, full.shape[3])
        _, hm, _, _ = homotopy(full, fvalid)
        mh = hm.gather(-1, a2a[..., None])[..., 0]
        n = xy.shape[2]
        upper = torch.triu(torch.ones(n, n, dtype=torch.bool, device=xy.device), 1)
        pv = (
            (enc.valid_now[:, :, None] & enc.valid_now[:, None])[:, None]
            & upper
            & mode_valid[..., None, None]
        )
        con_h = (F.relu(-mh) * pv).sum() / pv.sum().clamp_min(1)
        return con_l, con_h

    def _latent_loss(self, batch: SceneBatch) -> tuple[torch.Tensor, dict[str, float]]:
        """No-mode baseline: min-over-K reconstruction of K learned latent codes."""
        cfg = self.cfg
        enc = self.encode(batch)
        b = batch.batch_size
        lat = self.latent[None].expand(b, -1, -1)
        dec = self.decode(batch, enc, None, None, latent=lat)
        c = batch.current
        fv = batch.agent_valid[:, :, c + 1 :] & enc.valid_now[..., None]
        err = (dec["xy"] - batch.agent_xy[:, None, :, c + 1 :]).norm(dim=-1)  # (B, K, N, Tf)
        scene_err = (err * fv[:, None]).sum((2, 3)) / fv[:, None].sum((2, 3)).clamp_min(1)
        best = scene_err.argmin(-1)
        terms = self._trajectory_terms(batch, enc, dec, best)
        logits = self.latent_head(masked_mean(enc.x_a[:, :, -1], enc.valid_now, 1))
        terms["latent"] = F.cross_entropy(logits, best)
        total = (
            cfg.w_xy * terms["xy"]
            + cfg.w_yaw * terms["yaw"]
            + terms["latent"]
            + cfg.w_effort * terms["effort"]
            + cfg.w_jerk * terms["jerk"]
            + cfg.w_collision * terms["collision"]
        )
        return total, {k: float(v.detach()) for k, v in terms.items()}

    # ------------------------------------------------------------------ prediction
    def _check_call(
        self, batch: SceneBatch, num_modes: Any, chunk: Any = 1, encoded: Any = None
    ) -> int:
        """``K`` of a :meth:`predict` / :meth:`propose` call, after checking its arguments.

        Raises:
            TypeError: ``batch`` is not a :class:`~ctt_rl.scene.SceneBatch` (an unbatched
                :class:`~ctt_rl.scene.Scene` included), ``encoded`` is not an
                :class:`Encoded`, or ``num_modes`` / ``chunk`` is not an integer.
            ValueError: ``num_modes`` or ``chunk`` below 1.
        """
        if not isinstance(batch, SceneBatch):
            hint = (
                "; batch a single scene with ctt_rl.scene.collate([scene])"
                if isinstance(batch, Scene)
                else ""
            )
            raise TypeError(f"batch must be a SceneBatch, got {type(batch).__name__}{hint}")
        if encoded is not None and not isinstance(encoded, Encoded):
            raise TypeError(
                f"encoded must be an Encoded (model.encode(batch)), got {type(encoded).__name__}"
            )
        _check_positive_int("chunk", chunk)
        if num_modes is None:
            return self.cfg.num_modes
        return _check_positive_int(
            "num_modes", num_modes, f" or None (the model's {self.cfg.num_modes})"
        )

    def _check_condition(
        self, batch: SceneBatch, enc: Encoded, condition: tuple[torch.Tensor, torch.Tensor] | None
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Validate a ``(final_lane (B, N), a2a (B, N, N))`` condition; ``ValueError`` if bad.

        ``None`` and ``(None, None)`` are no condition; one ``None`` leaves all its factors
        free. Agents absent at the current frame have no factors: their entries must be
        ``-1`` (free) or what a :class:`~ctt_rl.model.types.Prediction` holds for them
        (``final_lane`` null ``M``, ``a2a`` ``S``, so a predicted mode can be fed back),
        and are returned as ``-1``: they change no output.
        """
        if _no_condition(condition):
            return None
        b, n = enc.valid_now.shape
        m = batch.num_lanes
        if not isinstance(condition, (tuple, list)) or len(condition) != 2:
            raise ValueError("condition must be a pair (final_lane (B, N), a2a (B, N, N))")
        dev = enc.x_l.device
        free = (torch.full((b, n), -1, device=dev), torch.full((b, n, n), -1, device=dev))
        raw = [
            f if x is None else torch.as_tensor(x, device=dev)
            for x, f in zip(condition, free, strict=True)
        ]
        for name, x in zip(("final_lane", "a2a"), raw, strict=True):
            if x.is_floating_point() and not torch.equal(x, x.round()):
                raise ValueError(f"condition {name} must hold integers, got {x.dtype} fractions")
        fl, hh = (x.long() for x in raw)
        if fl.shape != (b, n) or hh.shape != (b, n, n):
            raise ValueError(
                f"condition must be (final_lane ({b}, {n}), a2a ({b}, {n}, {n})), got "
                f"{tuple(fl.shape)}, {tuple(hh.shape)}"
            )
        if ((fl < -1) | (fl > m)).any():
            raise ValueError(
                f"condition final_lane values must be -1 (free) or a lane index in [0, {m}] "
                f"({m} = null), got {sorted(set(fl[(fl < -1) | (fl > m)].tolist()))}"
            )
        if ((hh < -1) | (hh > len(Homotopy) - 1)).any():
            raise ValueError(
                "condition a2a values must be -1 (free) or a Homotopy class 0..2 (S, CW, CCW), "
                f"got {sorted(set(hh[(hh < -1) | (hh > 2)].tolist()))}"
            )
        # absent agents have no factors: a Prediction's null lane / S for them mean free
        gone = ~enc.valid_now
        fl = fl.masked_fill(gone & (fl == m), -1)
        hh = hh.masked_fill((gone[:, :, None] | gone[:, None, :]) & (hh == Homotopy.S), -1)
        absent = ((fl >= 0) | (hh >= 0).any(-1) | (hh >= 0).any(-2)) & gone
        if absent.any():
            bi, ai = (int(i) for i in absent.nonzero()[0])
            raise ValueError(
                f"condition fixes a factor of agent {ai} of scene {bi}, which is not present "
                f"at the current frame; pass -1 (free) for it (or the null lane {m} as "
                "final_lane and S in its a2a row and column, as a Prediction holds)"
            )
        lane_ok = F.pad(batch.lane_valid, (0, 1), value=True).gather(1, fl.clamp_min(0))
        if ((fl >= 0) & ~lane_ok).any():
            bi, ai = (int(i) for i in ((fl >= 0) & ~lane_ok).nonzero()[0])
            raise ValueError(
                f"condition final_lane of agent {ai} of scene {bi} names lane {int(fl[bi, ai])}, "
                "a padded (invalid) lane"
            )
        if not torch.equal(hh, hh.transpose(1, 2)):
            raise ValueError("condition a2a must be symmetric (a2a[b, i, j] == a2a[b, j, i])")
        diag = hh.diagonal(dim1=1, dim2=2)
        if ((diag != -1) & (diag != Homotopy.S)).any():
            raise ValueError("condition a2a diagonal must be -1 or S (an agent with itself)")
        return fl, hh

    @torch.no_grad()
    def propose(
        self,
        batch: SceneBatch,
        num_modes: int | None = None,
        condition: tuple[torch.Tensor, torch.Tensor] | None = None,
        encoded: Encoded | None = None,
        ranking: str = "scorer",
    ) -> Proposal:
        """The ``K`` ranked candidate scene modes of :meth:`predict`, without decoding them.

        A caller that executes one mode per scene (the environment's traffic) draws it
        from ``log_prob`` and decodes only that one (:meth:`Proposal.pick`,
        :meth:`decode`): the decoder treats every mode on its own, so those
        trajectories equal :meth:`predict`'s for the same mode, at ``1 / K`` of the
        decoding cost.

        Args:
            batch: the scenes.
            num_modes: ``K`` (default ``cfg.num_modes``).
            condition: as in :meth:`predict`.
            encoded: ``self.encode(batch)`` when the caller already has it.
            ranking: one of :data:`RANKINGS`.

        Returns:
            :class:`Proposal`.

        Raises:
            TypeError: ``batch`` is not a :class:`~ctt_rl.scene.SceneBatch` (collate a
                single :class:`~ctt_rl.scene.Scene`), or ``num_modes`` is not an integer.
            ValueError: ``num_modes < 1``, a bad ``condition``, an unknown ``ranking``,
                or the no-mode baseline (its latent codes are not scene modes until
                decoded).
        """
        k = self._check_call(batch, num_modes, encoded=encoded)
        if ranking not in RANKINGS:
            raise ValueError(f"ranking must be one of {RANKINGS}, got {ranking!r}")
        if not self.cfg.mode_supervision:
            raise ValueError("the no-mode baseline has no scene modes to propose; use predict")
        enc = self.encode(batch) if encoded is None else encoded
        cond = self._check_condition(batch, enc, condition)
        cand = self.sample_modes(batch, enc, k, condition=cond)
        if ranking == "scorer":
            g = self.score_modes(batch, enc, cand)
        else:
            g = cand.marginal_logp.masked_fill(~cand.valid, NEG)
        logp = g.log_softmax(-1).masked_fill(~cand.valid, -math.inf)
        return Proposal(cand.final_lane, cand.a2a, logp, cand.valid, enc)

    @torch.no_grad()
    def predict(
        self,
        batch: SceneBatch,
        num_modes: int | None = None,
        condition: tuple[torch.Tensor, torch.Tensor] | None = None,
        autoregressive: bool = False,
        chunk: int = 10,
        encoded: Encoded | None = None,
        ranking: str = "scorer",
    ) -> Prediction:
        """``K`` scene modes, their probabilities and everyone's decoded futures.

        Deterministic: the sampler enumerates, it does not draw.

        Args:
            batch: scenes (as built by :mod:`ctt_rl.data`).
            num_modes: ``K >= 1`` (``None``: ``cfg.num_modes``).
            condition: ``(final_lane (B, N), a2a (B, N, N))`` int64 with ``-1`` for free
                factors (:meth:`ctt_rl.language.ModeConstraints.to_factors` builds it);
                every returned mode honours the fixed ones. ``None`` or ``(None, None)``:
                unconditioned; one ``None`` element leaves all its factors free. Agents
                absent at the current frame take ``-1`` or the values a Prediction gives
                them (null lane ``M``, ``S``), so ``(p.final_lane[:, k], p.a2a[:, k])``
                of a prediction ``p`` is a valid condition.
            autoregressive: use the autoregressive decoder.
            chunk: modes decoded at once (memory), ``>= 1``.
            encoded: ``self.encode(batch)`` when the caller already has it (the
                environment encodes once per decision for the observation and reuses it).
            ranking: one of :data:`RANKINGS`, what ``log_prob`` (and so ``ml_index``)
                comes from; the candidates and their decodes do not depend on it.

        Returns:
            :class:`~ctt_rl.model.types.Prediction`.

        Raises:
            TypeError: ``batch`` is not a :class:`~ctt_rl.scene.SceneBatch` (collate a
                single :class:`~ctt_rl.scene.Scene`), or ``num_modes`` / ``chunk`` is not
                an integer.
            ValueError: ``num_modes`` or ``chunk`` below 1, a bad ``condition``, an
                unknown ``ranking``, ``"marginal"`` for the no-mode baseline (it has no
                factor marginals of its own), or a condition for it.
        """
        k = self._check_call(batch, num_modes, chunk, encoded)
        if self.cfg.mode_supervision:
            prop = self.propose(batch, k, condition, encoded=encoded, ranking=ranking)
            enc = prop.enc
            parts = [
                self.decode(
                    batch,
                    enc,
                    prop.final_lane[:, i : i + chunk],
                    prop.a2a[:, i : i + chunk],
                    autoregressive=autoregressive,
                )
                for i in range(0, prop.final_lane.shape[1], chunk)
            ]
            dec = {key: torch.cat([p[key] for p in parts], 1) for key in parts[0]}
            return Prediction(
                final_lane=prop.final_lane,
                a2a=prop.a2a,
                log_prob=prop.log_prob,
                mode_valid=prop.mode_valid,
                xy=dec["xy"],
                heading=dec["heading"],
                speed=dec["speed"],
                a2l_marginal=enc.a2l_logits.softmax(-1),
                a2a_marginal=enc.a2a_logits.softmax(-1),
            )
        if ranking not in RANKINGS:
            raise ValueError(f"ranking must be one of {RANKINGS}, got {ranking!r}")
        enc = self.encode(batch) if encoded is None else encoded
        b = enc.valid_now.shape[0]
        if not _no_condition(condition):
            raise ValueError("the no-mode baseline cannot be conditioned on scene modes")
        if ranking != "scorer":
            raise ValueError("the no-mode baseline ranks its codes by its own head only")
        k = min(k, self.cfg.num_modes)
        lat = self.latent[None, :k].expand(b, -1, -1)
        dec = self.decode(batch, enc, None, None, latent=lat, autoregressive=autoregressive)
        logits = self.latent_head(masked_mean(enc.x_a[:, :, -1], enc.valid_now, 1))[:, :k]
        from ctt_rl.modes import relabel

        modes = relabel(batch, dec["xy"], dec["heading"], dec["speed"])
        m = batch.num_lanes
        prob = logits.softmax(-1)
        a2l_m = (F.one_hot(modes.final_lane, m + 1).float() * prob[..., None, None]).sum(1)
        a2a_m = (F.one_hot(modes.a2a, 3).float() * prob[..., None, None, None]).sum(1)
        return Prediction(
            final_lane=modes.final_lane,
            a2a=modes.a2a,
            log_prob=logits.log_softmax(-1),
            mode_valid=torch.ones(b, k, dtype=torch.bool, device=logits.device),
            xy=dec["xy"],
            heading=dec["heading"],
            speed=dec["speed"],
            a2l_marginal=a2l_m,
            a2a_marginal=a2a_m,
        )


def _no_condition(condition: Any) -> bool:
    """``condition`` is ``None`` or ``(None, None)`` (no factor fixed)."""
    if condition is None:
        return True
    pair = isinstance(condition, (tuple, list)) and len(condition) == 2
    return pair and condition[0] is None and condition[1] is None


def _check_positive_int(name: str, value: Any, alt: str = "") -> int:
    """``value`` as an int ``>= 1``; ``TypeError`` for a non-integer, ``ValueError`` below 1."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an int >= 1{alt}, got {value!r}")
    if value < 1:
        raise ValueError(f"{name} must be >= 1{alt}, got {value}")
    return int(value)


def _append_null(lane_logit: torch.Tensor) -> torch.Tensor:
    """Append the fixed null logit 0 to ``(..., M)`` lane logits (also for ``M = 0``)."""
    # not zeros_like(lane_logit[..., :1]): that slice is empty when there are no lanes
    return torch.cat([lane_logit, lane_logit.new_zeros(*lane_logit.shape[:-1], 1)], -1)


def _masked_ce(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean cross-entropy over the masked entries (0 when there are none)."""
    ce = F.cross_entropy(logits.flatten(0, -2), target.flatten(), reduction="none")
    m = mask.flatten().to(ce.dtype)
    return (ce * m).sum() / m.sum().clamp_min(1)

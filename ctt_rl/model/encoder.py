"""The CTT encoder (DESIGN §3): relative features, factorised attention and GNN updates.

Agent tokens ``(B, N, Th, D)`` and lane tokens ``(B, M, D)`` carry no global coordinate;
the scene's poses enter only through the a2a, a2l and l2l edges. Each encoder block runs
attention over time, agents, lanes, agent→lane and lane→agent, then the GNN edge and node
updates. The model classes combine :class:`Encoder` by inheritance, so its layers are
attributes of the model itself (``agent_in``, ``blocks``, ...), the parameter names of
every checkpoint.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import torch
from torch import nn

from ctt_rl.model.config import CTTConfig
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
from ctt_rl.scene import SceneBatch

__all__ = ["NEG", "Encoded", "Encoder", "Rows", "append_null"]

NEG = -1e9
"""The logit of an impossible choice (padded lanes, invalid candidates)."""


@dataclass
class Encoded:
    """Encoder outputs of a batch (``Th`` history frames).

    Attributes:
        x_a: ``(B, N, Th, D)`` agent tokens.
        x_l: ``(B, M, D)`` lane tokens.
        e_aa: ``(B, Th, N, N, E)`` a2a edges; ``m_aa`` their mask.
        e_al: ``(B, Th, N, M, E)`` a2l edges (zero in the rows of invalid agent
            frames, which the encoder skips; ``(B, 1, N, M, E)``, the current frame
            only, with ``cfg.a2l_history=False``); ``m_al`` their mask.
        valid_now: ``(B, N)`` agents valid at the current frame.
        a2l_logits: ``(B, N, M + 1)`` marginal final-lane logits (null last, fixed 0;
            uniform in the no-mode baseline).
        a2a_logits: ``(B, N, N, 3)`` symmetric marginal homotopy logits (uniform in the
            no-mode baseline).
        pooled_al: ``(B, N, M, 2E)``; pooled_aa: ``(B, N, N, 2E)`` time-pooled edges
            (mean over the valid frames, then the current frame's edge).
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


def append_null(lane_logit: torch.Tensor) -> torch.Tensor:
    """Append the fixed null logit 0 to ``(..., M)`` lane logits: ``(..., M + 1)``.

    Also for ``M = 0`` (the result is then ``(..., 1)``, the null lane only).
    """
    # not zeros_like(lane_logit[..., :1]): that slice is empty when there are no lanes
    return torch.cat([lane_logit, lane_logit.new_zeros(*lane_logit.shape[:-1], 1)], -1)


class Rows:
    """The valid (scene, history frame, agent) rows of ``(B, Th, N, ...)`` tensors.

    Packing keeps the valid rows only (``R`` of them, in flattened ``B, Th, N`` order).

    Args:
        valid: ``(B, Th, N)`` bool.

    Attributes:
        index: ``(R,)`` int64 flat index of each valid row into ``B * Th * N``.
        scene: ``(R,)`` its scene; frame: ``(R,)`` its history frame.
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

        With ``frame`` only that history frame (negative counts from the end):
        ``(B, N, ...)``.

        Raises:
            IndexError: ``frame`` outside ``[-Th, Th)``.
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
        valid (scene, history frame, agent) of ``masks["rows"]`` (:class:`Rows`), so the
        per-edge work of the A→L update and pooling skips the padded agent slots and
        frames. Those rows cannot reach a valid output (every attention over agents or
        frames masks them), so packing changes no output of a valid row, bit for bit.
        With ``cfg.a2l_history=False`` the rows and ``masks["al"]`` cover the current
        frame only, and the A→L attention, edge update and pooling run there only.
        """
        x_a, x_l, e_aa, e_al, e_ll = enc["x_a"], enc["x_l"], enc["e_aa"], enc["e_al"], enc["e_ll"]
        rows: Rows = masks["rows"]
        x_a = self.t_att(x_a, x_a, masks["tt"])  # (B, N, Th, D) over time
        xt = x_a.transpose(1, 2)  # (B, Th, N, D)
        xt = self.aa_att(xt, xt, masks["aa"], e_aa)
        x_l = self.ll_att(x_l, x_l, masks["ll"], e_ll)
        # agent-lane edges on every history frame, or on the current one only (Th_al = 1)
        history = masks["al"].shape[1] == xt.shape[1]
        e_al_t = rows.unpack(e_al)  # (B, Th_al, N, M, E)
        if history:
            xt = self.al_att(xt, x_l[:, None], masks["al"], e_al_t)
        else:
            now_x = self.al_att(xt[:, -1:], x_l[:, None], masks["al"], e_al_t)
            xt = torch.cat([xt[:, :-1], now_x], 1)
        now = rows.unpack(e_al, frame=-1)  # (B, N, M, E)
        x_l = self.la_att(x_l, xt[:, -1], masks["al"][:, -1].transpose(1, 2), now.transpose(1, 2))
        if self.aa_upd is not None:
            e_aa = self.aa_upd(xt, xt, e_aa)
        xs = xt if history else xt[:, -1:]  # (B, Th_al, N, D)
        x_r = rows.pack(xs)  # (R, D)
        l_r = x_l[rows.scene]  # (R, M, D), each row's scene's lanes
        e_al = self.al_upd(x_r[:, None], l_r, e_al[:, None])[:, 0]
        x_r = self.al_pool(x_r, e_al, rows.pack(masks["al"]))
        if history:
            xt = rows.scatter(xt, x_r)
        else:
            xt = torch.cat([xt[:, :-1], rows.scatter(xs, x_r)], 1)
        return {"x_a": xt.transpose(1, 2), "x_l": x_l, "e_aa": e_aa, "e_al": e_al, "e_ll": e_ll}


class Encoder(nn.Module, abc.ABC):
    """The encoder part of a CTT model (combined by inheritance, see the module).

    The model sets ``cfg``, ``lane_points``, ``num_hist``, ``num_fut`` and ``dt`` and
    calls :meth:`_init_encoder`; it provides ``_marginal_logits`` (its marginal heads).
    """

    cfg: CTTConfig
    lane_points: int
    num_hist: int
    num_fut: int
    dt: float

    def _init_encoder(self, update_last_aa: bool = True) -> None:
        """Create the input embeddings and the encoder blocks.

        Args:
            update_last_aa: give the last block an a2a edge update (the no-mode baseline
                reads no a2a edge after the encoder, so its last block has none).
        """
        cfg = self.cfg
        d, e = cfg.d_model, cfg.d_edge
        self.agent_in = MLP(AGENT_FEATURES, d)
        self.lane_in = MLP(lane_feature_size(self.lane_points), d)
        self.hist_time = nn.Parameter(torch.randn(self.num_hist, d) * 0.02)
        self.aa_in = MLP(A2A_FEATURES, e)
        self.al_in = MLP(A2L_FEATURES, e)
        self.ll_in = MLP(L2L_FEATURES, e)
        self.blocks = nn.ModuleList(
            [
                _Block(cfg, update_aa=update_last_aa or i < cfg.enc_blocks - 1)
                for i in range(cfg.enc_blocks)
            ]
        )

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
        """Run the encoder and the marginal heads.

        Raises:
            ValueError: the batch does not match the model's data settings.
        """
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
        t0 = 0 if self.cfg.a2l_history else th - 1  # the frames with agent-lane edges
        e_al, m_al = a2l_edges(
            batch.agent_xy[..., t0:th, :],
            batch.agent_heading[..., t0:th],
            valid_h[..., t0:],
            batch.lane_xy,
            batch.lane_valid,
        )
        e_ll, m_ll = l2l_edges(batch)
        tt = valid_h[..., :, None] & valid_h[..., None, :]
        rows = Rows(valid_h[..., t0:].transpose(1, 2))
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

    @abc.abstractmethod
    def _marginal_logits(
        self,
        batch: SceneBatch,
        x_now: torch.Tensor,
        x_l: torch.Tensor,
        pooled_al: torch.Tensor,
        pooled_aa: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, N, M + 1)`` a2l and ``(B, N, N, 3)`` a2a logits (each model's own)."""

"""Building blocks: MLPs, edge-augmented attention, GNN edge update, attention pooling."""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["MLP", "EdgeAttention", "EdgeUpdate", "AttnPool", "masked_mean"]


class MLP(nn.Sequential):
    """``Linear -> LayerNorm -> ReLU -> Linear`` (two layers)."""

    def __init__(self, d_in: int, d_out: int, d_hidden: int | None = None):
        d_hidden = d_hidden or max(d_in, d_out)
        super().__init__(
            nn.Linear(d_in, d_hidden), nn.LayerNorm(d_hidden), nn.ReLU(), nn.Linear(d_hidden, d_out)
        )


def masked_mean(x: torch.Tensor, mask: torch.Tensor, dim: int) -> torch.Tensor:
    """Mean of ``x`` over ``dim`` where ``mask`` (broadcast on the last dim of ``x``)."""
    m = mask[..., None].to(x.dtype)
    return (x * m).sum(dim) / m.sum(dim).clamp_min(1.0)


def _softmax(logits: torch.Tensor, mask: torch.Tensor, dim: int) -> torch.Tensor:
    """Softmax over ``dim`` where ``mask``; rows without any valid entry give zeros."""
    logits = logits.masked_fill(~mask, -1e9)
    w = torch.softmax(logits, dim)
    return w * mask.any(dim, keepdim=True).to(w.dtype) * mask.to(w.dtype)


class EdgeAttention(nn.Module):
    """Multi-head attention with edge-augmented keys and values.

    ``q_i = W_q x_i``, ``k_ij = W_k [x_j ; e_ij]``, ``v_ij = W_v [x_j ; e_ij]`` (the
    neighbour's token ``x_j``, as the paper writes it), then a residual update and a
    feed-forward block, both pre-norm.

    Args:
        d: token width.
        d_edge: edge width (0 for plain attention).
        heads: attention heads.
        dropout: feed-forward dropout.
    """

    def __init__(self, d: int, d_edge: int, heads: int, dropout: float = 0.0):
        super().__init__()
        self.h, self.dh = heads, d // heads
        self.norm_q, self.norm_k = nn.LayerNorm(d), nn.LayerNorm(d)
        self.q = nn.Linear(d, d)
        self.kv_x = nn.Linear(d, 2 * d)
        self.kv_e = nn.Linear(d_edge, 2 * d, bias=False) if d_edge else None
        self.out = nn.Linear(d, d)
        self.ff = nn.Sequential(
            nn.LayerNorm(d),
            nn.Linear(d, 2 * d),
            nn.ReLU(),
            nn.Dropout(dropout),
            nn.Linear(2 * d, d),
        )

    def forward(
        self,
        x: torch.Tensor,
        ctx: torch.Tensor,
        mask: torch.Tensor,
        edge: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Update queries ``x`` from neighbours ``ctx``.

        The edge part of keys and values is never materialised per edge and head:
        ``q_i . W_k^e e_ij = (W_k^e^T q_i) . e_ij`` and
        ``sum_j w_ij W_v^e e_ij = W_v^e (sum_j w_ij e_ij)``, which equal the
        concatenated form exactly at a fraction of the memory traffic.

        Args:
            x: ``(..., Q, d)`` query tokens.
            ctx: ``(..., K, d)`` neighbour tokens (leading dims broadcast with ``x``).
            mask: ``(..., Q, K)`` bool, which neighbours each query sees.
            edge: ``(..., Q, K, d_edge)`` edge tokens (``e_ij``: ``j`` seen from ``i``).

        Returns:
            ``(..., Q, d)`` updated queries.
        """
        scale = 1.0 / math.sqrt(self.dh)
        q = self.q(self.norm_q(x)).unflatten(-1, (self.h, self.dh)) * scale  # (..., Q, H, dh)
        k_x, v_x = self.kv_x(self.norm_k(ctx)).unflatten(-1, (2, self.h, self.dh)).unbind(-3)
        logits = torch.einsum("...qhd,...khd->...qkh", q, k_x)
        use_edge = edge is not None and self.kv_e is not None
        if use_edge:
            w_k, w_v = self.kv_e.weight.unflatten(0, (2, self.h, self.dh)).unbind(0)  # (H, dh, E)
            q_e = torch.einsum("...qhd,hde->...qhe", q, w_k)
            logits = logits + torch.einsum("...qhe,...qke->...qkh", q_e, edge)
        w = _softmax(logits, mask[..., None], dim=-2)  # (..., Q, K, H)
        att = torch.einsum("...qkh,...khd->...qhd", w, v_x)
        if use_edge:
            agg = torch.einsum("...qkh,...qke->...qhe", w, edge)
            att = att + torch.einsum("...qhe,hde->...qhd", agg, w_v)
        x = x + self.out(att.flatten(-2))
        return x + self.ff(x)


class EdgeUpdate(nn.Module):
    """GNN edge update ``e_ij += MLP[x_i, x_j, e_ij]``.

    The MLP's first (linear) layer is applied to ``x_i``, ``x_j`` and ``e_ij`` separately
    and summed, which equals a linear layer on the concatenation without building the
    ``(Q, K, 2d + e)`` tensor.
    """

    def __init__(self, d: int, d_edge: int, hidden: int | None = None):
        super().__init__()
        hidden = hidden or 2 * d_edge
        self.norm = nn.LayerNorm(d_edge)
        self.w_i = nn.Linear(d, hidden)
        self.w_j = nn.Linear(d, hidden, bias=False)
        self.w_e = nn.Linear(d_edge, hidden, bias=False)
        self.rest = nn.Sequential(nn.LayerNorm(hidden), nn.ReLU(), nn.Linear(hidden, d_edge))

    def forward(self, xi: torch.Tensor, xj: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        """Args: ``xi (..., Q, d)``, ``xj (..., K, d)``, ``e (..., Q, K, d_edge)``."""
        h = self.w_i(xi)[..., :, None, :] + self.w_j(xj)[..., None, :, :] + self.w_e(self.norm(e))
        return e + self.rest(h)


class AttnPool(nn.Module):
    """GNN node update ``x_i += AttnPool_j MLP[x_i, e_ij]`` with a learned query per head.

    As in :class:`EdgeUpdate`, the value MLP's first layer is split over ``x_i`` and
    ``e_ij``.
    """

    def __init__(self, d: int, d_edge: int, heads: int):
        super().__init__()
        self.h, self.dh = heads, d // heads
        self.norm = nn.LayerNorm(d)
        self.v_x = nn.Linear(d, d)
        self.v_e = nn.Linear(d_edge, d, bias=False)
        self.v_rest = nn.Sequential(nn.LayerNorm(d), nn.ReLU(), nn.Linear(d, d))
        self.query = nn.Parameter(torch.randn(heads, self.dh) / math.sqrt(self.dh))
        self.key = nn.Linear(d, d)
        self.out = nn.Linear(d, d)

    def forward(self, x: torch.Tensor, e: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Args: ``x (..., Q, d)``, ``e (..., Q, K, d_edge)``, ``mask (..., Q, K)``."""
        val = self.v_rest(self.v_x(self.norm(x))[..., None, :] + self.v_e(e))
        keys = self.key(val).unflatten(-1, (self.h, self.dh))  # (..., Q, K, H, dh)
        logits = (keys * self.query).sum(-1) / math.sqrt(self.dh)
        w = _softmax(logits, mask[..., None], dim=-2)
        pooled = (w[..., None] * val.unflatten(-1, (self.h, self.dh))).sum(-3).flatten(-2)
        return x + self.out(pooled)

"""Tests of the building blocks (ctt_rl.model.layers) against their textbook forms."""

from __future__ import annotations

import math

import torch
from torch.nn import functional as F

from ctt_rl.model.layers import MLP, AttnPool, EdgeAttention, EdgeUpdate, masked_mean

D, E, H = 8, 4, 2


def test_mlp_shapes():
    mlp = MLP(5, 3)
    assert mlp(torch.randn(2, 7, 5)).shape == (2, 7, 3)
    assert mlp[0].out_features == 5 and MLP(5, 3, 11)[0].out_features == 11


def test_masked_mean_known_values():
    x = torch.tensor([[1.0, 2.0, 3.0, 10.0]])[..., None]
    mask = torch.tensor([[True, True, True, False]])
    assert masked_mean(x, mask, 1).tolist() == [[2.0]]
    assert masked_mean(x, torch.zeros_like(mask), 1).tolist() == [[0.0]]  # nothing: 0


def reference_attention(att: EdgeAttention, x, ctx, mask, edge) -> torch.Tensor:
    """Keys and values on the concatenation ``[x_j ; e_ij]``, per edge (the paper's form)."""
    d = x.shape[-1]
    q = att.q(att.norm_q(x)).unflatten(-1, (H, d // H))  # (Q, H, dh)
    kv = att.kv_x(att.norm_k(ctx))[None] + edge @ att.kv_e.weight.T  # (Q, K, 2d)
    k, v = kv.unflatten(-1, (2, H, d // H)).unbind(-3)  # (Q, K, H, dh)
    logits = torch.einsum("qhd,qkhd->qkh", q, k) / math.sqrt(d // H)
    w = logits.masked_fill(~mask[..., None], -math.inf).softmax(1).nan_to_num()
    out = x + att.out(torch.einsum("qkh,qkhd->qhd", w, v).flatten(-2))
    return out + att.ff(out)


def test_edge_attention_equals_the_concatenated_form():
    torch.manual_seed(0)
    att = EdgeAttention(D, E, H)
    x, ctx, edge = torch.randn(3, D), torch.randn(5, D), torch.randn(3, 5, E)
    mask = torch.rand(3, 5) > 0.3
    mask[2] = False  # a query that sees nothing: its attention term is zero
    got = att(x, ctx, mask, edge)
    torch.testing.assert_close(got, reference_attention(att, x, ctx, mask, edge))
    x2 = x[2:] + att.out.bias
    torch.testing.assert_close(got[2], (x2 + att.ff(x2))[0])


def test_edge_attention_ignores_masked_neighbours_and_their_order():
    torch.manual_seed(1)
    att = EdgeAttention(D, E, H)
    x, ctx, edge = torch.randn(2, 4, D), torch.randn(2, 6, D), torch.randn(2, 4, 6, E)
    mask = torch.ones(2, 4, 6, dtype=torch.bool)
    mask[..., 4:] = False
    base = att(x, ctx, mask, edge)
    ctx2, edge2 = ctx.clone(), edge.clone()
    ctx2[:, 4:] = 1e3
    edge2[:, :, 4:] = -1e3
    torch.testing.assert_close(att(x, ctx2, mask, edge2), base)
    perm = torch.tensor([3, 0, 5, 1, 4, 2])  # neighbours reordered with their edges
    torch.testing.assert_close(att(x, ctx[:, perm], mask[..., perm], edge[..., perm, :]), base)
    qp = torch.tensor([2, 0, 3, 1])  # queries reordered: outputs reordered
    torch.testing.assert_close(att(x[:, qp], ctx, mask[:, qp], edge[:, qp]), base[:, qp])


def test_edge_update_equals_a_linear_layer_on_the_concatenation():
    torch.manual_seed(2)
    upd = EdgeUpdate(D, E)
    xi, xj, e = torch.randn(3, D), torch.randn(5, D), torch.randn(3, 5, E)
    w = torch.cat([upd.w_i.weight, upd.w_j.weight, upd.w_e.weight], 1)
    cat = torch.cat([xi[:, None].expand(-1, 5, -1), xj[None].expand(3, -1, -1), upd.norm(e)], -1)
    want = e + upd.rest(F.linear(cat, w, upd.w_i.bias))
    torch.testing.assert_close(upd(xi, xj, e), want)


def test_attn_pool_ignores_masked_edges_and_their_order():
    torch.manual_seed(3)
    pool = AttnPool(D, E, H)
    x, e = torch.randn(3, D), torch.randn(3, 6, E)
    mask = torch.ones(3, 6, dtype=torch.bool)
    mask[:, 4:] = False
    mask[2] = False  # nothing to pool: x + out(0)
    base = pool(x, e, mask)
    e2 = e.clone()
    e2[:, 4:] = 1e3
    torch.testing.assert_close(pool(x, e2, mask), base)
    perm = torch.tensor([5, 2, 0, 4, 1, 3])
    torch.testing.assert_close(pool(x, e[:, perm], mask[:, perm]), base)
    torch.testing.assert_close(base[2], x[2] + pool.out.bias)
    assert base.shape == x.shape

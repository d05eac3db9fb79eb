"""Tests of the CTT encoder (ctt_rl.model.encoder): shapes, masks, packing, invariance."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from ctt_cases import TINY, build, scene_four, scene_two
from helpers import DT, NUM_FUT, NUM_HIST, rigid

from ctt_rl.model.ctt import build_model
from ctt_rl.model.encoder import NEG, Rows, append_null
from ctt_rl.scene import collate


def test_encode_shapes(highway_batch):
    b = highway_batch
    model = build(batch=b).eval()
    cfg = model.cfg
    bs, n, m, th = b.batch_size, b.num_agents, b.num_lanes, b.num_hist
    enc = model.encode(b)
    assert enc.x_a.shape == (bs, n, th, cfg.d_model)
    assert enc.x_l.shape == (bs, m, cfg.d_model)
    assert enc.e_aa.shape == (bs, th, n, n, cfg.d_edge) and enc.m_aa.shape == (bs, th, n, n)
    assert enc.e_al.shape == (bs, th, n, m, cfg.d_edge) and enc.m_al.shape == (bs, th, n, m)
    assert enc.a2l_logits.shape == (bs, n, m + 1)
    assert enc.a2a_logits.shape == (bs, n, n, 3)
    assert enc.pooled_al.shape == (bs, n, m, 2 * cfg.d_edge)
    assert enc.pooled_aa.shape == (bs, n, n, 2 * cfg.d_edge)
    assert torch.equal(enc.valid_now, b.agent_valid[:, :, b.current])
    assert (enc.a2l_logits[..., -1] == 0).all()  # the fixed null logit
    padded = ~b.lane_valid[:, None].expand(-1, n, -1)
    assert padded.any() and (enc.a2l_logits[..., :m][padded] < -1e8).all()
    assert torch.isfinite(enc.x_a).all() and torch.isfinite(enc.a2a_logits).all()


def test_encoded_edges_are_zero_where_masked(highway_batch):
    enc = build(batch=highway_batch).eval().encode(highway_batch)
    # the packed a2l edges are unpacked with zeros in the rows of invalid agent frames
    invalid = ~highway_batch.agent_valid[..., : highway_batch.num_hist].transpose(1, 2)
    assert invalid.any() and (enc.e_al[invalid] == 0).all()


def test_a2a_logits_are_symmetric(model, batch):
    enc = model.encode(batch)
    assert torch.equal(enc.a2a_logits, enc.a2a_logits.transpose(1, 2))


def test_padded_agents_and_frames_reach_no_valid_output(highway_batch):
    # The encoder works on the valid (scene, frame, agent) rows only; what a padded row
    # holds must not matter: garbage in every invalid history entry (padded agent slots,
    # and an agent present now but missing at the first frames) changes no output of
    # the agents present now. Both calls run the same computation on the same shapes
    # (the features zero every invalid entry), so the outputs are equal bit for bit.
    model = build(batch=highway_batch).eval()
    valid = highway_batch.agent_valid.clone()
    now = valid[:, :, highway_batch.current]
    n_late = int(now[0].nonzero()[-1])
    valid[0, n_late, :2] = False  # missing at the first two history frames
    assert (~valid[..., : highway_batch.num_hist] & now[..., None]).any()
    assert (~now).any()
    clean = dataclasses.replace(highway_batch, agent_valid=valid)
    g = torch.Generator().manual_seed(0)
    bad = ~valid
    garbage = dataclasses.replace(
        clean,
        agent_xy=torch.where(
            bad[..., None], torch.randn(valid.shape + (2,), generator=g) * 50, clean.agent_xy
        ),
        agent_heading=torch.where(
            bad, torch.randn(valid.shape, generator=g) * 3, clean.agent_heading
        ),
        agent_speed=torch.where(bad, torch.rand(valid.shape, generator=g) * 30, clean.agent_speed),
    )
    with torch.no_grad():
        p, q = model.predict(clean), model.predict(garbage)
    assert torch.equal(p.log_prob, q.log_prob)
    assert torch.equal(p.final_lane.transpose(1, 2)[now], q.final_lane.transpose(1, 2)[now])
    pair = now[:, :, None] & now[:, None, :]
    assert torch.equal(p.a2a.permute(0, 2, 3, 1)[pair], q.a2a.permute(0, 2, 3, 1)[pair])
    for f in ("xy", "heading", "speed"):
        assert torch.equal(
            getattr(p, f).transpose(1, 2)[now], getattr(q, f).transpose(1, 2)[now]
        ), f
    assert torch.equal(p.a2l_marginal[now], q.a2l_marginal[now])


ANGLES_SHIFTS = [(0.7, (300.0, -450.0)), (-2.5, (150.0, 900.0))]


@pytest.mark.parametrize(("angle", "shift"), ANGLES_SHIFTS)
def test_encoding_is_invariant_to_a_rigid_motion(model, batch, angle, shift):
    # tokens and marginals see relative poses only; the rotated inputs round differently
    # in float32, hence the tolerance
    moved = collate([rigid(s, angle, shift) for s in (scene_four(), scene_two())])
    a, b = model.encode(batch), model.encode(moved)
    now = batch.agent_valid[:, :, batch.current]
    torch.testing.assert_close(a.x_a[now], b.x_a[now], atol=1e-4, rtol=0)
    torch.testing.assert_close(a.x_l, b.x_l, atol=1e-4, rtol=0)
    torch.testing.assert_close(a.a2l_logits, b.a2l_logits, atol=1e-4, rtol=0)
    torch.testing.assert_close(a.a2a_logits, b.a2a_logits, atol=1e-4, rtol=0)


def test_batch_settings_are_checked():
    b = collate([scene_two()])
    wrong = build_model(TINY, lane_points=20, num_hist=NUM_HIST, num_fut=NUM_FUT + 1, dt=DT)
    with pytest.raises(ValueError, match="built for"):
        wrong.encode(b)
    with pytest.raises(ValueError, match="built for"):
        wrong.predict(b)


def test_append_null_adds_a_zero_logit_also_without_lanes():
    x = torch.tensor([[1.0, NEG, -2.0]])
    assert append_null(x).tolist() == [[1.0, NEG, -2.0, 0.0]]
    empty = torch.zeros(2, 3, 0)
    assert torch.equal(append_null(empty), torch.zeros(2, 3, 1))
    # the null lane's probability is 1 / (1 + sum exp(lane logits))
    p = append_null(torch.zeros(1, 3)).softmax(-1)
    assert math.isclose(float(p[0, -1]), 0.25, rel_tol=1e-6)


def test_rows_pack_unpack_scatter():
    valid = torch.tensor([[[1, 0, 1], [0, 0, 1]], [[0, 1, 0], [1, 1, 1]]], dtype=torch.bool)
    rows = Rows(valid)  # (B=2, Th=2, N=3)
    x = torch.arange(12.0).view(2, 2, 3, 1) + 1
    packed = rows.pack(x)
    assert packed[:, 0].tolist() == [1, 3, 6, 8, 10, 11, 12]
    assert rows.scene.tolist() == [0, 0, 0, 1, 1, 1, 1]
    assert rows.frame.tolist() == [0, 0, 1, 0, 1, 1, 1]
    assert torch.equal(rows.unpack(packed), torch.where(valid[..., None], x, 0))
    assert torch.equal(
        rows.unpack(packed, frame=-1), torch.where(valid[:, -1, :, None], x[:, -1], 0)
    )
    assert torch.equal(rows.scatter(torch.zeros_like(x), packed), rows.unpack(packed))
    assert torch.equal(rows.scatter(x, -packed), torch.where(valid[..., None], -x, x))
    with pytest.raises(IndexError, match="out of range"):
        rows.unpack(packed, frame=2)

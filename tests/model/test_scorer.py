"""Tests of the joint scene-mode scorer g(SM) (ctt_rl.model.scorer)."""

from __future__ import annotations

import dataclasses

import torch
from ctt_cases import edge_scenes

from ctt_rl.model.sampler import Candidates
from ctt_rl.scene import collate


def candidates(model, batch, k: int = 5) -> Candidates:
    enc = model.encode(batch)
    return enc, model.sample_modes(batch, enc, k)


def test_scores_are_one_per_candidate_and_invalid_ones_are_minus_1e9(model, batch):
    enc, cand = candidates(model, batch)
    g = model.score_modes(batch, enc, cand)
    assert g.shape == cand.valid.shape and torch.isfinite(g).all()
    dropped = dataclasses.replace(cand, valid=cand.valid & (torch.arange(5) % 2 == 0))
    h = model.score_modes(batch, enc, dropped)
    assert (h[~dropped.valid] == -1e9).all()
    assert torch.equal(h[dropped.valid], g[dropped.valid])  # same computation, masked after


def test_a_candidate_is_scored_on_its_own(model, batch):
    # reversing the candidates reverses the scores, and a duplicate scores the same; the
    # batched matrix products differ in layout, hence the tolerance
    enc, cand = candidates(model, batch)
    g = model.score_modes(batch, enc, cand)
    rev = Candidates(*(x.flip(1) for x in dataclasses.astuple(cand)))
    torch.testing.assert_close(model.score_modes(batch, enc, rev), g.flip(1), atol=1e-5, rtol=0)
    dup = Candidates(*(torch.cat([x[:, :1], x[:, :1]], 1) for x in dataclasses.astuple(cand)))
    d = model.score_modes(batch, enc, dup)
    torch.testing.assert_close(d[:, 0], d[:, 1], atol=0, rtol=0)
    torch.testing.assert_close(d[:, 0], g[:, 0], atol=1e-5, rtol=0)


def test_the_factors_change_the_score(model, batch):
    enc, cand = candidates(model, batch)
    g = model.score_modes(batch, enc, cand)
    other = dataclasses.replace(cand, final_lane=torch.full_like(cand.final_lane, batch.num_lanes))
    assert not torch.allclose(model.score_modes(batch, enc, other), g)


def test_absent_agents_do_not_change_the_score(model, batch):
    # scene 1 has two agents: what the candidates say about its padded agents 2, 3 and
    # their pairs is ignored
    enc, cand = candidates(model, batch)
    g = model.score_modes(batch, enc, cand)
    fl, hh = cand.final_lane.clone(), cand.a2a.clone()
    fl[1, :, 2:] = 0
    hh[1, :, 2:, :2] = hh[1, :, :2, 2:] = 1
    h = model.score_modes(batch, enc, dataclasses.replace(cand, final_lane=fl, a2a=hh))
    torch.testing.assert_close(h[1], g[1], atol=1e-5, rtol=0)


def test_a_scene_without_lanes_scores_finite(model):
    b = collate([edge_scenes()["no_lanes"]])
    enc, cand = candidates(model, b, 3)
    assert b.num_lanes == 0 and (cand.final_lane == 0).all()  # index M = 0: the null lane
    g = model.score_modes(b, enc, cand)
    assert torch.isfinite(g[cand.valid]).all()

"""Tests of the importance sampler (ctt_rl.model.sampler) on hand-set marginals."""

from __future__ import annotations

import dataclasses
import itertools

import torch
from ctt_cases import TINY, build, scene_four, scene_off_lane
from helpers import make_scene, track

from ctt_rl.model.encoder import append_null
from ctt_rl.model.losses import ground_truth
from ctt_rl.model.sampler import pairs_to_matrix, sample_modes
from ctt_rl.modes import Homotopy
from ctt_rl.scene import collate

ONE_AGENT = collate([make_scene(track(0, 0.3, 20)[None])])  # one agent, three lanes


def random_marginals(batch, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Seeded ``(B, N, M + 1)`` a2l (padded lanes -1e9) and symmetric a2a logits."""
    g = torch.Generator().manual_seed(seed)
    b, n, m = batch.batch_size, batch.num_agents, batch.num_lanes
    lanes = torch.randn(b, n, m, generator=g) * 2
    lanes = lanes.masked_fill(~batch.lane_valid[:, None], -1e9)
    hh = torch.randn(b, n, n, 3, generator=g) * 2
    return append_null(lanes), (hh + hh.transpose(1, 2)) / 2


def summed_marginals(a2l, a2a, valid, cand) -> torch.Tensor:
    """``(B, K)``: each candidate's lane and (i < j) homotopy log-marginals, valid agents."""
    lp_l, lp_h = a2l.log_softmax(-1), a2a.log_softmax(-1)
    b, k, n = cand.final_lane.shape
    out = torch.zeros(b, k)
    for bi, c, i in itertools.product(range(b), range(k), range(n)):
        if not valid[bi, i]:
            continue
        out[bi, c] += lp_l[bi, i, cand.final_lane[bi, c, i]]
        for j in range(i + 1, n):
            if valid[bi, j]:
                out[bi, c] += lp_h[bi, i, j, cand.a2a[bi, c, i, j]]
    return out


def test_the_best_candidate_is_every_factors_argmax_and_the_rest_follow_in_order():
    b = collate([scene_four()])
    a2l, a2a = random_marginals(b)
    valid = b.agent_valid[:, :, b.current]
    cand = sample_modes(TINY, b, a2l, a2a, valid, 6)
    assert cand.final_lane.shape == (1, 6, 4) and cand.a2a.shape == (1, 6, 4, 4)
    assert cand.valid.all()
    assert torch.equal(cand.final_lane[:, 0], a2l.argmax(-1))
    eye = torch.eye(4, dtype=torch.bool)
    assert torch.equal(cand.a2a[0, 0][~eye], a2a.argmax(-1)[0][~eye])
    lp = cand.marginal_logp[0]
    assert (lp[:-1] >= lp[1:]).all()  # ordered by summed marginal log-probability
    torch.testing.assert_close(cand.marginal_logp, summed_marginals(a2l, a2a, valid, cand))
    # distinct, symmetric, S on the diagonal
    keys = {
        (tuple(cand.final_lane[0, i].tolist()), tuple(cand.a2a[0, i].flatten().tolist()))
        for i in range(6)
    }
    assert len(keys) == 6
    assert torch.equal(cand.a2a, cand.a2a.transpose(-1, -2))
    assert (cand.a2a.diagonal(dim1=-2, dim2=-1) == Homotopy.S).all()


def test_only_the_undecided_factor_is_enumerated():
    # every factor is certain but agent 1's final lane (uniform over the three lanes):
    # with one free factor the candidates differ in that factor only
    b = collate([scene_four()])
    a2l = torch.full((1, 4, 4), -20.0)
    a2l[0, torch.arange(4), torch.tensor([0, 1, 2, 1])] = 20.0
    a2l[0, 1, :3] = 0.0
    a2a = torch.full((1, 4, 4, 3), -20.0)
    a2a[..., Homotopy.S] = 20.0
    cfg = dataclasses.replace(TINY, free_factors=1, values_per_factor=3)
    cand = sample_modes(cfg, b, a2l, a2a, b.agent_valid[:, :, b.current], 4)
    assert cand.valid.tolist() == [[True, True, True, False]]  # 3 values, padded to k
    assert sorted(cand.final_lane[0, :3, 1].tolist()) == [0, 1, 2]
    for i in range(4):
        assert cand.final_lane[0, i, [0, 2, 3]].tolist() == [0, 2, 1]
        assert (cand.a2a[0, i] == Homotopy.S).all()
    assert torch.equal(cand.final_lane[0, 3], cand.final_lane[0, 0])  # an invalid copy


def test_few_combinations_are_padded_to_k_with_invalid_copies():
    a2l = torch.tensor([[[3.0, 2.0, 1.0, 0.0]]])  # lanes 0, 1, 2, null
    a2a = torch.zeros(1, 1, 1, 3)
    cand = sample_modes(TINY, ONE_AGENT, a2l, a2a, torch.ones(1, 1, dtype=torch.bool), 6)
    # values_per_factor = 3: the three most likely lanes, best first
    assert cand.final_lane[0, :3, 0].tolist() == [0, 1, 2]
    assert cand.valid.tolist() == [[True] * 3 + [False] * 3]
    assert (cand.final_lane[0, 3:, 0] == 0).all()
    lp = a2l.log_softmax(-1)[0, 0]
    torch.testing.assert_close(cand.marginal_logp[0, :3], lp[:3])


def test_a_condition_fixes_its_factors_in_every_candidate():
    b = collate([scene_four()])
    a2l, a2a = random_marginals(b, seed=1)
    fl = torch.full((1, 4), -1, dtype=torch.long)
    hh = torch.full((1, 4, 4), -1, dtype=torch.long)
    fl[0, 0] = 3  # the null lane, whatever its marginal
    hh[0, 1, 2] = hh[0, 2, 1] = Homotopy.CCW
    cand = sample_modes(TINY, b, a2l, a2a, b.agent_valid[:, :, b.current], 6, condition=(fl, hh))
    assert cand.valid.all()
    assert (cand.final_lane[0, :, 0] == 3).all()
    assert (cand.a2a[0, :, 1, 2] == Homotopy.CCW).all()
    assert (cand.a2a[0, :, 2, 1] == Homotopy.CCW).all()
    # the free factors still vary: six distinct candidates
    keys = {
        (tuple(cand.final_lane[0, i].tolist()), tuple(cand.a2a[0, i].flatten().tolist()))
        for i in range(6)
    }
    assert len(keys) == 6


def test_absent_agents_get_the_null_lane_and_s_and_count_nowhere():
    b = collate([scene_four()])
    a2l, a2a = random_marginals(b, seed=2)
    valid = torch.tensor([[True, True, True, False]])
    cand = sample_modes(TINY, b, a2l, a2a, valid, 6)
    assert (cand.final_lane[0, :, 3] == b.num_lanes).all()
    assert (cand.a2a[0, :, 3] == Homotopy.S).all() and (cand.a2a[0, :, :, 3] == Homotopy.S).all()
    # the absent agent's marginals change nothing
    other = a2l.clone()
    other[0, 3] = torch.tensor([9.0, -9.0, 0.0, 1.0])
    again = sample_modes(TINY, b, other, a2a, valid, 6)
    assert torch.equal(again.final_lane, cand.final_lane)
    assert torch.equal(again.marginal_logp, cand.marginal_logp)


def test_ground_truth_goes_first_and_is_never_repeated():
    b = collate([scene_four(), scene_off_lane()])
    model = build()
    enc = model.encode(b)
    gl, gh, _, _ = ground_truth(b)
    for diverse in (False, True):
        logits = (enc.a2l_logits, enc.a2a_logits, enc.valid_now)
        cand = sample_modes(TINY, b, *logits, TINY.train_modes, gt=(gl, gh), diverse_lanes=diverse)
        assert cand.final_lane.shape == (2, TINY.train_modes, b.num_agents)
        assert torch.equal(cand.final_lane[:, 0], gl) and torch.equal(cand.a2a[:, 0], gh)
        assert cand.valid[:, 0].all()
        for bi in range(2):
            for i in range(1, TINY.train_modes):
                if cand.valid[bi, i]:
                    same = torch.equal(cand.final_lane[bi, i], gl[bi]) and torch.equal(
                        cand.a2a[bi, i], gh[bi]
                    )
                    assert not same, "a sample repeats the ground truth"
        if not diverse:  # every row's marginal_logp, the ground truth's too, sums all factors
            want = summed_marginals(enc.a2l_logits, enc.a2a_logits, enc.valid_now, cand)
            torch.testing.assert_close(cand.marginal_logp, want, atol=1e-4, rtol=0)
    assert gl[1, 2] == b.num_lanes  # the off-lane agent's ground truth is the null lane


def test_diverse_lanes_give_the_neighbours_the_ground_truth_lanes_probability():
    # ground truth: lane 1, whose right and left neighbours are lanes 0 and 2
    a2l = torch.tensor([[[-5.0, 0.0, -5.0, -5.0]]])
    a2a = torch.zeros(1, 1, 1, 3)
    valid = torch.ones(1, 1, dtype=torch.bool)
    gt = (torch.tensor([[1]]), torch.zeros(1, 1, 1, dtype=torch.long))
    # k = 4: the ground truth, then the 3 enumerated lanes, one of them the ground truth
    # again (invalid)
    plain = sample_modes(TINY, ONE_AGENT, a2l, a2a, valid, 4, gt=gt)
    lifted = sample_modes(TINY, ONE_AGENT, a2l, a2a, valid, 4, gt=gt, diverse_lanes=True)
    assert lifted.valid.sum() == 3
    assert sorted(lifted.final_lane[0, lifted.valid[0], 0].tolist()) == [0, 1, 2]
    lp = lifted.marginal_logp[0, lifted.valid[0]]
    torch.testing.assert_close(lp, lp[:1].expand(3))  # as likely as the ground truth
    others = plain.marginal_logp[0, 1:][plain.valid[0, 1:]]
    assert len(others) and (others < plain.marginal_logp[0, 0] - 4).all()


def test_pairs_to_matrix_is_symmetric_with_a_zero_diagonal():
    iu, ju = torch.triu_indices(3, 3, 1)
    out = pairs_to_matrix(torch.tensor([1, 2, 3]), 3, iu, ju)
    assert out.tolist() == [[0, 1, 2], [1, 0, 3], [2, 3, 0]]


def test_the_enumerated_combinations_hold_the_k_best_of_the_full_grid():
    """Sorted random factor log-probabilities (no ties): the ``k`` largest sums over the
    pruned combinations are those over the full ``w^nf`` grid, for several ``k``."""
    from ctt_rl.model.sampler import combinations

    g = torch.Generator().manual_seed(0)
    for nf, w, k in [(6, 5, 3), (6, 5, 1), (4, 5, 12), (3, 2, 5), (1, 5, 3), (2, 1, 3)]:
        lp = torch.rand(20, nf, w, generator=g, dtype=torch.float64).log().sort(-1, True).values
        full = torch.cartesian_prod(*[torch.arange(w)] * nf).reshape(-1, nf)
        pruned = combinations(nf, w, k)
        assert pruned.shape[1] == nf and len(pruned) <= len(full)
        assert len(pruned) >= min(k, len(full))
        assert {tuple(c) for c in pruned.tolist()} <= {tuple(c) for c in full.tolist()}

        def best(grid: torch.Tensor, lp: torch.Tensor = lp, k: int = k) -> torch.Tensor:
            sums = lp[:, torch.arange(grid.shape[1])[None, :], grid].sum(-1)  # (20, C)
            return sums.topk(min(k, grid.shape[0]), -1).values

        torch.testing.assert_close(best(pruned), best(full), rtol=0, atol=0)
    assert combinations(6, 5, 3).shape == (13, 6)
    assert combinations(0, 5, 3).shape == (1, 0)

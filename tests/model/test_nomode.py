"""Tests of the no-mode baseline (ctt_rl.model.nomode)."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from ctt_cases import NOMODE, TINY, build, check_prediction, free, scene_four, scene_off_lane

from ctt_rl.model.ctt import CTT, build_model
from ctt_rl.model.encoder import NEG
from ctt_rl.model.nomode import NoModeCTT
from ctt_rl.modes import relabel
from ctt_rl.scene import collate


def test_build_model_picks_the_class_from_the_config():
    assert type(build(NOMODE)) is NoModeCTT and type(build(TINY)) is CTT
    with pytest.raises(ValueError, match="build_model"):
        CTT(NOMODE)
    with pytest.raises(ValueError, match="mode_supervision=False"):
        NoModeCTT(TINY)
    assert not NoModeCTT().cfg.mode_supervision


def test_parameters_latent_codes_and_no_mode_heads():
    names = [n for n, _ in build(NOMODE).named_parameters()]
    assert "latent" in names and any(n.startswith("latent_head.") for n in names)
    assert not any(n.startswith(("a2l_head", "a2a_head", "g_")) for n in names)
    # nothing reads the last encoder block's a2a edges: it has no a2a update
    two = build(dataclasses.replace(NOMODE, enc_blocks=2))
    assert two.blocks[0].aa_upd is not None and two.blocks[1].aa_upd is None
    assert build(NOMODE).latent.shape == (NOMODE.num_modes, NOMODE.d_model)


def test_marginal_logits_are_uniform(baseline, batch):
    enc = baseline.encode(batch)
    m = batch.num_lanes
    assert (enc.a2a_logits == 0).all() and (enc.a2l_logits[..., m] == 0).all()
    lanes = enc.a2l_logits[..., :m]
    valid = batch.lane_valid[:, None].expand_as(lanes)
    assert (lanes[valid] == 0).all() and (lanes[~valid] == NEG).all()


@pytest.mark.parametrize("autoregressive", [False, True])
def test_predict_decodes_at_most_its_codes_and_labels_them(baseline, batch, autoregressive):
    b, n, m = batch.batch_size, batch.num_agents, batch.num_lanes
    p = baseline.predict(batch, num_modes=10, autoregressive=autoregressive)
    k = NOMODE.num_modes  # 6 codes: K = min(10, 6)
    check_prediction(p, b, k, n, m, batch.num_fut)
    assert p.mode_valid.all()
    modes = relabel(batch, p.xy, p.heading, p.speed)
    assert torch.equal(p.final_lane, modes.final_lane) and torch.equal(p.a2a, modes.a2a)
    # the marginals are the probability-weighted label frequencies
    prob = p.log_prob.exp()
    want = torch.zeros(b, n, m + 1)
    for bi in range(b):
        for i in range(k):
            want[bi, torch.arange(n), p.final_lane[bi, i]] += prob[bi, i]
    torch.testing.assert_close(p.a2l_marginal, want)
    assert baseline.predict(batch, num_modes=2).num_modes == 2


def test_propose_is_refused(baseline, batch):
    with pytest.raises(ValueError, match="no-mode baseline has no scene modes"):
        baseline.propose(batch)
    with pytest.raises(ValueError, match="ranking must be one of"):
        baseline.propose(batch, ranking="energy")


def test_marginal_ranking_and_conditions_are_refused(baseline, batch):
    with pytest.raises(ValueError, match="no-mode baseline ranks its codes"):
        baseline.predict(batch, ranking="marginal")
    fl, hh = free(batch.batch_size, batch.num_agents)
    with pytest.raises(ValueError, match="no-mode baseline cannot be conditioned"):
        baseline.predict(batch, condition=(fl, None))
    with pytest.raises(ValueError, match="no-mode baseline cannot be conditioned"):
        baseline.predict(batch, condition=(fl, hh))


def test_none_pair_condition_means_no_condition(baseline, batch):
    p, q = baseline.predict(batch), baseline.predict(batch, condition=(None, None))
    for f in dataclasses.fields(p):
        assert torch.equal(getattr(p, f.name), getattr(q, f.name)), f.name


def test_num_modes_below_one_is_refused(baseline, batch):
    for k in (0, -1):
        with pytest.raises(ValueError, match="num_modes must be >= 1"):
            baseline.predict(batch, num_modes=k)


@pytest.mark.parametrize("enc_blocks", [1, 2])
def test_loss_terms_and_gradients_reach_every_parameter(enc_blocks):
    b = collate([scene_four(), scene_off_lane()])
    model = build(dataclasses.replace(NOMODE, enc_blocks=enc_blocks))
    total, terms = model.loss(b)
    assert set(terms) == {"xy", "yaw", "latent", "effort", "jerk", "collision"}
    assert math.isfinite(total.item()) and all(math.isfinite(v) for v in terms.values())
    total.backward()
    offenders = [
        name
        for name, p in model.named_parameters()
        if p.grad is None or not torch.isfinite(p.grad).all() or not (p.grad != 0).any()
    ]
    assert not offenders, f"parameters without a (finite, non-zero) gradient: {offenders}"


def test_a_mode_checkpoint_does_not_load_into_the_baseline(tmp_path, model):
    path = tmp_path / "ctt.pt"
    torch.save(model.state_dict(), path)
    with pytest.raises(RuntimeError):
        build(NOMODE).load_state_dict(torch.load(path, weights_only=True))
    assert type(build_model(NOMODE)) is NoModeCTT

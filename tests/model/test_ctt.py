"""Tests of the composed CTT (ctt_rl.model.ctt): predict / propose, invariance,
conditioning, argument checks, training and checkpoints."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from ctt_cases import (
    NOMODE,
    PRED_FIELDS,
    TINY,
    K,
    build,
    check_prediction,
    edge_scenes,
    free,
    scene_four,
    scene_off_lane,
    scene_two,
    scene_two_lanes,
)
from helpers import NUM_FUT, make_scene, rigid, track

from ctt_rl.geometry import wrap_angle
from ctt_rl.model.ctt import CTT, build_model
from ctt_rl.modes import Homotopy, label_scene_modes
from ctt_rl.scene import SceneBatch, collate


def same(a, b) -> None:
    """Every field of two predictions equal bit for bit (the same computation twice)."""
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert torch.equal(x, y), f.name


def test_build_model_default_is_the_ctt():
    model = build_model()
    assert type(model) is CTT and model.cfg.mode_supervision
    assert (model.lane_points, model.num_hist, model.num_fut, model.dt) == (20, 6, 20, 0.2)


# --------------------------------------------------------------------------- 1. shapes


@pytest.mark.parametrize("autoregressive", [False, True])
def test_predict_shapes(highway_batch, autoregressive):
    b = highway_batch
    model = build(batch=b).eval()
    p = model.predict(b, autoregressive=autoregressive)
    check_prediction(p, b.batch_size, K, b.num_agents, b.num_lanes, b.num_fut)
    # decoded positions start next to the current positions (one step of <= 30 m/s)
    now = b.agent_valid[:, :, b.current]
    first = (p.xy[:, :, :, 0] - b.agent_xy[:, None, :, b.current]).norm(dim=-1)
    assert (first[now[:, None].expand_as(first)] <= 30 * b.dt + 1e-3).all()
    # fewer modes on request
    p4 = model.predict(b, num_modes=4, autoregressive=autoregressive)
    check_prediction(p4, b.batch_size, 4, b.num_agents, b.num_lanes, b.num_fut)


def test_predict_pads_to_k_modes_when_few_combinations():
    # one agent on three lanes: at most values_per_factor = 3 distinct scene modes exist
    one = collate([make_scene(track(0, 0.3, 20)[None])])
    p = build().eval().predict(one)
    check_prediction(p, 1, K, 1, 3, NUM_FUT)
    assert p.mode_valid.sum() == TINY.values_per_factor
    modes = {int(x) for x in p.final_lane[0, p.mode_valid[0], 0]}
    assert len(modes) == TINY.values_per_factor  # the valid modes are distinct


def test_propose_then_decode_picked_equals_predict(model, batch):
    # the environment's traffic decodes only the mode it draws: the same candidates and
    # probabilities as predict, and the picked decodes equal predict's for those modes
    with torch.no_grad():
        p = model.predict(batch)
        prop = model.propose(batch)
        for f in ("final_lane", "a2a", "log_prob", "mode_valid"):
            assert torch.equal(getattr(p, f), getattr(prop, f)), f
        b = batch.batch_size
        pick = torch.stack([torch.arange(b) % K, torch.full((b,), K - 1)], 1)  # (B, 2)
        dec = model.decode(batch, prop.enc, *prop.pick(pick))
    rows = torch.arange(b)[:, None]
    # predict decodes all K modes in one call, this decode 2 of them: other batch shapes,
    # whose matrix products may round differently, hence the tolerance
    for f in ("xy", "heading", "speed"):
        torch.testing.assert_close(dec[f], getattr(p, f)[rows, pick], atol=1e-4, rtol=1e-5)


def test_marginal_ranking_reorders_only(model, batch):
    # the same candidates and decodes; log_prob is the softmax of the summed factor
    # marginals, so the most likely mode is every factor's argmax (the sampler's base)
    with torch.no_grad():
        ps = model.predict(batch)
        pm = model.predict(batch, ranking="marginal")
        cand = model.sample_modes(batch, model.encode(batch), K)
    for f in ("final_lane", "a2a", "mode_valid", "xy", "speed"):
        assert torch.equal(getattr(ps, f), getattr(pm, f)), f
    want = cand.marginal_logp.masked_fill(~cand.valid, -1e9).log_softmax(-1)
    assert torch.allclose(pm.log_prob[pm.mode_valid], want[cand.valid])
    assert torch.isinf(pm.log_prob[~pm.mode_valid]).all()
    now = batch.agent_valid[:, :, batch.current]
    ml = pm.ml_index
    rows = torch.arange(batch.batch_size)
    lane = pm.final_lane[rows, ml]
    assert torch.equal(lane[now], pm.a2l_marginal.argmax(-1)[now])
    pair = now[:, :, None] & now[:, None, :] & ~torch.eye(now.shape[1], dtype=torch.bool)
    assert torch.equal(pm.a2a[rows, ml][pair], pm.a2a_marginal.argmax(-1)[pair])
    with pytest.raises(ValueError, match="ranking must be one of"):
        model.predict(batch, ranking="energy")


# ----------------------------------------------------------------------- 2. invariance
def test_scenes_have_no_label_ties():
    """Precondition of the invariance test: every label wins by a clear margin."""
    for scene in (scene_four(), scene_two()):
        modes = label_scene_modes(scene)
        hist = modes.a2l_hist_margins.topk(2, -1).values  # (N, Th, M, 2)
        assert (hist[..., 0] - hist[..., 1]).min() > 1e-2
        fin = modes.final_lane_margins.topk(2, -1).values
        assert (fin[..., 0] - fin[..., 1]).min() > 1e-2
        hom = modes.a2a_margins.topk(2, -1).values
        assert (hom[..., 0] - hom[..., 1]).min() > 1e-2


ANGLES_SHIFTS = [(0.7, (300.0, -450.0)), (3.9, (-800.0, 600.0)), (-2.5, (150.0, 900.0))]


@pytest.mark.parametrize("use_dynamics", [True, False], ids=["dynamics", "no-dynamics"])
@pytest.mark.parametrize("autoregressive", [False, True])
def test_rigid_motion_invariance(batch, autoregressive, use_dynamics):
    model = build(dataclasses.replace(TINY, use_dynamics=use_dynamics)).eval()
    scenes = [scene_four(), scene_two()]
    p = model.predict(batch, autoregressive=autoregressive)
    now = batch.agent_valid[:, None, :, batch.current].expand(-1, K, -1)
    enc = model.encode(batch)
    for angle, shift in ANGLES_SHIFTS:
        moved = collate([rigid(s, angle, shift) for s in scenes])
        q = model.predict(moved, autoregressive=autoregressive)
        assert torch.equal(p.final_lane, q.final_lane)
        assert torch.equal(p.a2a, q.a2a)
        assert torch.equal(p.mode_valid, q.mode_valid)
        assert (p.log_prob - q.log_prob).nan_to_num().abs().max() < 1e-4
        c, s = math.cos(angle), math.sin(angle)
        rot = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
        want = p.xy.double() @ rot.T + torch.tensor(shift, dtype=torch.float64)
        err = (want - q.xy.double()).abs().amax(-1).amax(-1)  # (B, K, N)
        assert err[now].max() < 1e-4, f"angle {angle}: xy error {err[now].max():.2e}"
        dh = wrap_angle(p.heading + angle - q.heading).abs().amax(-1)
        assert dh[now].max() < 1e-4
        assert (p.speed - q.speed).abs().amax(-1)[now].max() < 1e-4
        enc_q = model.encode(moved)
        assert (enc.a2l_logits - enc_q.a2l_logits).abs().max() < 1e-4
        assert (enc.a2a_logits - enc_q.a2a_logits).abs().max() < 1e-4


# ------------------------------------------------------------------------- 3. symmetry
def test_a2a_symmetry(model, highway_batch, batch):
    hw = build(batch=highway_batch).eval()
    fl, hh = free(highway_batch.batch_size, highway_batch.num_agents)
    hh[:, 0, 1] = hh[:, 1, 0] = Homotopy.CW
    for b, m, cond in (
        (batch, model, None),
        (highway_batch, hw, None),
        (highway_batch, hw, (fl, hh)),
    ):
        p = m.predict(b, condition=cond)
        assert torch.equal(p.a2a, p.a2a.transpose(-1, -2))
        assert (p.a2a.diagonal(dim1=-2, dim2=-1) == Homotopy.S).all()
        assert torch.allclose(p.a2a_marginal, p.a2a_marginal.transpose(1, 2))


# --------------------------------------------------------------------- 4. conditioning


@pytest.fixture(scope="module")
def cond_batch() -> SceneBatch:
    # scene 1 has 2 agents (agents 2, 3 padded) and 2 lanes (lane 2 padded)
    return collate([scene_four(), scene_two_lanes()])


@pytest.mark.parametrize(
    ("lane", "other", "hom"),
    [
        (0, 1, Homotopy.S),
        (1, 1, Homotopy.CW),
        (2, 2, Homotopy.CCW),
        (3, 3, Homotopy.CW),  # lane 3 = null (M = 3)
        (-1, 2, Homotopy.CCW),  # homotopy only
        (1, None, None),  # final lane only
    ],
)
def test_condition_honoured(model, batch, lane, other, hom):
    b, n = batch.batch_size, batch.num_agents
    fl, hh = free(b, n)
    fl[:, 0] = lane
    pairs = []
    if other is not None:
        j1 = 1  # scene 1 has two agents only
        for bi, j in ((0, other), (1, j1)):
            hh[bi, 0, j] = hh[bi, j, 0] = hom
            pairs.append((bi, j))
    p = model.predict(batch, condition=(fl, hh))
    check_prediction(p, b, K, n, batch.num_lanes, NUM_FUT)
    v = p.mode_valid
    if lane >= 0:
        assert (p.final_lane[..., 0][v] == lane).all()
    for bi, j in pairs:
        assert (p.a2a[bi, :, 0, j][v[bi]] == hom).all()
        assert (p.a2a[bi, :, j, 0][v[bi]] == hom).all()
    # the free factors still vary: scene 0 has several distinct valid modes
    nv = int(v[0].sum())
    assert nv > 1
    distinct = {
        (tuple(p.final_lane[0, i].tolist()), tuple(p.a2a[0, i].flatten().tolist()))
        for i in range(K)
        if v[0, i]
    }
    assert len(distinct) == nv
    others_vary = (p.final_lane[0, v[0], 1:].unique(dim=0).shape[0] > 1) or (
        p.a2a[0, v[0]].unique(dim=0).shape[0] > 1
    )
    assert others_vary


def _bad_conditions(b: int, n: int) -> list[tuple[str, tuple, str]]:
    out = []
    fl, hh = free(b, n)
    out.append(("shape", (fl[:, :-1], hh), "condition must be"))
    fl, hh = free(b, n)
    out.append(("a2a shape", (fl, hh[:, :, :-1]), "condition must be"))
    fl, hh = free(b, n)
    fl[0, 0] = 4  # M = 3: 0..2 lanes, 3 null
    out.append(("lane range", (fl, hh), "final_lane values"))
    fl, hh = free(b, n)
    fl[0, 1] = -2
    out.append(("lane negative", (fl, hh), "final_lane values"))
    fl, hh = free(b, n)
    hh[0, 0, 1] = hh[0, 1, 0] = 3
    out.append(("a2a range", (fl, hh), "a2a values"))
    fl, hh = free(b, n)
    fl[1, 3] = 0  # agent 3 of scene 1 is padding
    out.append(("absent lane", (fl, hh), "not present"))
    fl, hh = free(b, n)
    hh[1, 0, 2] = hh[1, 2, 0] = Homotopy.CW  # agent 2 of scene 1 is padding
    out.append(("absent pair", (fl, hh), "not present"))
    fl, hh = free(b, n)
    hh[0, 0, 1], hh[0, 1, 0] = Homotopy.CW, Homotopy.CCW
    out.append(("asymmetric", (fl, hh), "symmetric"))
    fl, hh = free(b, n)
    hh[0, 1, 0] = Homotopy.CW
    out.append(("one-sided", (fl, hh), "symmetric"))
    fl, hh = free(b, n)
    fl[1, 0] = 2  # scene 1 has lanes 0, 1 only
    out.append(("padded lane", (fl, hh), "padded"))
    fl, hh = free(b, n)
    hh[0, 1, 1] = Homotopy.CW
    out.append(("diagonal", (fl, hh), "diagonal"))
    fl, hh = free(b, n)
    out.append(("fraction", (fl.float() + 0.5, hh), "integers"))
    out.append(("not a pair", (fl,), "pair"))
    return out


@pytest.mark.parametrize("case", range(13))
def test_bad_condition_raises(model, cond_batch, case):
    name, cond, match = _bad_conditions(cond_batch.batch_size, cond_batch.num_agents)[case]
    with pytest.raises(ValueError, match=match):
        model.predict(cond_batch, condition=cond)


def test_good_condition_on_padded_batch(model, cond_batch):
    b, n = cond_batch.batch_size, cond_batch.num_agents
    assert len(_bad_conditions(b, n)) == 13
    fl, hh = free(b, n)
    fl[0, 0], fl[1, 0], fl[1, 1] = 2, 1, 3  # null (index M = 3) is allowed everywhere
    p = model.predict(cond_batch, condition=(fl, hh))
    assert (p.final_lane[0, p.mode_valid[0], 0] == 2).all()
    assert (p.final_lane[1, p.mode_valid[1], :2] == torch.tensor([1, 3])).all()


# ------------------------------------------------------------------------- 5. arguments
@pytest.mark.parametrize("k", [0, -1, -4])
@pytest.mark.parametrize("method", ["predict", "propose"])
def test_num_modes_below_one_is_a_value_error(model, batch, k, method) -> None:
    with pytest.raises(ValueError, match=rf"num_modes must be >= 1 .*got {k}"):
        getattr(model, method)(batch, num_modes=k)


def test_num_modes_none_is_the_default(model, batch) -> None:
    p = model.predict(batch)
    assert p.num_modes == TINY.num_modes
    same(p, model.predict(batch, num_modes=None))
    same(p, model.predict(batch, num_modes=TINY.num_modes))


def test_chunk_does_not_change_the_prediction(model, batch) -> None:
    # chunk=1 decodes one mode per call, chunk=10 all at once: the same modes, but
    # matrix products of other batch shapes (other kernels on some CPUs) may round
    # differently, so the decodes agree to a tolerance, the discrete outputs exactly
    p, q = model.predict(batch, chunk=1), model.predict(batch, chunk=10)
    for f in ("final_lane", "a2a", "log_prob", "mode_valid", "a2l_marginal", "a2a_marginal"):
        assert torch.equal(getattr(p, f), getattr(q, f)), f
    for f in ("xy", "heading", "speed"):
        torch.testing.assert_close(getattr(p, f), getattr(q, f), atol=1e-4, rtol=1e-5)


def test_none_pair_condition_means_no_condition(model, cond_batch) -> None:
    p = model.predict(cond_batch)
    same(p, model.predict(cond_batch, condition=(None, None)))
    same(p, model.predict(cond_batch, condition=[None, None]))
    same(p, model.predict(cond_batch, condition=free(cond_batch.batch_size, cond_batch.num_agents)))
    prop = model.propose(cond_batch, condition=(None, None))
    assert torch.equal(prop.final_lane, p.final_lane)


def test_one_none_element_leaves_its_factors_free(model, cond_batch) -> None:
    b, n = cond_batch.batch_size, cond_batch.num_agents
    fl, hh = free(b, n)
    fl[:, 0] = 1
    with_free = model.predict(cond_batch, condition=(fl, hh))
    same(with_free, model.predict(cond_batch, condition=(fl, None)))
    fl, hh = free(b, n)
    hh[:, 0, 1] = hh[:, 1, 0] = Homotopy.CW
    same(
        model.predict(cond_batch, condition=(fl, hh)),
        model.predict(cond_batch, condition=(None, hh)),
    )


def test_a_predicted_mode_fed_back_is_a_valid_condition(model, cond_batch) -> None:
    """Absent agents carry the null lane and S in a Prediction: accepted as free."""
    batch = cond_batch
    p = model.predict(batch)
    m = batch.num_lanes
    absent = ~batch.agent_valid[..., batch.current]
    assert absent[1, 2] and (p.final_lane[1, :, 2] == m).all()  # padding: null, S
    assert (p.a2a[1, :, 2] == Homotopy.S).all()
    for k in range(p.num_modes):
        if not p.mode_valid[:, k].all():
            continue
        cond = (p.final_lane[:, k], p.a2a[:, k])
        q = model.predict(batch, condition=cond)
        v = q.mode_valid
        assert (q.final_lane[v] == p.final_lane[:, k][:, None].expand_as(q.final_lane)[v]).all()
        assert (q.a2a[v] == p.a2a[:, k][:, None].expand_as(q.a2a)[v]).all()
        # the absent agents' null / S change nothing: the same as -1 for them
        fl, hh = cond[0].clone(), cond[1].clone()
        fl[absent] = -1
        hh[absent[:, :, None] | absent[:, None, :]] = -1
        same(q, model.predict(batch, condition=(fl, hh)))


def test_a_real_factor_of_an_absent_agent_is_still_refused_saying_what_to_pass(
    model, cond_batch
) -> None:
    b, n = cond_batch.batch_size, cond_batch.num_agents
    fl, hh = free(b, n)
    fl[1, 2] = 0  # agent 2 of scene 1 is padding
    with pytest.raises(ValueError, match=r"agent 2 of scene 1, which is not present.*pass -1"):
        model.predict(cond_batch, condition=(fl, hh))
    fl, hh = free(b, n)
    hh[1, 0, 2] = hh[1, 2, 0] = Homotopy.CCW
    with pytest.raises(ValueError, match=r"not present.*null lane 3"):
        model.propose(cond_batch, condition=(fl, hh))


# ------------------------------------------------------------------------ 6. gradients
@pytest.mark.parametrize(
    "cfg",
    [
        TINY,
        dataclasses.replace(TINY, enc_blocks=2),
        dataclasses.replace(TINY, scorer_rounds=1, use_dynamics=False),
    ],
    ids=["modes", "modes-2-blocks", "modes-1-round-no-dynamics"],
)
def test_gradients_reach_every_parameter(cfg):
    # the off-lane agent makes the ground-truth mode use the null lane (g_null)
    b = collate([scene_four(), scene_off_lane()])
    model = build(cfg)
    total, terms = model.loss(b)
    assert math.isfinite(total.item()) and all(math.isfinite(v) for v in terms.values())
    total.backward()
    offenders = [
        name
        for name, p in model.named_parameters()
        if p.grad is None or not torch.isfinite(p.grad).all() or not (p.grad != 0).any()
    ]
    assert not offenders, f"parameters without a (finite, non-zero) gradient: {offenders}"


# -------------------------------------------------------------------------- 7. overfit
def test_overfit_small_batch():
    b = collate([scene_four(), scene_two()])
    model = build(dataclasses.replace(TINY, scorer_rounds=1))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(150):
        total, terms = model.loss(b)
        if first is None:
            first = (total.item(), terms["xy"])
        opt.zero_grad()
        total.backward()
        opt.step()
    with torch.no_grad():
        total, terms = model.loss(b)
    assert float(total) <= 0.5 * first[0], (first, float(total))
    assert terms["xy"] <= 0.5 * first[1], (first, terms["xy"])


# ----------------------------------------------------------------------- 8. edge cases
@pytest.mark.parametrize("cfg", [TINY, NOMODE], ids=["modes", "no-mode"])
@pytest.mark.parametrize("case", [*edge_scenes(), "mixed"])
def test_edge_cases_finite(case, cfg):
    scenes = edge_scenes()
    b = collate(list(scenes.values()) if case == "mixed" else [scenes[case]])
    model = build(cfg)
    total, terms = model.loss(b)
    bad = {k: v for k, v in terms.items() if not math.isfinite(v)}
    assert math.isfinite(total.item()) and not bad, bad
    total.backward()
    nan_grads = [
        n for n, p in model.named_parameters() if p.grad is not None and p.grad.isnan().any()
    ]
    assert not nan_grads
    model.eval()
    for ar in (False, True):
        p = model.predict(b, autoregressive=ar)
        check_prediction(p, b.batch_size, K, b.num_agents, b.num_lanes, NUM_FUT)


# ----------------------------------------------------------------------- 9. checkpoint
def test_checkpoint_round_trip(tmp_path, model, batch):
    path = tmp_path / "ctt.pt"
    torch.save(model.state_dict(), path)
    other = build(seed=123).eval()
    before = other.predict(batch)
    other.load_state_dict(torch.load(path, weights_only=True))
    p, q = model.predict(batch), other.predict(batch)
    for f in PRED_FIELDS:
        assert torch.equal(getattr(p, f), getattr(q, f)), f
    assert not torch.equal(before.xy, q.xy)  # the load changed something
    for cfg in (
        dataclasses.replace(TINY, d_model=24),
        dataclasses.replace(TINY, scorer_rounds=1),
        NOMODE,
    ):
        with pytest.raises(RuntimeError):
            build(cfg).load_state_dict(torch.load(path, weights_only=True))


# --------------------------------------------------------------------- 10. determinism
def test_determinism(model, batch):
    for ar in (False, True):
        p, q = model.predict(batch, autoregressive=ar), model.predict(batch, autoregressive=ar)
        for f in PRED_FIELDS:
            assert torch.equal(getattr(p, f), getattr(q, f)), f
    a, b2 = build(seed=7), build(seed=7)
    sa, sb = a.state_dict(), b2.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    la, lb = a.loss(batch), b2.loss(batch)
    assert torch.equal(la[0], lb[0]) and la[1] == lb[1]
    assert not torch.equal(build(seed=8).state_dict()["fut_time"], sa["fut_time"])

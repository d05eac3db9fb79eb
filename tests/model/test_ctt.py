"""Tests of the CTT network (DESIGN §3): shapes, invariance, conditioning, training."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from helpers import DT, NUM_FUT, NUM_HIST, make_scene, rigid, straight_lanes, track

from ctt_rl.geometry import wrap_angle
from ctt_rl.model.config import CTTConfig
from ctt_rl.model.ctt import CTT
from ctt_rl.model.dynamics import DynamicsBounds, yaw_rate_limit
from ctt_rl.modes import Homotopy, label_scene_modes
from ctt_rl.scene import Scene, SceneBatch, collate

torch.set_num_threads(1)

TINY = CTTConfig(
    d_model=16,
    d_edge=8,
    heads=2,
    enc_blocks=1,
    scorer_rounds=2,
    refine_rounds=2,
    num_modes=6,
    train_modes=4,
    decode_train_modes=1,
    free_factors=3,
    values_per_factor=3,
)
K = TINY.num_modes
PRED_FIELDS = ("final_lane", "a2a", "log_prob", "mode_valid", "xy", "heading", "speed")


def build(cfg: CTTConfig = TINY, seed: int = 0, batch: SceneBatch | None = None) -> CTT:
    torch.manual_seed(seed)
    if batch is None:
        return CTT(cfg, lane_points=20, num_hist=NUM_HIST, num_fut=NUM_FUT, dt=DT)
    return CTT(cfg, batch.lane_xysc.shape[-2], batch.num_hist, batch.num_fut, batch.dt)


# Scenes on the three straight lanes of tests/helpers (centres y = 0, 3.5, 7; lanes start
# at x = -30). No history position sits 5 m before a lane start or on a label boundary
# (checked by test_scenes_have_no_label_ties).
def scene_four() -> Scene:
    """Ego, a car merging right in front, one behind on the left lane, one far ahead."""
    return make_scene(
        torch.stack(
            [
                track(0, 0.3, 20),
                track(12, 3.6, 22, -3.5),
                track(-13, 6.8, 25),
                track(30, 3.4, 18),
            ]
        )
    )


def scene_two() -> Scene:
    """Ego changing lanes to the left, one car overtaking on the right."""
    return make_scene(torch.stack([track(5, 3.4, 20, 3.5), track(-8, 0.2, 24)]))


def scene_off_lane() -> Scene:
    """Adds an agent 6 m left of the leftmost lane (ground-truth final lane: null)."""
    return make_scene(
        torch.stack([track(0, 0.3, 20), track(12, 3.6, 22, -3.5), track(20, 13.0, 18)])
    )


def scene_two_lanes() -> Scene:
    """Two agents on a two-lane road (lane 2 is padding once collated with 3 lanes)."""
    return make_scene(
        torch.stack([track(2, 0.2, 21), track(10, 3.3, 19)]), lanes=straight_lanes((0.0, 3.5))
    )


@pytest.fixture(scope="module")
def batch() -> SceneBatch:
    return collate([scene_four(), scene_two()])


@pytest.fixture(scope="module")
def model() -> CTT:
    return build().eval()


@pytest.fixture(scope="module")
def highway_batch() -> SceneBatch:
    """Three windows of a tiny simulated merge episode, padded (N = 16, M = 32)."""
    from ctt_rl.data.highway import TrafficConfig, simulate_episode
    from ctt_rl.data.windows import cut_windows

    scenes = cut_windows(simulate_episode("merge", 0, TrafficConfig(duration=8.0))[0])
    return collate(scenes[:3]).pad(N=16, M=32)


def free(b: int, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.full((b, n), -1, dtype=torch.long), torch.full((b, n, n), -1, dtype=torch.long)


def check_prediction(p, b: int, k: int, n: int, m: int, tf: int) -> None:
    """Shapes, dtypes and the log-softmax / validity contract of a Prediction."""
    assert p.final_lane.shape == (b, k, n) and p.final_lane.dtype == torch.int64
    assert p.a2a.shape == (b, k, n, n) and p.a2a.dtype == torch.int64
    assert p.log_prob.shape == (b, k) and p.mode_valid.shape == (b, k)
    assert p.mode_valid.dtype == torch.bool
    assert p.xy.shape == (b, k, n, tf, 2)
    assert p.heading.shape == p.speed.shape == (b, k, n, tf)
    assert p.a2l_marginal.shape == (b, n, m + 1) and p.a2a_marginal.shape == (b, n, n, 3)
    assert p.num_modes == k
    # log_prob: a log-softmax over the valid modes, -inf exactly where invalid
    assert p.mode_valid.any(-1).all()
    assert torch.isfinite(p.log_prob[p.mode_valid]).all()
    assert torch.isneginf(p.log_prob[~p.mode_valid]).all()
    assert torch.allclose(p.log_prob.logsumexp(-1), torch.zeros(b), atol=1e-5)
    assert p.mode_valid.gather(1, p.ml_index[:, None]).all()
    assert ((p.final_lane >= 0) & (p.final_lane <= m)).all()
    assert ((p.a2a >= 0) & (p.a2a < len(Homotopy))).all()
    assert torch.allclose(p.a2l_marginal.sum(-1), torch.ones(b, n), atol=1e-5)
    assert torch.allclose(p.a2a_marginal.sum(-1), torch.ones(b, n, n), atol=1e-5)
    for t in (p.xy, p.heading, p.speed):
        assert torch.isfinite(t).all()


# ---------------------------------------------------------------------------- 1. shapes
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
    for f in ("xy", "heading", "speed"):
        assert torch.equal(dec[f], getattr(p, f)[rows, pick]), f
    baseline = build(dataclasses.replace(TINY, mode_supervision=False)).eval()
    with pytest.raises(ValueError, match="no-mode baseline"):
        baseline.propose(batch)


def test_padded_agents_and_frames_reach_no_valid_output(highway_batch):
    # The encoder works on the valid (scene, frame, agent) rows only; what a padded row
    # holds must not matter: garbage in every invalid history entry (padded agent slots,
    # and an agent present now but missing at the first frames) changes no output of
    # the agents present now.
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


def test_rows_pack_unpack_scatter():
    from ctt_rl.model.ctt import _Rows

    valid = torch.tensor([[[1, 0, 1], [0, 0, 1]], [[0, 1, 0], [1, 1, 1]]], dtype=torch.bool)
    rows = _Rows(valid)  # (B=2, Th=2, N=3)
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
    baseline = build(dataclasses.replace(TINY, mode_supervision=False)).eval()
    with pytest.raises(ValueError, match="no-mode baseline"):
        baseline.predict(batch, ranking="marginal")


# ---------------------------------------------------------------------- 2. invariance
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


# ------------------------------------------------------------------------ 3. symmetry
def test_a2a_symmetry(model, highway_batch, batch):
    enc = model.encode(batch)
    assert torch.equal(enc.a2a_logits, enc.a2a_logits.transpose(1, 2))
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


def test_good_condition_on_padded_batch_and_no_mode_baseline(model, cond_batch):
    b, n = cond_batch.batch_size, cond_batch.num_agents
    assert len(_bad_conditions(b, n)) == 13
    fl, hh = free(b, n)
    fl[0, 0], fl[1, 0], fl[1, 1] = 2, 1, 3  # null (index M = 3) is allowed everywhere
    p = model.predict(cond_batch, condition=(fl, hh))
    assert (p.final_lane[0, p.mode_valid[0], 0] == 2).all()
    assert (p.final_lane[1, p.mode_valid[1], :2] == torch.tensor([1, 3])).all()
    baseline = build(dataclasses.replace(TINY, mode_supervision=False)).eval()
    with pytest.raises(ValueError, match="no-mode baseline"):
        baseline.predict(cond_batch, condition=(fl, hh))


def test_training_candidates_put_ground_truth_first():
    b = collate([scene_four(), scene_off_lane()])
    model = build()
    enc = model.encode(b)
    gl, gh, _, _ = model.ground_truth(b)
    for diverse in (False, True):
        cand = model.sample_modes(b, enc, TINY.train_modes, gt=(gl, gh), diverse_lanes=diverse)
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
            assert torch.allclose(cand.marginal_logp, _summed_marginals(enc, cand), atol=1e-4)
    assert gl[1, 2] == b.num_lanes  # the off-lane agent's ground truth is the null lane


def _summed_marginals(enc, cand) -> torch.Tensor:
    """``(B, K)``: each candidate's lane and (i < j) homotopy log-marginals, valid agents."""
    lp_l = enc.a2l_logits.log_softmax(-1)
    lp_h = enc.a2a_logits.log_softmax(-1)
    b, k, n = cand.final_lane.shape
    out = torch.zeros(b, k)
    for bi in range(b):
        for c in range(k):
            for i in range(n):
                if not enc.valid_now[bi, i]:
                    continue
                out[bi, c] += lp_l[bi, i, cand.final_lane[bi, c, i]]
                for j in range(i + 1, n):
                    if enc.valid_now[bi, j]:
                        out[bi, c] += lp_h[bi, i, j, cand.a2a[bi, c, i, j]]
    return out


# ------------------------------------------------------------------------ 5. gradients
@pytest.mark.parametrize(
    "cfg",
    [
        TINY,
        dataclasses.replace(TINY, mode_supervision=False),
        dataclasses.replace(TINY, enc_blocks=2, mode_supervision=False),
        dataclasses.replace(TINY, scorer_rounds=1, use_dynamics=False),
    ],
    ids=["modes", "no-mode", "no-mode-2-blocks", "modes-1-round-no-dynamics"],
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


# -------------------------------------------------------------------------- 6. overfit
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


# ----------------------------------------------------------------------- 7. edge cases
def _edge_scenes() -> dict[str, Scene]:
    xy = torch.stack([track(0, 0.3, 20), track(12, 3.6, 22, -3.5), track(-8, 7.1, 24)])
    late = torch.ones(3, NUM_HIST + NUM_FUT, dtype=torch.bool)
    late[1, :3] = False  # first history frames invalid
    gone = torch.ones(3, NUM_HIST + NUM_FUT, dtype=torch.bool)
    gone[2, NUM_HIST:] = False  # valid now, no future
    appear = torch.ones(3, NUM_HIST + NUM_FUT, dtype=torch.bool)
    appear[2, :NUM_HIST] = False  # not present now, appears in the future
    two = make_scene(xy[:2])
    no_lanes = two.replace(
        lane_xysc=two.lane_xysc[:0],
        lane_width=two.lane_width[:0],
        lane_valid=two.lane_valid[:0],
        lane_id=two.lane_id[:0],
        lane_source_id=two.lane_source_id[:0],
        lane_relation=two.lane_relation[:0, :0],
    )
    return {
        "one_agent": make_scene(xy[:1]),
        "no_lanes": no_lanes,
        "late_history": make_scene(xy, valid=late),
        "no_future": make_scene(xy, valid=gone),
        "appears_later": make_scene(xy, valid=appear),
    }


EDGE = [*_edge_scenes(), "mixed"]


@pytest.mark.parametrize("mode_supervision", [True, False], ids=["modes", "no-mode"])
@pytest.mark.parametrize("case", EDGE)
def test_edge_cases_finite(case, mode_supervision):
    scenes = _edge_scenes()
    b = collate(list(scenes.values()) if case == "mixed" else [scenes[case]])
    model = build(dataclasses.replace(TINY, mode_supervision=mode_supervision))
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


def test_ground_truth_ignores_agents_absent_now():
    b = collate([_edge_scenes()["appears_later"]])
    gl, gh, fvalid, hvalid = build().ground_truth(b)
    assert label_scene_modes(b).a2a_valid[0, 2, :2].any()  # the raw label exists ...
    assert not hvalid[0, 2].any() and not hvalid[0, :, 2].any()  # ... but is not modelled
    assert (gh[0, 2] == Homotopy.S).all() and not fvalid[0, 2] and gl[0, 2] == b.num_lanes
    assert hvalid[0, 0, 1] and fvalid[0, :2].all()


# ------------------------------------------------------------------------- 8. dynamics
@pytest.mark.parametrize("autoregressive", [False, True])
@pytest.mark.parametrize("sign", [1.0, -1.0], ids=["speed-up", "slow-down"])
def test_decoded_outputs_respect_dynamics_bounds(autoregressive, sign):
    # fast, medium and slow agents; saturating controls (full throttle / brake, full
    # left / right turn) drive every bound
    xy = torch.stack([track(0, 0.3, 28), track(12, 3.6, 10), track(-13, 6.8, 2.5)])
    b = collate([make_scene(xy), scene_two()])
    model = build().eval()
    bounds = DynamicsBounds()
    assert model.bounds == bounds
    with torch.no_grad():
        model.dec_out[-1].bias.fill_(10.0 * sign)
    p = model.predict(b, autoregressive=autoregressive)
    c = b.current
    now = b.agent_valid[:, None, :, c].expand(-1, K, -1)
    v = torch.cat([b.agent_speed[:, None, :, c, None].expand(-1, K, -1, 1), p.speed], -1)
    h = torch.cat([b.agent_heading[:, None, :, c, None].expand(-1, K, -1, 1), p.heading], -1)
    v, h = v[now], h[now]  # (A, Tf + 1)
    lo, hi = bounds.speed
    assert (v[:, 1:] >= lo - 1e-5).all() and (v[:, 1:] <= hi + 1e-5).all()
    accel = torch.diff(v, dim=-1) / b.dt
    a_lo, a_hi = bounds.accel
    assert (accel >= a_lo - 1e-4).all() and (accel <= a_hi + 1e-4).all()
    yaw = wrap_angle(torch.diff(h, dim=-1)) / b.dt
    assert (yaw.abs() <= yaw_rate_limit(v[:, :-1], bounds) + 1e-4).all()
    # the bounds are actually reached (the checks above are not vacuous)
    if sign > 0:
        assert (v[:, 1:] > hi - 1e-3).any() and (accel > a_hi - 1e-2).any()
    else:
        assert (v[:, 1:] < lo + 1e-3).any() and (accel < a_lo + 1e-2).any()
    assert ((yaw.abs() - yaw_rate_limit(v[:, :-1])).abs() < 1e-4).any()
    # positions follow the speeds: step length = mean speed * dt
    start = b.agent_xy[:, None, :, c].expand(-1, K, -1, -1)
    pts = torch.cat([start[..., None, :], p.xy], -2)[now]
    step = torch.diff(pts, dim=-2).norm(dim=-1)
    assert torch.allclose(step, (0.5 * (v[:, 1:] + v[:, :-1])).abs() * b.dt, atol=1e-3)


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
        dataclasses.replace(TINY, mode_supervision=False),
    ):
        with pytest.raises(RuntimeError):
            build(cfg).load_state_dict(torch.load(path, weights_only=True))


def test_batch_settings_are_checked(model):
    b = collate([scene_two()])
    wrong = CTT(TINY, lane_points=20, num_hist=NUM_HIST, num_fut=NUM_FUT + 1, dt=DT)
    with pytest.raises(ValueError, match="built for"):
        wrong.predict(b)


# ---------------------------------------------------------------------- 10. determinism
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


# ------------------------------------------------------------------------ ablation
def test_no_dynamics_ablation(batch):
    model = build(dataclasses.replace(TINY, use_dynamics=False))
    total, terms = model.loss(batch)
    assert math.isfinite(total.item()) and all(math.isfinite(v) for v in terms.values())
    total.backward()
    p = model.eval().predict(batch)
    check_prediction(p, batch.batch_size, K, batch.num_agents, batch.num_lanes, NUM_FUT)
    # headings and speeds describe the decoded position increments
    c = batch.current
    start = batch.agent_xy[:, None, :, c].expand(-1, K, -1, -1)
    d = torch.diff(torch.cat([start[..., None, :], p.xy], -2), dim=-2)
    assert torch.allclose(d.norm(dim=-1), p.speed * batch.dt, atol=1e-3)
    assert torch.allclose(
        wrap_angle(torch.atan2(d[..., 1], d[..., 0]) - p.heading),
        torch.zeros_like(p.heading),
        atol=1e-3,
    )

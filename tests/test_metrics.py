import dataclasses
import math

import pytest
import torch
from helpers import DT, LANE_Y, NUM_FUT, NUM_HIST, make_scene, track

from ctt_rl.geometry import collisions
from ctt_rl.metrics import METRIC_KEYS, MetricAccumulator, constant_velocity
from ctt_rl.model.types import Prediction
from ctt_rl.modes import label_scene_modes, relabel
from ctt_rl.scene import SceneBatch, collate

RIGHT, MIDDLE, LEFT = 0, 1, 2
C = NUM_HIST - 1
ONE = (
    "a2l_acc",
    "a2a_acc",
    "sm_acc",
    "sm_ml_correct",
    "sm_cover",
    "a2l_ml_correct",
    "a2l_cover",
    "a2a_ml_correct",
    "a2a_cover",
    "a2l_consistency",
    "a2a_consistency",
    "sm_ml_correct_agent",
    "sm_cover_agent",
    "a2l_consistency_cell",
)


def batch_of(*tracks: torch.Tensor) -> SceneBatch:
    return collate([make_scene(torch.stack(tracks))])


def free_scene() -> SceneBatch:
    """Three cars in three lanes, never close to each other."""
    return batch_of(
        track(0, LANE_Y[RIGHT], 20.0),
        track(30, LANE_Y[MIDDLE], 18.0),
        track(-20, LANE_Y[LEFT], 22.0),
    )


def lane_change_scene() -> SceneBatch:
    """Agent 0 changes from the middle to the left lane; agent 1 keeps the right lane."""
    return batch_of(track(0, LANE_Y[MIDDLE], 20.0, dy_total=3.5), track(60, LANE_Y[RIGHT], 20.0))


def one_hot_prediction(
    batch: SceneBatch,
    xy: torch.Tensor,
    heading: torch.Tensor,
    speed: torch.Tensor,
    log_prob: torch.Tensor,
    marginal_mode: int = 0,
) -> Prediction:
    """A prediction whose factors are the labels of its own trajectories (B, K, ...)."""
    modes = relabel(batch, xy, heading, speed)
    m = batch.num_lanes
    return Prediction(
        final_lane=modes.final_lane,
        a2a=modes.a2a,
        log_prob=log_prob,
        mode_valid=torch.ones_like(log_prob, dtype=torch.bool),
        xy=xy,
        heading=heading,
        speed=speed,
        a2l_marginal=torch.nn.functional.one_hot(modes.final_lane[:, marginal_mode], m + 1).float(),
        a2a_marginal=torch.nn.functional.one_hot(modes.a2a[:, marginal_mode], 3).float(),
    )


def gt_future(batch: SceneBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return (
        batch.agent_xy[:, None, :, C + 1 :],
        batch.agent_heading[:, None, :, C + 1 :],
        batch.agent_speed[:, None, :, C + 1 :],
    )


def gt_prediction(batch: SceneBatch) -> Prediction:
    gt = label_scene_modes(batch)
    xy, h, v = gt_future(batch)
    m = batch.num_lanes
    return Prediction(
        final_lane=gt.final_lane[:, None],
        a2a=gt.a2a[:, None],
        log_prob=torch.zeros(batch.batch_size, 1),
        mode_valid=torch.ones(batch.batch_size, 1, dtype=torch.bool),
        xy=xy,
        heading=h,
        speed=v,
        a2l_marginal=torch.nn.functional.one_hot(gt.final_lane, m + 1).float(),
        a2a_marginal=torch.nn.functional.one_hot(gt.a2a, 3).float(),
    )


def two_mode_prediction(batch: SceneBatch, ml_first: bool) -> Prediction:
    """GT future and the GT future shifted 2 m to the left (+y) at every frame."""
    xy, h, v = gt_future(batch)
    shifted = xy + torch.tensor([0.0, 2.0])
    lp = torch.tensor([math.log(0.7), math.log(0.3)])
    lp = (lp if ml_first else lp.flip(0)).expand(batch.batch_size, 2)
    return one_hot_prediction(
        batch,
        torch.cat([xy, shifted], 1),
        torch.cat([h, h], 1),
        torch.cat([v, v], 1),
        lp,
        marginal_mode=0 if ml_first else 1,
    )


def metrics(batch: SceneBatch, pred: Prediction) -> dict[str, float]:
    acc = MetricAccumulator()
    acc.update(batch, pred)
    return acc.compute()


# ---------------------------------------------------------------------------- collisions
def boxes(centres, headings, length=4.5, width=1.8, valid=None):
    xy = torch.tensor(centres, dtype=torch.float32)[:, None]  # (N, 1, 2)
    h = torch.tensor(headings, dtype=torch.float32)[:, None]
    n = xy.shape[0]
    v = torch.ones(n, dtype=torch.bool) if valid is None else torch.tensor(valid)
    return collisions(xy, h, torch.full((n,), float(length)), torch.full((n,), float(width)), v)


def test_collision_head_on_overlap():
    assert boxes([[0, 0], [4.0, 0]], [0.0, math.pi]).tolist() == [True, True]
    assert boxes([[0, 0], [4.6, 0]], [0.0, math.pi]).tolist() == [False, False]


def test_collision_side_by_side_gap():
    # widths 1.8: centres 2.3 m apart laterally leave a 0.5 m gap
    assert boxes([[0, 0], [1.0, 2.3]], [0.0, 0.0]).tolist() == [False, False]
    assert boxes([[0, 0], [1.0, 1.7]], [0.0, 0.0]).tolist() == [True, True]


def test_collision_rotated_corners():
    r = math.pi / 4
    half_diag = math.sqrt(2)
    # 2x2 squares; B rotated 45 deg on A's diagonal: its edge x + y = 2c - sqrt2 meets A's
    # corner (1, 1) at c = 1 + sqrt2 / 2 = 1.707 (an axis-aligned check would overlap
    # up to c = 2.41)
    kw = {"length": 2.0, "width": 2.0}
    assert boxes([[0, 0], [1.65, 1.65]], [0.0, r], **kw).tolist() == [True, True]
    assert boxes([[0, 0], [1.76, 1.76]], [0.0, r], **kw).tolist() == [False, False]
    # B's corner pointing at A's edge: overlap iff c < 1 + sqrt2
    assert boxes([[0, 0], [1 + half_diag - 0.05, 0]], [0.0, r], **kw).tolist() == [True, True]
    assert boxes([[0, 0], [1 + half_diag + 0.05, 0]], [0.0, r], **kw).tolist() == [False, False]


def test_collision_masks_and_batching():
    # the third box overlaps the first but is invalid
    assert boxes([[0, 0], [0, 5], [1, 0]], [0, 0, 0], valid=[True, True, False]).tolist() == [
        False,
        False,
        False,
    ]
    # per-frame validity and leading dims: (B=2, N=2, Tf=2)
    xy = torch.tensor([[[0.0, 0], [0, 0]], [[3.0, 0], [10, 0]]]).expand(2, 2, 2, 2)
    h = torch.zeros(2, 2, 2)
    fv = torch.tensor([[[True, True], [True, True]], [[False, True], [True, True]]])
    out = collisions(xy, h, torch.full((2, 2), 4.5), torch.full((2, 2), 1.8), fv)
    assert out.tolist() == [[True, True], [False, False]]


def test_collision_broad_phase_changes_no_answer():
    """Testing only pairs whose circumscribed circles meet gives the all-pairs answer, on
    dense random boxes (many touching, most apart) with leading dims and invalid frames."""
    g = torch.Generator().manual_seed(0)
    b, k, n, tf = 3, 2, 12, 4
    xy = torch.rand(b, k, n, tf, 2, generator=g) * torch.tensor([40.0, 8.0])
    h = (torch.rand(b, k, n, tf, generator=g) - 0.5) * 2 * math.pi
    length = 3 + 3 * torch.rand(b, k, n, generator=g)
    width = 1.5 + torch.rand(b, k, n, generator=g)
    valid = torch.rand(b, k, n, tf, generator=g) > 0.1
    fast = collisions(xy, h, length, width, valid)
    ref = collisions(xy, h, length, width, valid, broad_phase=False)
    assert fast.shape == (b, k, n)
    assert torch.equal(fast, ref)
    assert 0 < int(ref.sum()) < ref.numel()  # some hit, some do not


# ---------------------------------------------------------------------------- relabel / CV
def test_relabel_of_gt_future_is_gt():
    b = collate([free_scene(), lane_change_scene()])
    gt = label_scene_modes(b)
    xy, h, v = gt_future(b)
    full = relabel(b, xy[:, 0], h[:, 0], v[:, 0])
    assert torch.equal(full.final_lane, gt.final_lane)
    assert torch.equal(full.a2a, gt.a2a)
    assert torch.equal(full.a2l_hist, gt.a2l_hist)
    folded = relabel(
        b,
        xy.expand(-1, 3, -1, -1, -1),
        h.expand(-1, 3, -1, -1),
        v.expand(-1, 3, -1, -1),
        history=False,
    )
    assert folded.final_lane.shape == (2, 3, 3) and folded.a2a.shape == (2, 3, 3, 3)
    assert torch.equal(folded.final_lane, gt.final_lane[:, None].expand(-1, 3, -1))
    assert torch.equal(folded.a2a, gt.a2a[:, None].expand(-1, 3, -1, -1))
    assert folded.a2l_hist.shape[3] == 1
    with pytest.raises(ValueError):
        relabel(b, xy[:, 0, :, :-1], h[:, 0, :, :-1], v[:, 0, :, :-1])


def test_constant_velocity_prediction():
    b = lane_change_scene()
    p = constant_velocity(b)
    assert p.xy.shape == (1, 1, 2, NUM_FUT, 2) and p.log_prob.shape == (1, 1)
    k = torch.arange(1, NUM_FUT + 1) * 0.2
    assert torch.allclose(p.xy[0, 0, 0, :, 0], 20.0 * k, atol=1e-3)
    assert torch.allclose(p.xy[0, 0, 0, :, 1], torch.full((NUM_FUT,), LANE_Y[MIDDLE]), atol=1e-4)
    assert p.final_lane[0, 0].tolist() == [MIDDLE, RIGHT]
    assert p.a2l_marginal.argmax(-1)[0].tolist() == [MIDDLE, RIGHT]


# ---------------------------------------------------------------------------- accumulator
def test_perfect_prediction():
    b = free_scene()
    out = metrics(b, gt_prediction(b))
    assert list(out) == list(METRIC_KEYS)
    for key in ("ml_ade", "min_ade", "ml_fde", "min_fde"):
        assert out[key] == pytest.approx(0.0, abs=1e-5), key
    for key in ONE:
        assert out[key] == 1.0, key
    assert out["collision_ml"] == 0.0 and out["collision_all"] == 0.0
    assert out["collision_ml_pair"] == 0.0 and out["collision_all_pair"] == 0.0
    assert out["diversity"] == 0.0 and out["distinct_modes"] == 1.0 and out["scenes"] == 1.0


@pytest.mark.parametrize("ml_first", [True, False])
def test_second_mode_shifted_laterally(ml_first):
    b = free_scene()
    out = metrics(b, two_mode_prediction(b, ml_first))
    assert out["min_ade"] == pytest.approx(0.0, abs=1e-5)
    assert out["min_fde"] == pytest.approx(0.0, abs=1e-5)
    ml_err = 0.0 if ml_first else 2.0
    assert out["ml_ade"] == pytest.approx(ml_err, abs=1e-5)
    assert out["ml_fde"] == pytest.approx(ml_err, abs=1e-5)
    assert out["diversity"] == pytest.approx(2.0, abs=1e-5)
    # 2 m to the left ends every agent on another lane (or none): two distinct modes
    assert out["distinct_modes"] == 2.0
    assert out["sm_cover"] == 1.0 and out["a2l_cover"] == 1.0 and out["a2a_cover"] == 1.0
    assert out["a2l_consistency"] == 1.0 and out["a2a_consistency"] == 1.0
    assert out["sm_ml_correct"] == float(ml_first)
    assert out["a2l_ml_correct"] == float(ml_first)
    assert out["a2a_ml_correct"] == 1.0  # a common shift keeps the homotopy
    assert out["sm_acc"] == float(ml_first) and out["a2l_acc"] == float(ml_first)
    # per agent: every agent's lane is wrong in the shifted mode
    assert out["sm_ml_correct_agent"] == float(ml_first) and out["sm_cover_agent"] == 1.0


def test_constant_velocity_on_lane_change():
    b = lane_change_scene()
    out = metrics(b, constant_velocity(b))
    # agent 0: lateral error 1.75 (1 - cos(pi k / 20)), k = 1..20; sum_k cos = -1
    ade0 = 1.75 * (1 + 1 / NUM_FUT)
    assert out["ml_fde"] == pytest.approx(3.5 / 2, abs=1e-3)  # agent 1 is exact
    assert out["ml_ade"] == pytest.approx(ade0 / 2, abs=1e-3)
    assert out["min_fde"] == out["ml_fde"] and out["min_ade"] == out["ml_ade"]
    assert out["a2l_ml_correct"] == 0.5 and out["a2l_cover"] == 0.5 and out["a2l_acc"] == 0.5
    assert out["sm_ml_correct"] == 0.0 and out["sm_cover"] == 0.0 and out["sm_acc"] == 0.0
    # per agent (the reference's count): agent 1's scene mode is right, agent 0's is not
    assert out["sm_ml_correct_agent"] == 0.5 and out["sm_cover_agent"] == 0.5
    assert out["a2a_ml_correct"] == 1.0
    assert out["a2l_consistency"] == 1.0 and out["a2a_consistency"] == 1.0
    assert out["collision_ml"] == 0.0

    single = batch_of(track(0, LANE_Y[MIDDLE], 20.0, dy_total=3.5))
    out1 = metrics(single, constant_velocity(single))
    assert out1["ml_fde"] == pytest.approx(3.5, abs=1e-3)
    assert out1["ml_ade"] == pytest.approx(ade0, abs=1e-3)
    assert out1["a2l_ml_correct"] == 0.0


def test_collision_head_on_agents():
    b = batch_of(track(0, LANE_Y[MIDDLE], 20.0), track(60, LANE_Y[MIDDLE], -20.0))
    pred = constant_velocity(b)
    out = metrics(b, pred)
    assert out["collision_ml"] == 1.0 and out["collision_all"] == 1.0
    # per (pair, frame): aligned boxes in one lane overlap while the centres are less
    # than a length (4.5 m) apart
    gap = (pred.xy[0, 0, 1, :, 0] - pred.xy[0, 0, 0, :, 0]).abs()
    frames = float((gap < 4.5).sum())
    assert 0 < frames < NUM_FUT
    assert out["collision_ml_pair"] == pytest.approx(frames / NUM_FUT)
    assert out["collision_all_pair"] == out["collision_ml_pair"]


def test_consistency_per_agent_and_per_lane_cell():
    """A mode whose final-lane token disagrees with its trajectory for one of three
    agents: 2/3 per agent; per (agent, lane) cell two of the 3 × (M + 1) disagree."""
    b = free_scene()
    p = gt_prediction(b)
    lane = p.final_lane.clone()
    lane[0, 0, 0] = (lane[0, 0, 0] + 1) % b.num_lanes
    out = metrics(b, Prediction(**{**p.__dict__, "final_lane": lane}))
    cells = 3 * (int(b.lane_valid.sum()) + 1)
    assert out["a2l_consistency"] == pytest.approx(2 / 3)
    assert out["a2l_consistency_cell"] == pytest.approx((cells - 2) / cells)


def test_invalid_modes_and_agents_are_ignored():
    b = free_scene()
    p = two_mode_prediction(b, ml_first=True)
    # mode 1 is invalid and garbage; agent 2 is not valid now and its prediction garbage
    valid = torch.tensor([[True, False]])
    xy = p.xy.clone()
    xy[:, 1] = 1e4
    b = b.replace(agent_valid=b.agent_valid.clone().index_fill_(1, torch.tensor([2]), False))
    xy[:, :, 2] = torch.nan
    p = Prediction(
        **{
            **p.__dict__,
            "mode_valid": valid,
            "xy": xy,
            "log_prob": torch.tensor([[0.0, -math.inf]]),
        }
    )
    out = metrics(b, p)
    assert out["ml_ade"] == pytest.approx(0.0, abs=1e-5)
    assert out["min_ade"] == pytest.approx(0.0, abs=1e-5)
    assert out["diversity"] == 0.0 and out["distinct_modes"] == 1.0
    assert out["collision_all"] == 0.0
    for key in ONE:
        assert out[key] == 1.0, key


def test_accumulation_over_batches_equals_one_batch():
    s1, s2 = free_scene(), lane_change_scene()  # 3 and 2 agents: padded when collated

    def pred(b: SceneBatch) -> Prediction:
        cv = constant_velocity(b)
        xy = torch.cat([cv.xy, cv.xy + torch.tensor([0.5, -1.0])], 1)
        h, v = torch.cat([cv.heading] * 2, 1), torch.cat([cv.speed] * 2, 1)
        lp = torch.tensor([math.log(0.4), math.log(0.6)]).expand(b.batch_size, 2)
        return one_hot_prediction(b, xy, h, v, lp)

    split = MetricAccumulator()
    split.update(s1, pred(s1))
    split.update(s2, pred(s2))
    both = collate([s1, s2])
    joint = MetricAccumulator()
    joint.update(both, pred(both), label_scene_modes(both))
    a, j = split.compute(), joint.compute()
    assert a["scenes"] == 2.0
    for key in METRIC_KEYS:
        assert a[key] == pytest.approx(j[key], abs=1e-6, nan_ok=True), key
    joint.reset()
    assert joint.compute()["scenes"] == 0.0 and math.isnan(joint.compute()["ml_ade"])


def test_relabel_is_differentiable():
    b = lane_change_scene()
    xy, h, v = gt_future(b)
    xy, h = xy.clone().requires_grad_(), h.clone().requires_grad_()
    modes = relabel(b, xy, h, v, history=False)
    (modes.final_lane_margins[..., LEFT].sum() + modes.a2a_theta[..., 0, 1].sum()).backward()
    assert h.grad[0, 0, 0, -1].abs() > 0  # final-lane margin <- final heading
    assert xy.grad[0, 0, :, 1:].abs().sum() > 0  # homotopy winding <- positions


def test_along_and_cross_track_errors_by_speed_bin():
    b = free_scene()  # three cars heading +x at 20, 18 and 22 m/s
    xy, h, v = gt_future(b)
    ahead_left = xy + torch.tensor([1.5, -0.5])  # 1.5 m ahead, 0.5 m to the right
    pred = one_hot_prediction(b, ahead_left, h, v, torch.zeros(1, 1))
    out = metrics(b, pred)
    assert out["ml_along"] == pytest.approx(1.5, abs=1e-5)
    assert out["ml_cross"] == pytest.approx(0.5, abs=1e-5)
    assert out["ml_along_15_25"] == pytest.approx(1.5, abs=1e-5)
    assert out["ml_cross_15_25"] == pytest.approx(0.5, abs=1e-5)
    for lo, hi in ((0, 4), (4, 8), (8, 15)):
        assert math.isnan(out[f"ml_along_{lo}_{hi}"]) and math.isnan(out[f"ml_cross_{lo}_{hi}"])
    assert math.isnan(out["ml_along_25_inf"])
    # its factors are its own trajectories' labels: it ends where it claims
    assert out["ml_claimed_lane"] == 1.0
    # a mode that claims another final lane than its path reaches
    wrong = dataclasses.replace(pred, final_lane=(pred.final_lane + 1) % (b.num_lanes + 1))
    assert metrics(b, wrong)["ml_claimed_lane"] == 0.0


def test_constant_velocity_runs_ahead_of_a_braking_car():
    # one car at 20 m/s that brakes at 2 m/s^2 from the current frame on: x = 20 t - t^2
    t = (torch.arange(NUM_HIST + NUM_FUT, dtype=torch.float64) - (NUM_HIST - 1)) * DT
    x = 20.0 * t - torch.where(t > 0, t**2, torch.zeros_like(t))
    b = batch_of(torch.stack([x, torch.full_like(x, LANE_Y[RIGHT])], -1))
    out = metrics(b, constant_velocity(b))
    fut = t[NUM_HIST:]
    assert out["ml_along"] == pytest.approx(float((fut**2).mean()), rel=1e-4)  # a t^2 / 2
    assert out["ml_cross"] == pytest.approx(0.0, abs=1e-4)
    assert out["ml_along_15_25"] == pytest.approx(out["ml_along"], rel=1e-9)

import math

import pytest
import torch
from helpers import LANE_Y, NUM_FUT, NUM_HIST, make_scene, rigid, straight_lanes, track

from ctt_rl.data.stats import lane_changed
from ctt_rl.modes import (
    A2L,
    Homotopy,
    a2l_margins,
    final_lane_mode,
    homotopy,
    label_scene_modes,
    lane_continuation,
)
from ctt_rl.scene import LaneRelation, collate

RIGHT, MIDDLE, LEFT = 0, 1, 2


def scene_of(*tracks: torch.Tensor, **kw):
    return make_scene(torch.stack(tracks), **kw)


def test_staying_in_lane_is_on_that_lane():
    s = scene_of(track(0, LANE_Y[MIDDLE], 20.0))
    m = label_scene_modes(s)
    assert int(m.final_lane[0]) == MIDDLE
    assert int(m.current_lane[0]) == MIDDLE
    assert (m.a2l_hist[0, :, MIDDLE] == A2L.ON).all()
    assert bool(m.final_valid[0])
    changed, counted = lane_changed(collate([s]), label_scene_modes(collate([s])))
    assert counted.all() and not changed.any()


def test_lane_change_left_ends_on_left_lane():
    s = scene_of(track(0, LANE_Y[MIDDLE], 20.0, dy_total=3.5))
    m = label_scene_modes(s)
    assert int(m.current_lane[0]) == MIDDLE
    assert int(m.final_lane[0]) == LEFT
    # seen from the agent at the start, the left lane is LEFTOF, the right lane RIGHTOF
    assert int(m.a2l_hist[0, -1, LEFT]) == A2L.LEFTOF
    assert int(m.a2l_hist[0, -1, RIGHT]) == A2L.RIGHTOF
    b = collate([s])
    changed, _ = lane_changed(b, label_scene_modes(b))
    assert bool(changed[0, 0])


def test_lane_change_right():
    m = label_scene_modes(scene_of(track(0, LANE_Y[MIDDLE], 20.0, dy_total=-3.5)))
    assert int(m.final_lane[0]) == RIGHT


def test_continuation_is_not_a_lane_change():
    # one lane cut into two consecutive segments: ending on the second is no lane change
    pts, _ = straight_lanes(ys=(0.0,), x0=-30, x1=170)
    first = straight_lanes(ys=(0.0,), x0=-30, x1=40)[0]
    second = straight_lanes(ys=(0.0,), x0=40, x1=170)[0]
    rel = torch.tensor([[0, LaneRelation.NEXT], [LaneRelation.PREVIOUS, 0]])
    s = scene_of(track(0, 0.0, 20.0), lanes=(torch.cat([first, second]), rel))
    b = collate([s])
    m = label_scene_modes(b)
    assert int(m.current_lane[0, 0]) == 0 and int(m.final_lane[0, 0]) == 1
    changed, counted = lane_changed(b, m)
    assert bool(counted[0, 0]) and not bool(changed[0, 0])
    assert lane_continuation(rel)[0, 1] and not lane_continuation(rel)[1, 0]


def test_off_road_and_wrong_way_are_null():
    off = track(0, 30.0, 20.0)  # 23 m left of the left lane
    back = track(100, LANE_Y[RIGHT], -20.0)  # driving against the lanes
    m = label_scene_modes(scene_of(off, back))
    assert m.final_lane.tolist() == [3, 3]  # M = 3 means null
    assert int(m.a2l_hist[1, -1, RIGHT]) == A2L.MISALIGN


def test_ahead_and_behind_labels():
    # lanes from x=-30 to 170; an agent at x=-60 has the lanes ahead, at x=200 behind
    early = track(-60 - 8.0 * 0.2 * 5, LANE_Y[MIDDLE], 8.0)
    late = track(200, LANE_Y[MIDDLE], 8.0)
    m = label_scene_modes(scene_of(early, late))
    assert int(m.a2l_hist[0, -1, MIDDLE]) == A2L.AHEAD
    assert int(m.a2l_hist[1, -1, MIDDLE]) == A2L.BEHIND


def test_overtaking_on_the_left_is_cw_being_overtaken_is_ccw():
    # i drives in the left lane, j in the middle lane (to i's right)
    i_fast = track(-20, LANE_Y[LEFT], 30.0)
    j_slow = track(0, LANE_Y[MIDDLE], 20.0)
    m = label_scene_modes(scene_of(i_fast, j_slow))
    assert int(m.a2a[0, 1]) == Homotopy.CW
    assert float(m.a2a_theta[0, 1]) < -math.pi / 6
    # same lanes, the car on the right is faster and gets ahead: counterclockwise
    i_slow = track(0, LANE_Y[LEFT], 20.0)
    j_fast = track(-20, LANE_Y[MIDDLE], 30.0)
    m = label_scene_modes(scene_of(i_slow, j_fast))
    assert int(m.a2a[0, 1]) == Homotopy.CCW


def test_parallel_driving_and_following_are_s():
    a = track(0, LANE_Y[LEFT], 25.0)
    b = track(2, LANE_Y[MIDDLE], 25.0)
    c = track(-30, LANE_Y[MIDDLE], 25.0)
    m = label_scene_modes(scene_of(a, b, c))
    assert (m.a2a == Homotopy.S).all()
    assert m.a2a_valid[0, 1] and m.a2a_valid[1, 2] and not m.a2a_valid[0, 0]


def test_a2a_is_symmetric_with_s_diagonal():
    g = torch.Generator().manual_seed(0)
    n = 7
    xy = torch.stack(
        [track(float(x), float(y), float(v)) for x, y, v in torch.rand(n, 3, generator=g) * 40]
    )
    xy = xy + torch.randn(xy.shape, generator=g, dtype=xy.dtype).cumsum(1) * 0.5
    m = label_scene_modes(make_scene(xy))
    assert torch.equal(m.a2a, m.a2a.T)
    assert torch.allclose(m.a2a_theta, m.a2a_theta.T, atol=1e-5)
    assert (m.a2a.diagonal() == Homotopy.S).all()
    assert set(m.a2a.unique().tolist()) - {0} != set()  # something else than S happens


def test_invalid_steps_are_masked():
    i_fast = track(-20, LANE_Y[LEFT], 30.0)
    j_slow = track(0, LANE_Y[MIDDLE], 20.0)
    valid = torch.ones(2, NUM_HIST + NUM_FUT, dtype=torch.bool)
    # j is unobserved for most of the future; padding zeros must not count
    valid[1, NUM_HIST + 2 :] = False
    m = label_scene_modes(scene_of(i_fast, j_slow, valid=valid))
    theta_short = float(m.a2a_theta[0, 1])
    full = label_scene_modes(scene_of(i_fast, j_slow))
    assert abs(theta_short) < abs(float(full.a2a_theta[0, 1]))
    assert int(m.a2a[0, 1]) == Homotopy.S
    # its final lane is where it was last seen
    assert int(m.final_lane[1]) == MIDDLE and bool(m.final_valid[1])
    # an agent with no valid future has no final-lane label
    valid[1, NUM_HIST:] = False
    m = label_scene_modes(scene_of(i_fast, j_slow, valid=valid))
    assert not bool(m.final_valid[1]) and int(m.final_lane[1]) == 3
    assert not bool(m.a2a_valid[0, 1]) and int(m.a2a[0, 1]) == Homotopy.S
    # history frames that are invalid are NOTON
    valid[0, :3] = False
    m = label_scene_modes(scene_of(i_fast, j_slow, valid=valid))
    assert (m.a2l_hist[0, :3] == A2L.NOTON).all()


def test_padded_lanes_are_never_chosen():
    s = scene_of(track(0, LANE_Y[MIDDLE], 20.0))
    valid = s.lane_valid.clone()
    valid[MIDDLE] = False
    m = label_scene_modes(s.replace(lane_valid=valid))
    assert int(m.final_lane[0]) == 3
    assert (m.a2l_hist[0, :, MIDDLE] == A2L.NOTON).all()


@pytest.mark.parametrize(
    "angle,shift", [(0.7, (10.0, -5.0)), (-2.5, (-300.0, 1e3)), (math.pi, (0, 0))]
)
def test_rigid_motion_leaves_labels_unchanged(angle, shift):
    tracks = [
        track(-20, LANE_Y[LEFT], 30.0),
        track(0, LANE_Y[MIDDLE], 20.0, dy_total=3.5),
        track(10, LANE_Y[RIGHT], 22.0),
        track(-15, LANE_Y[RIGHT], 28.0, dy_total=3.5),
    ]
    s = scene_of(*tracks)
    a, b = label_scene_modes(s), label_scene_modes(rigid(s, angle, shift))
    assert torch.equal(a.final_lane, b.final_lane)
    assert torch.equal(a.current_lane, b.current_lane)
    assert torch.equal(a.a2l_hist, b.a2l_hist)
    assert torch.equal(a.a2a, b.a2a)
    assert torch.allclose(a.a2a_theta, b.a2a_theta, atol=1e-4)
    assert torch.allclose(a.final_lane_margins, b.final_lane_margins, atol=1e-3)


def test_batched_labels_equal_single():
    s1 = scene_of(track(0, LANE_Y[MIDDLE], 20.0, dy_total=3.5), track(-20, LANE_Y[LEFT], 30.0))
    s2 = scene_of(track(0, LANE_Y[RIGHT], 20.0))
    b = collate([s1, s2])
    mb = label_scene_modes(b)
    for k, s in enumerate([s1, s2]):
        m = label_scene_modes(s)
        n = s.num_agents
        assert torch.equal(mb.final_lane[k, :n], m.final_lane)
        assert torch.equal(mb.a2a[k, :n, :n], m.a2a)


def test_final_lane_mode_margins():
    on = torch.tensor([[0.5, 0.2, -1.0], [-0.3, -0.1, -2.0], [0.4, 0.4, 0.0]])
    labels, margins = final_lane_mode(on)
    assert labels[0] == 0 and margins[0, 0] == pytest.approx(0.3)  # 0.5 - 0.2
    assert labels[1] == 3 and margins[1, 3] == pytest.approx(0.1)  # null
    assert margins[2, 0] == pytest.approx(0.0)  # a tie is not a clear ON


def test_margins_are_differentiable_gradcheck():
    lanes, _ = straight_lanes()
    lane_xy = lanes[..., :2].double()
    valid = torch.ones(3, dtype=torch.bool)
    g = torch.Generator().manual_seed(1)
    xy = torch.rand(2, 4, 2, generator=g, dtype=torch.float64) * torch.tensor([50.0, 8.0])
    heading = torch.rand(2, 4, generator=g, dtype=torch.float64) * 0.4 - 0.2

    def a2l(xy, heading):
        return a2l_margins(xy, heading, lane_xy, valid)

    assert torch.autograd.gradcheck(a2l, (xy.requires_grad_(), heading.requires_grad_()))

    traj = torch.stack([track(-20, 7.0, 30.0), track(0, 3.5, 20.0)]).double()[:, NUM_HIST - 1 :]
    traj = traj + torch.randn(traj.shape, generator=g, dtype=torch.float64) * 0.1
    tvalid = torch.ones(traj.shape[:2], dtype=torch.bool)

    def hom(xy):
        return homotopy(xy, tvalid)[1]

    assert torch.autograd.gradcheck(hom, (traj.requires_grad_(),))
    # and the gradient of the conditioned class's margin is non-zero
    traj.grad = None
    hom(traj)[0, 1, Homotopy.CW].backward()
    assert traj.grad.abs().sum() > 0


def test_a_scene_without_future_frames_has_no_final_lane():
    xy = torch.stack([track(0, LANE_Y[MIDDLE], 20.0), track(-30, LANE_Y[LEFT], 22.0)])
    t = NUM_HIST  # history only
    s = make_scene(xy[:, :t], num_hist=t)
    for scene in (s, collate([s, s])):
        m = label_scene_modes(scene)
        m_lanes = scene.num_lanes
        assert not m.final_valid.any() and (m.final_lane == m_lanes).all()
        assert (m.current_lane[..., 0] == MIDDLE).all()  # the history is still labelled
        assert (m.a2a == Homotopy.S).all() and not m.a2a_valid.any()

"""Lane paths and ``trajectory`` / ``meta`` plans (``ctt_rl.envs.lane_plans``) with known
answers on a straight hand-built road: the speed ramp, the lateral blend, the walk onto
successor segments, ``plan_action`` giving back the action of a path it can express,
meta lane and speed changes, finished agents keeping their plans, ``ego_plan`` checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import straight_road_start

from ctt_rl.envs.config import META_SPEED_STEP, EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.lane_plans import (
    PLAN_LATERAL_GRID,
    action_plan,
    check_ego_plan,
    lane_path,
    plan_action,
    retime_plan,
    set_controlled_plan,
)
from ctt_rl.envs.lane_window import aligned_lane
from ctt_rl.envs.models import shared_model

torch.set_num_threads(1)

FAST = {"num_agents": 8, "num_modes": 2}
DT, TF = 0.2, 20


def _straight_core(
    cars: list[tuple[float, float, float]], action_type: str = "trajectory", **kw
) -> DrivingCore:
    """IDM traffic on the straight two-lane road of ``straight_road_start`` (y = 0, 3.5)."""
    cfg = EnvConfig(scenario="highway", action_type=action_type, traffic="idm", **kw)
    core = DrivingCore(cfg, 1)
    core.reset([np.random.default_rng(0)], starts=[straight_road_start(cars)])
    return core


def test_lane_path_ramps_the_speed_and_blends_to_the_lateral_target() -> None:
    # the ego at x = 25 m on the right lane (y = 0) at 10 m/s; its lane segment ends at
    # x = 50 m, so the path walks on to the next segment along the NEXT chain
    core = _straight_core([(25.0, 0.0, 10.0)], num_agents=2)
    st = core.state
    lane, has = aligned_lane(st, 1)
    assert has.all()
    target = torch.tensor([[14.0]])
    xy, speed = lane_path(st, lane, torch.tensor([[1.75]]), target, num_fut=TF, dt=DT)
    assert xy.shape == (1, 1, TF, 2) and speed.shape == (1, 1, TF)
    steps = torch.arange(1, TF + 1, dtype=torch.float32)
    want_speed = (10.0 + 2.0 * DT * steps).clamp(max=14.0)  # 2 m/s², reached at step 10
    torch.testing.assert_close(speed[0, 0], want_speed, atol=1e-5, rtol=0)
    dist = torch.cumsum(want_speed * DT, 0) + 1e-3 * steps  # the path's arc length
    torch.testing.assert_close(xy[0, 0, :, 0], 25.0 + dist, atol=1e-3, rtol=0)
    assert float(xy[0, 0, -1, 0]) > 75.0  # 52 m in 4 s: past the segment's end
    # lateral: smoothstep from 0 to 1.75 m over max(15 m, 2 s x 10 m/s) = 20 m
    w = (dist / 20.0).clamp(0, 1)
    torch.testing.assert_close(xy[0, 0, :, 1], 1.75 * w * w * (3 - 2 * w), atol=1e-4, rtol=0)
    assert float(xy[0, 0, -1, 1]) == pytest.approx(1.75, abs=1e-5)  # the target reached
    # several lateral targets at once share the longitudinal part
    many, speed2 = lane_path(
        st, lane, torch.tensor([0.0, 1.75, -1.0])[:, None, None], target, num_fut=TF, dt=DT
    )
    assert many.shape == (3, 1, 1, TF, 2) and torch.equal(speed2, speed)
    torch.testing.assert_close(many[1], xy, atol=1e-6, rtol=0)
    torch.testing.assert_close(many[:, 0, 0, -1, 1], torch.tensor([0.0, 1.75, -1.0]))


def test_lane_path_slows_down_and_never_reverses() -> None:
    core = _straight_core([(0.0, 0.0, 3.0)], num_agents=2)
    st = core.state
    lane, _ = aligned_lane(st, 1)
    xy, speed = lane_path(st, lane, torch.zeros(1, 1), torch.zeros(1, 1), num_fut=TF, dt=DT)
    want = (3.0 - 2.0 * DT * torch.arange(1, TF + 1)).clamp_min(0)
    torch.testing.assert_close(speed[0, 0], want, atol=1e-5, rtol=0)
    assert (xy[0, 0, 1:, 0] > xy[0, 0, :-1, 0]).all()  # strictly on (1 mm per step)
    # 2.6, 2.2, ..., 0.2 m/s for 0.2 s each, then standing: 1.96 m (+ 1 mm a point)
    assert float(xy[0, 0, -1, 0]) == pytest.approx(1.96 + 1e-3 * TF, abs=1e-4)


@pytest.mark.parametrize(("dv", "lateral"), [(1.5, 0.3), (-1.0, -0.2), (0.0, 0.0), (0.5, 1.0)])
def test_plan_action_of_an_expressible_path_is_its_own_action(dv: float, lateral: float) -> None:
    core = _straight_core([(0.0, 0.0, 12.0), (60.0, 3.5, 12.0)], num_agents=2)
    st, cfg = core.state, core.cfg
    lane, _ = aligned_lane(st, 1)
    top = 1.2 * cfg.spec.ref_speed
    # a target speed the 2 m/s² ramp reaches within the decision, a lateral on the grid
    v_target = torch.tensor([[12.0 + dv]])
    xy, sp = lane_path(st, lane, torch.tensor([[lateral * 3.5]]), v_target, num_fut=TF, dt=DT)
    act, err = plan_action(st, xy, sp, cfg, TF)
    torch.testing.assert_close(act[0, 0, 0], 2 * v_target[0, 0] / top - 1, atol=1e-5, rtol=0)
    assert float(act[0, 0, 1]) == pytest.approx(lateral, abs=1e-6)
    assert float(err[0, 0]) < 1e-3
    # executing that action gives the same path back
    pxy, psp, _ = action_plan(st, core.episode, act.numpy(), cfg, TF)
    torch.testing.assert_close(pxy, xy, atol=1e-3, rtol=0)
    torch.testing.assert_close(psp, sp, atol=1e-4, rtol=0)


def test_plan_action_of_a_path_between_grid_values_takes_the_nearest() -> None:
    core = _straight_core([(0.0, 0.0, 12.0)], num_agents=2)
    st, cfg = core.state, core.cfg
    lane, _ = aligned_lane(st, 1)
    step = 2 / (PLAN_LATERAL_GRID - 1)  # 0.1 lane widths
    off = 0.3 + 0.3 * step  # nearer 0.3 than 0.4
    xy, sp = lane_path(
        st, lane, torch.tensor([[off * 3.5]]), torch.tensor([[12.0]]), num_fut=TF, dt=DT
    )
    act, err = plan_action(st, xy, sp, cfg, TF)
    assert float(act[0, 0, 1]) == pytest.approx(0.3, abs=1e-6)
    assert 0 < float(err[0, 0]) < 0.3 * step * 3.5


def test_meta_actions_move_the_target_lane_and_speed() -> None:
    # LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER from the right lane at 10 m/s
    core = _straight_core([(0.0, 0.0, 10.0)], "meta", num_agents=2)
    st, ep, cfg = core.state, core.episode, core.cfg
    here = int(ep.meta_lane[0, 0])
    for a, lane_y, speed in (
        (0, 3.5, 10.0),
        (1, 0.0, 10.0),
        (2, 0.0, 10.0),  # no lane to the right: stays
        (3, 0.0, 10.0 + META_SPEED_STEP),
        (4, 0.0, 10.0 - META_SPEED_STEP),
    ):
        xy, sp, new = action_plan(st, ep, np.array([[a]]), cfg, TF)
        assert float(new.meta_speed[0, 0]) == pytest.approx(speed)
        assert float(xy[0, 0, -1, 1]) == pytest.approx(lane_y, abs=1e-4)
        assert (int(new.meta_lane[0, 0]) == here) == (lane_y == 0.0)
        assert float(sp[0, 0, -1]) == pytest.approx(speed, abs=1e-5)
    top = 1.2 * cfg.spec.ref_speed
    fast = ep.replace(meta_speed=torch.full_like(ep.meta_speed, top))
    _, _, new = action_plan(st, fast, np.array([[3]]), cfg, TF)
    assert float(new.meta_speed[0, 0]) == pytest.approx(top)  # capped


def test_a_finished_agent_keeps_its_plan_and_the_live_ones_take_theirs() -> None:
    core = _straight_core([(0.0, 0.0, 10.0), (0.0, 3.5, 10.0)], num_agents=2, num_controlled=2)
    st, ep = core.state, core.episode
    ep = ep.replace(done=torch.tensor([[True, False]]))
    xy = torch.full((1, 2, TF, 2), 7.0)
    sp = torch.full((1, 2, TF), 3.0)
    new = set_controlled_plan(ep, st, xy, sp)
    assert torch.equal(new.plan_xy[0, 0], ep.plan_xy[0, 0])
    assert torch.equal(new.plan_xy[0, 1], xy[0, 1]) and torch.equal(new.plan_speed[0, 1], sp[0, 1])
    assert torch.equal(new.plan_origin_xy[0, 1], st.xy[0, 1])


def test_check_ego_plan_refuses_other_action_types_and_shapes() -> None:
    shape = (2, 1, TF)
    traj = EnvConfig(action_type="trajectory")
    check_ego_plan(traj, shape, None)
    check_ego_plan(traj, shape, (torch.zeros(2, 1, TF, 2), None))
    check_ego_plan(traj, shape, (None, torch.zeros(2, 1, TF)))
    with pytest.raises(ValueError, match="needs action_type 'trajectory' or 'meta'"):
        check_ego_plan(EnvConfig(action_type="control"), shape, (None, None))
    with pytest.raises(ValueError, match=r"ego_plan xy must be \(2, 1, 20, 2\)"):
        check_ego_plan(traj, shape, (torch.zeros(2, 1, 5, 2), None))
    with pytest.raises(ValueError, match=r"ego_plan speed must be \(2, 1, 20\)"):
        check_ego_plan(traj, shape, (None, torch.zeros(1, 1, TF)))


def _plan_prior_core(b: int = 2) -> DrivingCore:
    cfg = EnvConfig(scenario="merge", action_type="trajectory", plan_prior=True, **FAST)
    core = DrivingCore(cfg, b, model=shared_model(None))
    core.reset([np.random.default_rng(i) for i in range(b)])
    return core


def test_plan_action_recovers_the_action_of_an_expressible_path() -> None:
    core = _plan_prior_core()
    st = core.state
    rows = torch.arange(2)[:, None]
    lane, _ = aligned_lane(st, core.k)
    width = st.lane_width[rows, lane]
    top = 1.2 * core.spec.ref_speed
    # a target speed the 2 m/s² ramp reaches within the decision period, lateral on the grid
    v_target = st.speed[:, :1] + torch.tensor([[1.5], [-1.0]])
    lateral = torch.tensor([[0.3], [-0.2]])
    xy, sp = lane_path(st, lane, lateral * width, v_target, num_fut=core.num_fut, dt=core.cfg.dt)
    act = core.plan_action(xy, sp)
    torch.testing.assert_close(act[..., 0], 2 * v_target / top - 1, atol=1e-5, rtol=0)
    torch.testing.assert_close(act[..., 1], lateral, atol=1e-6, rtol=0)


def test_retime_plan_drives_the_same_path_at_a_pace() -> None:
    """A straight 10 m/s plan at 0.2 s frames (x = 2 t): at pace 1.5 frame t is at x = 3 t,
    past the plan's end too, at 15 m/s; at pace 1 it is the plan, bit for bit."""
    tf = 20
    t = torch.arange(1, tf + 1, dtype=torch.float32)
    xy = torch.stack([2.0 * t, torch.zeros(tf)], -1)[None, None].repeat(1, 2, 1, 1)
    hd = torch.zeros(1, 2, tf)
    sp = torch.full((1, 2, tf), 10.0)
    origin = torch.zeros(1, 2, 2)
    new_xy, new_hd, new_sp = retime_plan(origin, xy, hd, sp, torch.tensor([[1.5, 1.0]]))
    torch.testing.assert_close(new_xy[0, 0, :, 0], 3.0 * t)
    assert torch.equal(new_xy[0, 0, :, 1], torch.zeros(tf))
    torch.testing.assert_close(new_sp[0, 0], torch.full((tf,), 15.0))
    assert torch.equal(new_xy[0, 1], xy[0, 1]) and torch.equal(new_sp[0, 1], sp[0, 1])
    assert torch.equal(new_hd, hd)

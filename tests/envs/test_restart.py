"""``ctt_rl.envs.restart``: which stalled and wrong-way plans are restarted, and how."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import sim_state

from ctt_rl.envs.lane_plans import SPEED_RAMP
from ctt_rl.envs.restart import STALL_DIST, restart_plans, wrong_way_plans

DT = 0.2
TF = 20


def stay_plans(st):
    """``(B, N, Tf, 2)``, ``(B, N, Tf)``: every car stays where it is."""
    xy = st.xy[:, :, None].expand(-1, -1, TF, -1).clone()
    return xy, torch.zeros(*st.xy.shape[:2], TF)


def test_standing_traffic_car_gets_its_lane_path():
    # agent 0 controlled, 1 and 2 standing traffic on the lane at y = 0 (x along it)
    st = sim_state([[0.0, 0.0], [20.0, 0.0], [40.0, 3.5]], 0.0, 0.0)
    xy, sp = stay_plans(st)
    new_xy, new_sp, restarted = restart_plans(st, xy, sp, 1, 10.0, DT)
    assert restarted.tolist() == [[False, True, True]]
    # the controlled agent's plan is untouched
    assert torch.equal(new_xy[:, 0], xy[:, 0]) and torch.equal(new_sp[:, 0], sp[:, 0])
    # the restarted ones ramp from standstill at SPEED_RAMP along their own lanes
    assert new_sp[0, 1, 0].item() == pytest.approx(SPEED_RAMP * DT)
    assert new_sp[0, 1, -1].item() == pytest.approx(min(10.0, SPEED_RAMP * DT * TF))
    assert (new_xy[0, 1, :, 0].diff() > 0).all()
    assert new_xy[0, 1, :, 1].abs().max().item() < 1e-4
    assert (new_xy[0, 2, :, 1] - 3.5).abs().max().item() < 1e-4


def test_moving_or_planned_cars_are_not_restarted():
    st = sim_state([[0.0, 0.0], [20.0, 0.0], [40.0, 0.0]], 0.0, torch.tensor([0.0, 5.0, 0.0]))
    xy, sp = stay_plans(st)
    # agent 2's plan creeps 1.5 m in its first 2 s: the CTT means it to go
    creep = torch.linspace(0.1, 1.5 * TF / 10, TF)
    xy[0, 2, :, 0] += creep
    sp[0, 2] = 0.75
    assert creep[9].item() > STALL_DIST
    new_xy, new_sp, restarted = restart_plans(st, xy, sp, 1, 10.0, DT)
    assert not restarted.any()  # agent 1 moves (5 m/s), agent 2's plan moves it
    assert torch.equal(new_xy, xy) and torch.equal(new_sp, sp)


def test_car_at_the_end_of_a_lane_that_ends_stays():
    # the lanes end at x = 170 m with no NEXT lane: 1 m before the end, no room to go
    st = sim_state([[0.0, 0.0], [169.0, 0.0], [100.0, 0.0]], 0.0, 0.0)
    xy, sp = stay_plans(st)
    _, _, restarted = restart_plans(st, xy, sp, 1, 10.0, DT)
    assert restarted.tolist() == [[False, False, True]]


def two_way_lanes():
    """``(1, 2, 40, 2)``: lane 0 eastbound at y = 0, lane 1 westbound at y = 3.5."""
    x = torch.linspace(-30.0, 170.0, 40)
    east = torch.stack([x, torch.zeros_like(x)], -1)
    west = torch.stack([x, torch.full_like(x, 3.5)], -1).flip(0)
    return torch.stack([east, west])[None]


def test_a_plan_into_the_oncoming_lane_is_wrong_way_and_restarted():
    # 0 controlled, 1 eastbound at 8 m/s whose plan swings into the westbound lane,
    # 2 westbound on its own lane, 3 eastbound straight on, 4 standing still
    st = sim_state(
        [[0.0, 0.0], [20.0, 0.0], [80.0, 3.5], [100.0, 0.0], [140.0, 0.0]],
        torch.tensor([0.0, 0.0, math.pi, 0.0, 0.0]),
        torch.tensor([8.0, 8.0, 8.0, 8.0, 0.0]),
        lanes=two_way_lanes(),
    )
    t = torch.arange(1, TF + 1) * DT
    xy, sp = stay_plans(st)
    sp[0, :4] = 8.0
    swing = torch.stack([8 * t, (3.5 * t / 1.5).clamp_max(3.5)], -1)
    xy[0, 0] = st.xy[0, 0] + swing  # the controlled agent's plan is never touched
    xy[0, 1] = st.xy[0, 1] + swing
    xy[0, 2] = st.xy[0, 2] + torch.stack([-8 * t, 0 * t], -1)
    xy[0, 3] = st.xy[0, 3] + torch.stack([8 * t, 0 * t], -1)
    assert wrong_way_plans(st, xy, 1, DT).tolist() == [[False, True, False, False, False]]
    # off by default; with it, car 1 gets the path along its own lane from its speed
    assert not restart_plans(st, xy, sp, 1, 10.0, DT, stalled=False)[2].any()
    new_xy, new_sp, restarted = restart_plans(
        st, xy, sp, 1, 10.0, DT, stalled=False, wrong_way=True
    )
    assert restarted.tolist() == [[False, True, False, False, False]]
    assert new_xy[0, 1, :, 1].abs().max().item() < 1e-4
    assert new_sp[0, 1, 0].item() == pytest.approx(8.0 + SPEED_RAMP * DT)
    assert torch.equal(new_xy[0, [0, 2, 3, 4]], xy[0, [0, 2, 3, 4]])
    # the standing car 4 is stalled: restarted with both on, not with wrong_way alone
    both = restart_plans(st, xy, sp, 1, 10.0, DT, wrong_way=True)[2]
    assert both.tolist() == [[False, True, False, False, True]]


def test_a_turn_whose_points_are_on_no_lane_is_not_wrong_way():
    # the plan leaves the road to the right (y = -6: on no lane's band): off-road, which
    # the drivable-area metrics see, not wrong-way
    st = sim_state([[0.0, 0.0], [20.0, 0.0]], 0.0, 8.0, lanes=two_way_lanes())
    t = torch.arange(1, TF + 1) * DT
    xy, _ = stay_plans(st)
    xy[0, 1] = st.xy[0, 1] + torch.stack([8 * t, -(6 * t / 1.5).clamp_max(6.0)], -1)
    assert not wrong_way_plans(st, xy, 1, DT).any()

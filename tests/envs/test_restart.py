"""``ctt_rl.envs.restart``: which standing cars' plans are restarted, and how."""

from __future__ import annotations

import pytest
import torch
from helpers import sim_state

from ctt_rl.envs.lane_plans import SPEED_RAMP
from ctt_rl.envs.restart import STALL_DIST, restart_stalled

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
    new_xy, new_sp, restarted = restart_stalled(st, xy, sp, 1, 10.0, DT)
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
    new_xy, new_sp, restarted = restart_stalled(st, xy, sp, 1, 10.0, DT)
    assert not restarted.any()  # agent 1 moves (5 m/s), agent 2's plan moves it
    assert torch.equal(new_xy, xy) and torch.equal(new_sp, sp)


def test_car_at_the_end_of_a_lane_that_ends_stays():
    # the lanes end at x = 170 m with no NEXT lane: 1 m before the end, no room to go
    st = sim_state([[0.0, 0.0], [169.0, 0.0], [100.0, 0.0]], 0.0, 0.0)
    xy, sp = stay_plans(st)
    _, _, restarted = restart_stalled(st, xy, sp, 1, 10.0, DT)
    assert restarted.tolist() == [[False, False, True]]

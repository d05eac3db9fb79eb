"""Gap acceptance of planned lane changes (``ctt_rl.envs.gap_acceptance``) on a
hand-built two-lane road: car 0 in the right lane plans a change to the left lane; car
1 in the left lane is where the answer is obvious."""

from __future__ import annotations

import math

import torch

from ctt_rl.envs.gap_acceptance import lane_change_held
from ctt_rl.envs.idm import GUARD_PARAMS
from ctt_rl.envs.state import SimState
from ctt_rl.scene import LaneRelation

torch.set_num_threads(1)

DT = 0.1
LEFT_Y = 3.5  # lanes 3.5 m wide: right lane y = 0, left lane y = 3.5


def _state(x1: float, v1: float, *, lane_end: float | None = None) -> SimState:
    """Car 0 at x = 0 (right lane, 20 m/s), car 1 at ``x1`` in the left lane at ``v1``."""
    end = 400.0 if lane_end is None else lane_end
    xr = torch.linspace(-100.0, end, 60)
    xl = torch.linspace(-100.0, 400.0, 60)
    lanes = torch.stack(
        [
            torch.stack([xr, torch.zeros_like(xr)], -1),
            torch.stack([xl, torch.full_like(xl, LEFT_Y)], -1),
        ]
    )[None]
    rel = torch.zeros(1, 2, 2, dtype=torch.int64)
    rel[0, 0, 1], rel[0, 1, 0] = LaneRelation.LEFT, LaneRelation.RIGHT
    xy = torch.tensor([[[0.0, 0.0], [x1, LEFT_Y]]])
    speed = torch.tensor([[20.0, v1]])
    return SimState.create(xy, torch.zeros(1, 2), speed, lane_xy=lanes, lane_relation=rel)


def _plans(change: bool) -> torch.Tensor:
    """``(1, 2, 50, 2)``: car 0 moves to the left lane over 3 s (or keeps its lane)."""
    t = torch.arange(1, 51) * DT
    y0 = LEFT_Y * (t / 3.0).clamp(max=1.0) if change else torch.zeros_like(t)
    car0 = torch.stack([20.0 * t, y0], -1)
    car1 = torch.stack([20.0 * t, torch.full_like(t, LEFT_Y)], -1)
    return torch.stack([car0, car1])[None]


def _held(st: SimState, change: bool = True) -> list[bool]:
    now = torch.zeros(1, dtype=torch.int64)
    return lane_change_held(st, _plans(change), now, GUARD_PARAMS, DT)[0][0].tolist()


def test_a_car_close_behind_in_the_target_lane_refuses_the_gap() -> None:
    assert _held(_state(-8.0, 20.0)) == [True, False]


def test_a_car_far_behind_accepts_it() -> None:
    assert _held(_state(-60.0, 20.0)) == [False, False]


def test_a_fast_car_closing_in_from_behind_refuses_it() -> None:
    # 30 m behind at the same speed is a fine gap; at 35 m/s against 20 it is not
    assert _held(_state(-30.0, 20.0)) == [False, False]
    assert _held(_state(-30.0, 35.0)) == [True, False]


def test_a_car_beside_refuses_it() -> None:
    assert _held(_state(1.0, 20.0)) == [True, False]


def test_a_slow_car_just_ahead_in_the_target_lane_refuses_it() -> None:
    assert _held(_state(12.0, 5.0)) == [True, False]


def test_a_plan_that_keeps_its_lane_is_never_held() -> None:
    assert _held(_state(-8.0, 20.0), change=False) == [False, False]


def test_near_the_end_of_its_lane_a_forced_merge_accepts_harder_braking() -> None:
    # 18 m behind at 22 m/s: the follower would brake at about 5 m/s^2 (over the 3 m/s^2
    # of a free lane change, under the 6 of a forced merge)
    assert _held(_state(-18.0, 22.0)) == [True, False]
    assert _held(_state(-18.0, 22.0, lane_end=30.0)) == [False, False]
    # side by side is refused even there, and the held car is told where its lane ends
    st = _state(1.0, 20.0, lane_end=30.0)
    held, end = lane_change_held(
        st, _plans(True), torch.zeros(1, dtype=torch.int64), GUARD_PARAMS, DT
    )
    assert held[0].tolist() == [True, False]
    assert abs(float(end[0, 0]) - 30.0) < 0.1 and math.isinf(float(end[0, 1]))
    # a held car on a lane that goes on gets no end
    assert math.isinf(
        float(
            lane_change_held(
                _state(1.0, 20.0), _plans(True), torch.zeros(1, dtype=torch.int64), GUARD_PARAMS, DT
            )[1][0, 0]
        )
    )


def test_traffic_controls_hold_the_lane_change_and_stop_none_on_an_open_lane() -> None:
    import numpy as np
    from helpers import straight_road_start

    from ctt_rl.envs.config import EnvConfig
    from ctt_rl.envs.core import DrivingCore
    from ctt_rl.envs.traffic import traffic_controls

    # ego far behind; car 1 on the right lane at x = 0; car 2 on the left lane 8 m behind
    cars = [(-80.0, 0.0, 20.0), (0.0, 0.0, 20.0), (-8.0, LEFT_Y, 20.0)]
    out = {}
    for on in (False, True):
        cfg = EnvConfig(
            scenario="highway",
            action_type="trajectory",
            traffic="ctt",
            num_agents=4,
            num_modes=2,
            inflow=False,
            guard_lane_changes=on,
        )
        core = DrivingCore(cfg, 1)
        core.reset([np.random.default_rng(0)], starts=[straight_road_start(cars)])
        st, ep = core.state, core.episode
        tf = ep.plan_xy.shape[2]
        t = torch.arange(1, tf + 1) * cfg.dt
        plan = ep.plan_xy.clone()
        speed = ep.plan_speed.clone()
        for i in (1, 2):  # both drive on at 20 m/s; car 1 moves to the left lane in 3 s
            x0, y0 = float(st.xy[0, i, 0]), float(st.xy[0, i, 1])
            dy = LEFT_Y * (t / 3.0).clamp(max=1.0) if i == 1 else torch.zeros_like(t)
            plan[0, i] = torch.stack([x0 + 20.0 * t, y0 + dy], -1)
            speed[0, i] = 20.0
        ep = ep.replace(
            plan_xy=plan,
            plan_speed=speed,
            plan_origin_xy=st.xy.clone(),
            plan_origin_speed=st.speed.clone(),
            since_replan=torch.zeros_like(ep.since_replan),
        )
        accel, yaw, _, guarded, _ = traffic_controls(st, ep, cfg, core.idm)
        out[on] = (float(accel[0, 1]), float(yaw[0, 1]), bool(guarded[0, 1]))
    # unguarded, car 1 steers left into the gap; guarded, it keeps its lane (the lane
    # keeping yaw on a straight lane is ~0) and counts as guarded; its lane goes on, so
    # it is not made to stop
    assert out[False][1] > 0.05 and not out[False][2]
    assert abs(out[True][1]) < 0.01 and out[True][2]
    assert out[True][0] > -1.0


def _turn_state(linked: bool) -> SimState:
    """The right lane ends at x = 30 m; lane 2 leaves from there to the left, up 0.4 m per m
    (a turn or an exit, a ``NEXT`` link of the right lane when ``linked``); a car beside."""
    st = _state(1.0, 20.0, lane_end=30.0)
    x2 = torch.linspace(30.0, 130.0, 60)
    turn = torch.stack([x2, 0.4 * (x2 - 30.0)], -1)
    lanes = torch.cat([st.lane_xy, turn[None, None]], 1)
    rel = torch.zeros(1, 3, 3, dtype=torch.int64)
    rel[0, 0, 1], rel[0, 1, 0] = LaneRelation.LEFT, LaneRelation.RIGHT
    if linked:
        rel[0, 0, 2], rel[0, 2, 0] = LaneRelation.NEXT, LaneRelation.PREVIOUS
    return SimState.create(st.xy, st.heading, st.speed, lane_xy=lanes, lane_relation=rel)


def _turn_plans() -> torch.Tensor:
    """Car 0 follows lane 2 from x = 30 m on; car 1 keeps the left lane."""
    t = torch.arange(1, 51) * DT
    x = 20.0 * t
    car0 = torch.stack([x, 0.4 * (x - 30.0).clamp_min(0.0)], -1)
    car1 = torch.stack([x, torch.full_like(t, LEFT_Y)], -1)
    return torch.stack([car0, car1])[None]


def test_a_plan_along_a_continuation_of_its_lane_is_no_lane_change() -> None:
    now = torch.zeros(1, dtype=torch.int64)
    held = [
        lane_change_held(_turn_state(linked), _turn_plans(), now, GUARD_PARAMS, DT)[0][0].tolist()
        for linked in (True, False)
    ]
    # following the lane's successor off its band is a turn; without the link it is a
    # change into the gap beside, refused
    assert held == [[False, False], [True, False]]


def test_a_plan_along_another_branch_of_the_fork_just_passed_is_no_lane_change() -> None:
    """Lane 0 ends at x = 30 m and forks into lane 1 (straight on) and lane 2 (a left turn,
    up 0.4 m per m). Car 0, just past the fork and angled a little left, is nearest the
    turn; its plan goes straight on. Car 1 is beside it on the right."""
    from ctt_rl.envs.lane_topology import lane_branches

    xa = torch.linspace(-100.0, 30.0, 60)
    xb = torch.linspace(30.0, 130.0, 60)
    lanes = torch.stack(
        [
            torch.stack([xa, torch.zeros_like(xa)], -1),
            torch.stack([xb, torch.zeros_like(xb)], -1),
            torch.stack([xb, 0.4 * (xb - 30.0)], -1),
        ]
    )[None]
    rel = torch.zeros(1, 3, 3, dtype=torch.int64)
    for j in (1, 2):
        rel[0, 0, j], rel[0, j, 0] = LaneRelation.NEXT, LaneRelation.PREVIOUS
    branches = lane_branches(torch.ones(1, 3, dtype=torch.bool), rel, 4)
    # the turn's branches: itself and the straight lane (both continue lane 0), not lane 0
    assert branches[0, 2].tolist() == [False, True, True]
    assert branches[0, 0].tolist() == [False, True, True]
    xy = torch.tensor([[[31.0, 0.35], [31.0, -3.0]]])

    def fork_state(relation: torch.Tensor) -> SimState:
        heading, speed = torch.tensor([[0.15, 0.0]]), torch.tensor([[10.0, 10.0]])
        return SimState.create(xy, heading, speed, lane_xy=lanes, lane_relation=relation)

    t = torch.arange(1, 51) * DT
    plans = torch.stack(
        [
            xy[0, 0] * torch.tensor([1.0, 0.0]) + torch.stack([10.0 * t, 0 * t], -1),
            xy[0, 1] + torch.stack([10.0 * t, 0 * t], -1),
        ]
    )[None]
    now = torch.zeros(1, dtype=torch.int64)
    # straight on is the other branch of the fork: not a lane change into car 1's gap
    held = lane_change_held(fork_state(rel), plans, now, GUARD_PARAMS, DT)[0][0]
    assert held.tolist() == [False, False]
    # without the straight lane's link the same plan is a lane change, refused
    cut = rel.clone()
    cut[0, 0, 1] = cut[0, 1, 0] = 0
    held = lane_change_held(fork_state(cut), plans, now, GUARD_PARAMS, DT)[0][0]
    assert held.tolist() == [True, False]

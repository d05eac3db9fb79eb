"""``ctt_rl.envs.tracking``: following straight, curved and speed-profiled references,
shape checks, and time to collision."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import SIM_DT, sim_state

from ctt_rl.envs.sim import step
from ctt_rl.envs.tracking import track_trajectory, ttc

DT = SIM_DT


def follow(target_xy, start_xy, start_heading, speed, steps=40, target_speed=None):
    st = sim_state(start_xy[None], start_heading, speed, lanes=None)
    states = [st]
    for _ in range(steps):
        a, w = track_trajectory(st, target_xy[None, None], target_speed, DT)
        st = step(st, a, w, DT)
        states.append(st)
    return states


def test_track_straight_reference():
    h, v = 0.3, 10.0
    k = torch.arange(1, 81, dtype=torch.float32)
    u = torch.tensor([math.cos(h), math.sin(h)])
    ref = (v * DT * k)[:, None] * u
    normal = torch.tensor([-math.sin(h), math.cos(h)])
    states = follow(ref, torch.zeros(2), h, v)
    err = [abs(float(st.xy[0, 0] @ normal)) for st in states]
    assert max(err) < 0.3
    assert abs(float(states[-1].speed[0, 0]) - v) < 0.2
    # from a 1 m lateral offset it converges
    states = follow(ref, normal * 1.0, h, v)
    err = [abs(float(st.xy[0, 0] @ normal)) for st in states]
    assert err[-1] < 0.3 and max(err) <= 1.0 + 1e-4


def test_track_curved_reference():
    r, v = 30.0, 8.0  # constant curvature 1/30, yaw rate 0.27 rad/s
    k = torch.arange(1, 81, dtype=torch.float32)
    ang = v * DT * k / r
    ref = torch.stack([r * torch.sin(ang), r * (1 - torch.cos(ang))], -1)  # CCW from origin
    states = follow(ref, torch.zeros(2), 0.0, v)
    centre = torch.tensor([0.0, r])
    err = [abs(float((st.xy[0, 0] - centre).norm()) - r) for st in states]
    assert max(err) < 0.3
    assert abs(float(states[-1].speed[0, 0]) - v) < 0.2
    assert float(states[-1].progress[0, 0]) == pytest.approx(40 * v * DT, rel=0.02)


def test_track_speed_profile():
    k = torch.arange(1, 81, dtype=torch.float32)
    t = k * DT
    v_ref = (5.0 + 1.0 * t).clamp_max(9.0)  # accelerate at 1 m/s² then hold
    x = torch.cumsum(v_ref * DT, 0)
    ref = torch.stack([x, torch.zeros_like(x)], -1)
    states = follow(ref, torch.zeros(2), 0.0, 5.0, steps=60, target_speed=v_ref[None, None])
    speeds = torch.tensor([float(st.speed[0, 0]) for st in states])
    assert abs(float(speeds[-1]) - 9.0) < 0.2
    assert (speeds <= 9.0 + 0.2).all()
    # during the ramp it accelerates at about the reference rate
    assert float(states[20].accel[0, 0]) == pytest.approx(1.0, abs=0.3)


def test_track_trajectory_shapes_checked():
    s = sim_state([[0.0, 0.0]], 0.0, 1.0)
    with pytest.raises(ValueError):
        track_trajectory(s, torch.zeros(1, 1, 1, 2), None, DT)
    with pytest.raises(ValueError):
        track_trajectory(s, torch.zeros(1, 2, 5, 2), None, DT)
    with pytest.raises(ValueError):
        track_trajectory(s, torch.zeros(1, 1, 5, 2), torch.zeros(1, 1, 4), DT)


def test_ttc_known_values():
    xy = [[0.0, 0.0], [30.0, 0.0], [10.0, 3.5], [-20.0, 0.0], [50.0, 0.5]]
    speed = torch.tensor([[10.0, 5.0, 0.0, 30.0, 5.0]])
    s = sim_state(xy, 0.0, speed)
    out = ttc(s)[0]
    assert float(out[0]) == pytest.approx((30 - 4.5) / 5)  # leader 1, not the one in lane 3.5
    assert math.isinf(float(out[1]))  # agent 4 ahead at the same speed
    assert math.isinf(float(out[2]))  # stationary, nothing ahead in its lane
    assert float(out[3]) == pytest.approx((20 - 4.5) / 20)  # closing on agent 0
    assert math.isinf(float(out[4]))
    # oncoming agent: closing speed adds up
    s2 = sim_state([[0.0, 0.0], [40.0, 0.0]], torch.tensor([[0.0, math.pi]]), 10.0)
    assert float(ttc(s2)[0, 0]) == pytest.approx((40 - 4.5) / 20, rel=1e-5)
    # overlapping boxes: zero
    s3 = sim_state([[0.0, 0.0], [3.0, 0.0]], 0.0, 0.0)
    assert float(ttc(s3)[0, 0]) == 0.0


def test_track_starts_from_standstill():
    # a plan made at standstill: it starts at the car with speed 0 and ramps at 2 m/s²;
    # tracked spatially the car sits at arc length 0 where the reference speed is 0
    k = torch.arange(1, 21, dtype=torch.float32)
    v_ref = 2.0 * DT * k
    x = torch.cumsum(v_ref * DT, 0)
    ref = torch.cat([torch.zeros(1, 2), torch.stack([x, torch.zeros_like(x)], -1)])
    speed = torch.cat([torch.zeros(1), v_ref])[None, None]
    states = follow(ref, torch.zeros(2), 0.0, 0.0, steps=10, target_speed=speed)
    assert float(states[1].speed[0, 0]) > 0.05
    assert float(states[-1].speed[0, 0]) == pytest.approx(2.0, abs=0.5)  # 1 s at 2 m/s²
    # a plan that stands keeps the car standing
    still = torch.cat([torch.zeros(1, 2), torch.stack([1e-3 * k, torch.zeros_like(k)], -1)])
    states = follow(still, torch.zeros(2), 0.0, 0.0, steps=10, target_speed=torch.zeros(1, 1, 21))
    assert max(float(st.speed[0, 0]) for st in states) == 0.0

"""``ctt_rl.envs.sim``: the step (unicycle kinematics within the dynamics bounds,
sticky crashes, invalid and scripted agents), batched like single scenes, deterministic,
finite under random controls."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import SIM_DT, SIM_LANES, run_steps, sim_state, zero_controls

from ctt_rl.envs.sim import Scripted, step, step_unicycle
from ctt_rl.envs.state import SimConfig, SimState
from ctt_rl.envs.tracking import ttc
from ctt_rl.model.dynamics import DEFAULT_BOUNDS, rollout, yaw_rate_limit

DT = SIM_DT


def test_straight_line_analytic():
    h, v0, a = 0.7, 5.0, 1.0
    s = sim_state([[2.0, -1.0]], h, v0)
    states = run_steps(s, zero_controls(s) + a, zero_controls(s), 30)
    for k, st in enumerate(states):
        t = k * DT
        dist = v0 * t + 0.5 * a * t * t
        want = torch.tensor([2.0 + dist * math.cos(h), -1.0 + dist * math.sin(h)])
        assert torch.allclose(st.xy[0, 0], want, atol=1e-4)
        assert abs(float(st.speed[0, 0]) - (v0 + a * t)) < 1e-4
        assert abs(float(st.progress[0, 0]) - dist) < 1e-3
        assert abs(float(st.heading[0, 0]) - h) < 1e-6
        assert int(st.t[0]) == k
    assert torch.allclose(states[-1].accel, torch.tensor([[a]]), atol=1e-3)


def test_step_unicycle_is_one_rollout_step():
    g = torch.Generator().manual_seed(0)
    xy, h, v = torch.randn(5, 2, generator=g), torch.randn(5, generator=g), torch.rand(5) * 20
    a, w = torch.randn(5, generator=g) * 5, torch.randn(5, generator=g)
    p1, h1, v1 = step_unicycle(xy, h, v, a, w, DT)
    p2, h2, v2 = rollout(xy, h, v, a[:, None], w[:, None], DT)
    assert torch.equal(p1, p2[:, 0]) and torch.equal(h1, h2[:, 0]) and torch.equal(v1, v2[:, 0])


def test_bounds_respected():
    s = sim_state([[0.0, 0.0], [0.0, 50.0], [0.0, 100.0]], 0.0, torch.tensor([[28.0, 10.0, 1.0]]))
    accel = torch.tensor([[100.0, 0.0, -100.0]])
    yaw = torch.tensor([[0.0, 10.0, 0.0]])
    states = run_steps(s, accel, yaw, 20, SimConfig())
    lo, hi = DEFAULT_BOUNDS.accel
    for prev, st in zip(states, states[1:], strict=False):
        assert (st.accel >= lo - 1e-4).all() and (st.accel <= hi + 1e-4).all()
        assert (st.speed <= DEFAULT_BOUNDS.speed[1]).all()
        assert (st.speed >= DEFAULT_BOUNDS.speed[0]).all()
        dpsi = (st.heading[0, 1] - prev.heading[0, 1]).abs()
        assert float(dpsi) <= float(yaw_rate_limit(prev.speed[0, 1])) * DT + 1e-5
    assert float(states[1].accel[0, 0]) == pytest.approx(4.0, abs=1e-3)
    assert float(states[-1].speed[0, 0]) == pytest.approx(30.0)
    assert float(states[1].accel[0, 2]) == pytest.approx(-6.0, abs=1e-3)
    assert float(states[-1].speed[0, 2]) == pytest.approx(-10.0)  # reversing, bounded


def test_control_shape_checked():
    s = sim_state([[0.0, 0.0]], 0.0, 1.0)
    with pytest.raises(ValueError, match="must be"):
        step(s, torch.zeros(2), torch.zeros(1, 1), DT)
    with pytest.raises(ValueError, match="positive"):
        step(s, zero_controls(s), zero_controls(s), 0.0)


def test_crash_detection_is_sticky_and_stops():
    s = sim_state([[0.0, 0.0], [20.0, 0.0], [0.0, 7.0]], torch.tensor([[0.0, math.pi, 0.0]]), 5.0)
    states = run_steps(s, zero_controls(s), zero_controls(s), 40)
    crashed = torch.stack([st.crashed[0] for st in states])  # (41, 3)
    first = int(crashed[:, 0].float().argmax())
    # centres 20 - 10 t apart, boxes 4.5 long: overlap from t > 1.55 s
    assert first == 16
    assert crashed[first:, :2].all() and not crashed[:first].any()
    assert not crashed[:, 2].any()
    after = states[first:]
    for st in after:
        assert torch.equal(st.xy[0, :2], states[first].xy[0, :2])
        if st is not states[first]:
            assert torch.equal(st.speed[0, :2], torch.zeros(2))
            assert torch.equal(st.accel[0, :2], torch.zeros(2))
    assert float(states[-1].xy[0, 2, 0]) > 15.0  # the bystander keeps driving


def test_invalid_agents_never_move_or_collide():
    valid = torch.tensor([[True, False, True]])
    s = sim_state([[0.0, 0.0], [10.0, 0.0], [30.0, 7.0]], 0.0, 10.0, valid=valid)
    g = torch.Generator().manual_seed(1)
    st = s
    for _ in range(30):
        accel = torch.randn(1, 3, generator=g) * 3
        accel[0, 1] = math.nan  # controls of invalid agents are ignored
        st = step(st, accel.abs(), torch.randn(1, 3, generator=g) * 0.01, DT)
        assert torch.equal(st.xy[0, 1], s.xy[0, 1])
        assert not st.crashed.any() and not st.off_road[0, 1]
    for name in ("heading", "speed", "accel", "progress"):
        assert torch.equal(getattr(st, name)[0, 1], getattr(s, name)[0, 1])
    assert float(st.xy[0, 0, 0]) > 30.0  # drove through the invalid agent's spot
    assert math.isinf(float(ttc(s)[0, 0])) and math.isinf(float(ttc(s)[0, 1]))


def random_batch(b: int, n: int, seed: int) -> SimState:
    g = torch.Generator().manual_seed(seed)
    xy = torch.stack([torch.rand(b, n, generator=g) * 150, torch.rand(b, n, generator=g) * 7], -1)
    heading = (torch.rand(b, n, generator=g) - 0.5) * 0.4
    speed = torch.rand(b, n, generator=g) * 20
    valid = torch.rand(b, n, generator=g) > 0.2
    # scene 0: agent 1 starts 3 m behind agent 0 in its lane, much faster (a crash)
    xy[0, 1] = xy[0, 0] - torch.tensor([3.0, 0.0])
    heading[0, 1], speed[0, 1], speed[0, 0] = heading[0, 0], 20.0, 0.0
    valid[0, :2] = True
    lanes = SIM_LANES.expand(b, -1, -1, -1)
    return SimState.create(xy, heading, speed, valid=valid, lane_xy=lanes)


def controls(b: int, n: int, steps: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(steps, b, n, generator=g) * 3, torch.randn(steps, b, n, generator=g) * 0.3


def test_batched_equals_single_scenes():
    s = random_batch(3, 5, seed=2)
    accel, yaw = controls(3, 5, 60, seed=3)
    batched = s
    singles = [s.index(i) for i in range(3)]
    for k in range(60):
        batched = step(batched, accel[k], yaw[k], DT)
        singles = [
            step(x, accel[k, i : i + 1], yaw[k, i : i + 1], DT) for i, x in enumerate(singles)
        ]
    joined = SimState.cat(singles)
    for name, value in batched.tensors().items():
        other = getattr(joined, name)
        if value.is_floating_point():
            assert torch.allclose(value, other, atol=1e-6), name
        else:
            assert torch.equal(value, other), name
    assert batched.crashed[0, :2].all()  # the batch exercises the crash path


def test_deterministic():
    accel, yaw = controls(2, 4, 50, seed=5)

    def go() -> SimState:
        st = random_batch(2, 4, seed=4)
        for k in range(50):
            st = step(st, accel[k], yaw[k], DT)
        return st

    a, b = go(), go()
    for name, value in a.tensors().items():
        assert torch.equal(value, getattr(b, name)), name


def test_random_control_soak_stays_finite():
    st = random_batch(4, 8, seed=6)
    g = torch.Generator().manual_seed(7)
    for _ in range(1000):
        accel = torch.randn(4, 8, generator=g) * 4
        yaw = torch.randn(4, 8, generator=g)
        st = step(st, accel, yaw, DT)  # SimState validation rejects any NaN / inf
    for value in st.tensors().values():
        if value.is_floating_point():
            assert torch.isfinite(value).all()
    assert torch.equal(st.t, torch.full((4,), 1000))
    assert not torch.isnan(ttc(st)).any()  # ttc may be inf, never NaN


def test_scripted_agents_follow_their_script_and_collide():
    """A replayed agent takes its logged pose (controls ignored), keeps moving when hit,
    and disappears when its log ends; collisions are checked at the scripted poses."""
    s = sim_state([[0.0, 0.0], [30.0, 0.0]], torch.tensor([[0.0, 0.0]]), 0.0)  # both parked
    mask = torch.tensor([[False, True]])
    states = [s]
    for t in range(1, 8):
        x = 30.0 - 5.0 * t  # the scripted car backs into the parked one at 25 m/s
        script = Scripted(
            mask=mask,
            xy=torch.tensor([[[0.0, 0.0], [x, 0.0]]]),
            heading=torch.zeros(1, 2),
            speed=torch.tensor([[0.0, -25.0]]),
            valid=torch.tensor([[True, t < 7]]),
        )
        accel = torch.tensor([[0.0, 9.0]])  # ignored for the scripted car
        states.append(step(states[-1], accel, zero_controls(s), 0.2, scripted=script))
    xs = [float(st.xy[0, 1, 0]) for st in states[1:6]]
    assert xs == [25.0, 20.0, 15.0, 10.0, 5.0]  # the requested accel of 9 m/s² is ignored
    assert float(states[1].progress[0, 1]) == pytest.approx(5.0)
    # boxes of 4.5 m overlap once the centres are closer than 4.5 m: at x = 0 (t = 6)
    assert not states[5].crashed.any() and states[6].crashed[0].all()
    assert not bool(states[7].valid[0, 1]) and not bool(states[7].crashed[0, 1])
    assert float(states[7].xy[0, 0, 0]) == 0.0  # the parked car stays

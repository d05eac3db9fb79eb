import math

import pytest
import torch

from ctt_rl.geometry import wrap_angle
from ctt_rl.model.dynamics import DynamicsBounds, inverse, rollout, yaw_rate_limit

DT = 0.2


def test_yaw_rate_limit_values():
    v = torch.tensor([0.0, 0.1, 2.0, 4.0, 10.0, -10.0, 30.0])
    lim = yaw_rate_limit(v)
    expected = [0.1, 0.1, 1.0, 2.0, 0.8, 0.8, 8 / 30]
    assert torch.allclose(lim, torch.tensor(expected))
    assert torch.isfinite(lim).all()


def test_constant_speed_straight_line():
    xy0 = torch.tensor([1.0, -2.0])
    h0 = torch.tensor(math.pi / 3)
    v0 = torch.tensor(10.0)
    tf = 15
    xy, h, v = rollout(xy0, h0, v0, torch.zeros(tf), torch.zeros(tf), DT)
    assert xy.shape == (tf, 2) and h.shape == (tf,) and v.shape == (tf,)
    k = torch.arange(1, tf + 1, dtype=torch.float32)
    want = xy0 + (v0 * DT * k)[:, None] * torch.tensor(
        [math.cos(math.pi / 3), math.sin(math.pi / 3)]
    )
    assert torch.allclose(xy, want, atol=1e-4)
    steps = torch.diff(torch.cat([xy0[None], xy]), dim=0).norm(dim=-1)
    assert torch.allclose(steps, torch.full((tf,), 10.0 * DT), atol=1e-5)
    assert torch.allclose(h, h0.expand(tf)) and torch.allclose(v, v0.expand(tf))


def test_constant_yaw_rate_circle():
    v0, w = 10.0, 0.5  # within the bound 0.8 rad/s at 10 m/s
    tf = 70  # 14 s: more than a full turn (2 pi / 0.5 = 12.6 s)
    xy, h, _ = rollout(
        torch.zeros(2),
        torch.tensor(0.0),
        torch.tensor(v0),
        torch.zeros(tf),
        torch.full((tf,), w),
        DT,
    )
    r = v0 / w
    centre = torch.tensor([0.0, r])  # turning left from the origin heading +x
    radius = (xy - centre).norm(dim=-1)
    assert torch.allclose(radius, torch.full((tf,), r), rtol=1e-3)
    k = torch.arange(1, tf + 1, dtype=torch.float32)
    assert torch.allclose(wrap_angle(h - w * DT * k), torch.zeros(tf), atol=1e-4)


def test_bounds_respected_for_huge_controls():
    torch.manual_seed(0)
    b = DynamicsBounds()
    shape = (64, 3)
    tf = 30
    v0 = torch.rand(shape) * 40 - 10
    accel = torch.randn(*shape, tf) * 50
    yaw = torch.randn(*shape, tf) * 20
    h0 = torch.randn(shape)
    xy, h, v = rollout(torch.randn(*shape, 2), h0, v0, accel, yaw, DT, b)
    full_v = torch.cat([v0[..., None], v], -1)
    a_eff = torch.diff(full_v, dim=-1) / DT
    assert (a_eff >= b.accel[0] - 1e-3).all() and (a_eff <= b.accel[1] + 1e-3).all()
    assert (v >= b.speed[0]).all() and (v <= b.speed[1]).all()
    # yaw rate per step from the headings vs the bound at the step's start speed
    full_h = torch.cat([h0[..., None], h], -1)
    w_step = wrap_angle(torch.diff(full_h, dim=-1)) / DT
    lim = yaw_rate_limit(full_v[..., :-1], b)
    assert (w_step.abs() <= lim + 1e-3).all()
    assert (w_step.abs() > 0.5 * lim).any()  # the bound is actually reached
    assert torch.isfinite(xy).all()


def test_gradients_reach_controls():
    torch.manual_seed(1)
    accel = (torch.randn(2, 3, 10) * 0.5).requires_grad_()
    yaw = (torch.randn(2, 3, 10) * 0.05).requires_grad_()
    v0 = torch.full((2, 3), 10.0)
    xy, _, _ = rollout(torch.zeros(2, 3, 2), torch.zeros(2, 3), v0, accel, yaw, DT)
    (xy**2).sum().backward()
    assert accel.grad is not None and yaw.grad is not None
    # every control except the last yaw rate (it only moves the last point half a step)
    assert (accel.grad[..., :-1].abs() > 0).all()
    assert (yaw.grad.abs() > 0).all()


def test_speed_clamp_blocks_gradient_only_where_active():
    accel = torch.tensor([4.0, 4.0, -1.0], requires_grad=True)
    _, _, v = rollout(
        torch.zeros(2), torch.tensor(0.0), torch.tensor(29.5), accel, torch.zeros(3), 1.0
    )
    assert torch.allclose(v, torch.tensor([30.0, 30.0, 29.0]))
    v.sum().backward()
    # the first two steps saturate at 30 m/s (no gradient), the last one does not
    assert torch.equal(accel.grad, torch.tensor([0.0, 0.0, 1.0]))
    accel2 = torch.tensor([1.0, -1.0], requires_grad=True)
    _, _, v2 = rollout(
        torch.zeros(2), torch.tensor(0.0), torch.tensor(10.0), accel2, torch.zeros(2), DT
    )
    v2[-1].backward()
    assert torch.allclose(accel2.grad, torch.full((2,), DT))


def test_inverse_recovers_controls():
    torch.manual_seed(2)
    shape = (4, 2, 5)  # (B, K, N)
    tf = 20
    v0 = torch.rand(shape) * 15 + 5
    accel = torch.rand(*shape, tf) * 6 - 4  # within [-6, 4]
    yaw = (torch.rand(*shape, tf) * 2 - 1) * 0.2  # within the bound at 5..~30 m/s
    xy0, h0 = torch.randn(*shape, 2) * 10, (torch.rand(shape) * 2 - 1) * math.pi
    xy, h, v = rollout(xy0, h0, v0, accel, yaw, DT)
    assert xy.shape == (*shape, tf, 2) and h.shape == (*shape, tf) and v.shape == (*shape, tf)
    full_xy = torch.cat([xy0[..., None, :], xy], -2)
    full_h = torch.cat([h0[..., None], h], -1)
    full_v = torch.cat([v0[..., None], v], -1)
    a_fit, w_fit = inverse(full_xy, full_h, full_v, DT)
    assert a_fit.shape == (*shape, tf)
    assert torch.allclose(a_fit, accel, atol=1e-3)
    assert torch.allclose(w_fit, yaw, atol=1e-3)
    # without speeds, frame t's speed is the mean speed of step t-1 -> t: accelerations
    # come out averaged over consecutive steps
    a_xy, w_xy = inverse(full_xy, full_h, None, DT)
    assert torch.allclose(w_xy, yaw, atol=1e-3)
    assert torch.allclose(a_xy[..., 1:], 0.5 * (accel[..., :-1] + accel[..., 1:]), atol=2e-2)


@pytest.mark.parametrize("lead", [(), (3,), (2, 4, 5)])
def test_leading_dims_and_broadcast(lead):
    tf = 6
    xy, h, v = rollout(
        torch.zeros(*lead, 2),
        torch.zeros(lead),
        torch.full(lead, 5.0),
        torch.ones(*lead, tf),
        torch.zeros(*lead, tf),
        DT,
    )
    assert xy.shape == (*lead, tf, 2) and h.shape == (*lead, tf) and v.shape == (*lead, tf)
    assert torch.allclose(v[..., -1], torch.full(lead, 5.0 + tf * DT))
    empty = rollout(
        torch.zeros(*lead, 2),
        torch.zeros(lead),
        torch.zeros(lead),
        torch.zeros(*lead, 0),
        torch.zeros(*lead, 0),
        DT,
    )
    assert empty[0].shape == (*lead, 0, 2) and empty[1].shape == (*lead, 0)

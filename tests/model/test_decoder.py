"""Tests of the decoder (ctt_rl.model.decoder): shapes, per-mode decoding, dynamics."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from ctt_cases import NOMODE, TINY, K, build, scene_two
from helpers import make_scene, track

from ctt_rl.geometry import wrap_angle
from ctt_rl.model.dynamics import DynamicsBounds, yaw_rate_limit
from ctt_rl.scene import collate


def proposal_factors(model, batch, k: int = 4):
    prop = model.propose(batch, num_modes=k)
    return prop.enc, prop.final_lane, prop.a2a


@pytest.mark.parametrize("autoregressive", [False, True])
def test_decode_shapes_and_first_step(model, highway_batch, autoregressive):
    b = highway_batch
    m = build(batch=b).eval()
    enc, fl, hh = proposal_factors(m, b)
    with torch.no_grad():
        dec = m.decode(b, enc, fl, hh, autoregressive=autoregressive)
    bs, n, tf = b.batch_size, b.num_agents, b.num_fut
    assert dec["xy"].shape == (bs, 4, n, tf, 2)
    for key in ("heading", "speed", "accel", "yaw_rate"):
        assert dec[key].shape == (bs, 4, n, tf), key
        assert torch.isfinite(dec[key]).all(), key
    # the first decoded positions lie within one step of <= 30 m/s of the current ones
    now = b.agent_valid[:, None, :, b.current].expand(-1, 4, -1)
    first = (dec["xy"][:, :, :, 0] - b.agent_xy[:, None, :, b.current]).norm(dim=-1)
    assert (first[now] <= 30 * b.dt + 1e-3).all()


def test_every_mode_is_decoded_on_its_own(model, batch):
    # decoding modes one at a time or all together gives the same futures; the batched
    # matrix products of other shapes may round differently, hence the tolerance
    enc, fl, hh = proposal_factors(model, batch)
    with torch.no_grad():
        together = model.decode(batch, enc, fl, hh)
        parts = [model.decode(batch, enc, fl[:, i : i + 1], hh[:, i : i + 1]) for i in range(4)]
    for key, value in together.items():
        torch.testing.assert_close(
            torch.cat([p[key] for p in parts], 1), value, atol=1e-4, rtol=1e-5
        )


def test_the_mode_changes_the_decode(model, batch):
    enc, fl, hh = proposal_factors(model, batch)
    with torch.no_grad():
        a = model.decode(batch, enc, fl[:, :1], hh[:, :1])
        lane0 = model.decode(batch, enc, torch.zeros_like(fl[:, :1]), hh[:, :1])
        null = model.decode(batch, enc, torch.full_like(fl[:, :1], batch.num_lanes), hh[:, :1])
        n = batch.num_agents
        cw = model.decode(
            batch, enc, fl[:, :1], (1 - torch.eye(n, dtype=torch.long)).expand_as(hh[:, :1])
        )
    assert not torch.allclose(lane0["xy"], null["xy"])
    assert not torch.allclose(a["xy"], cw["xy"])


def set_constant_controls(model, accel: float, yaw_rate: float) -> None:
    """Make the decoder emit the same acceleration and yaw rate for every step."""
    bounds = model.bounds
    lo, hi = bounds.accel
    a = math.atanh((accel - (lo + hi) / 2) / ((hi - lo) / 2))
    y = math.atanh(yaw_rate / 0.5)
    with torch.no_grad():
        model.dec_out[-1].weight.zero_()
        model.dec_out[-1].bias.copy_(torch.tensor([a, y] * model.cfg.dec_stride))


@pytest.mark.parametrize("autoregressive", [False, True])
def test_zero_controls_drive_at_constant_velocity(autoregressive):
    # zero acceleration and yaw rate: each agent keeps its current speed and heading, so
    # the decode is the constant-velocity extrapolation of the current pose
    b = collate([scene_two()])
    model = build().eval()
    set_constant_controls(model, 0.0, 0.0)
    enc, fl, hh = proposal_factors(model, b, 2)
    with torch.no_grad():
        dec = model.decode(b, enc, fl, hh, autoregressive=autoregressive)
    c = b.current
    t = torch.arange(1, b.num_fut + 1) * b.dt
    h0, v0 = b.agent_heading[:, :, c], b.agent_speed[:, :, c]
    u = torch.stack([torch.cos(h0), torch.sin(h0)], -1)
    want = b.agent_xy[:, :, c, None] + u[:, :, None] * (v0[..., None] * t)[..., None]
    torch.testing.assert_close(dec["xy"], want[:, None].expand_as(dec["xy"]), atol=1e-3, rtol=0)
    torch.testing.assert_close(dec["speed"], v0[:, None, :, None].expand_as(dec["speed"]))
    torch.testing.assert_close(dec["accel"], torch.zeros_like(dec["accel"]), atol=1e-5, rtol=0)
    torch.testing.assert_close(dec["yaw_rate"], torch.zeros_like(dec["yaw_rate"]))


def test_no_mode_latent_codes_decode_like_modes(batch):
    baseline = build(NOMODE).eval()
    enc = baseline.encode(batch)
    lat = baseline.latent[None, :3].expand(batch.batch_size, -1, -1)
    with torch.no_grad():
        dec = baseline.decode(batch, enc, None, None, latent=lat)
    assert dec["xy"].shape == (batch.batch_size, 3, batch.num_agents, batch.num_fut, 2)
    assert not torch.allclose(dec["xy"][:, 0], dec["xy"][:, 1])  # the codes differ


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


def test_no_dynamics_ablation_outputs_describe_the_increments(batch):
    model = build(dataclasses.replace(TINY, use_dynamics=False)).eval()
    enc, fl, hh = proposal_factors(model, batch)
    with torch.no_grad():
        dec = model.decode(batch, enc, fl, hh)
    c = batch.current
    start = batch.agent_xy[:, None, :, c].expand(-1, 4, -1, -1)
    d = torch.diff(torch.cat([start[..., None, :], dec["xy"]], -2), dim=-2)
    # headings and speeds describe the decoded position increments
    assert torch.allclose(d.norm(dim=-1), dec["speed"] * batch.dt, atol=1e-3)
    assert torch.allclose(
        wrap_angle(torch.atan2(d[..., 1], d[..., 0]) - dec["heading"]),
        torch.zeros_like(dec["heading"]),
        atol=1e-3,
    )
    assert (dec["accel"] == 0).all() and (dec["yaw_rate"] == 0).all()


def test_no_dynamics_zero_increments_keep_position_and_heading(batch):
    model = build(dataclasses.replace(TINY, use_dynamics=False)).eval()
    with torch.no_grad():
        model.dec_out[-1].weight.zero_()
        model.dec_out[-1].bias.zero_()
    enc, fl, hh = proposal_factors(model, batch, 2)
    with torch.no_grad():
        dec = model.decode(batch, enc, fl, hh)
    c = batch.current
    want_xy = batch.agent_xy[:, None, :, c, None].expand_as(dec["xy"])
    assert torch.equal(dec["xy"], want_xy) and (dec["speed"] == 0).all()
    want_h = wrap_angle(batch.agent_heading[:, None, :, c, None]).expand_as(dec["heading"])
    torch.testing.assert_close(dec["heading"], want_h)

"""Observations (``ctt_rl.envs.observe``) of hand-built scenes: the ego's features, the
nearest cars first in the ego's frame (x ahead, y left) with their relative positions,
velocities and headings, cars beyond ``obs_range`` left out, the nearest lanes, a turned
scene seen the same from inside, and observations that are copies."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import straight_road_start

from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.lane_window import LaneWindow
from ctt_rl.envs.observe import AGENT_OBS, EGO_OBS, LANE_OBS, observe

torch.set_num_threads(1)

# the ego 0.5 m left of the right lane's centre at 10 m/s; a car 20 m ahead in the left
# lane at 12 m/s, one 10 m behind at 8 m/s, one 60 m ahead (beyond the 50 m range)
CARS = [(0.0, 0.5, 10.0), (20.0, 3.5, 12.0), (-10.0, 0.0, 8.0), (60.0, 0.0, 10.0)]


def _core(cars=CARS, **kw) -> DrivingCore:
    cfg = EnvConfig(scenario="highway", action_type="meta", traffic="idm", num_agents=5, **kw)
    core = DrivingCore(cfg, 1)
    core.reset([np.random.default_rng(0)], starts=[straight_road_start(cars)])
    return core


def test_the_ego_features() -> None:
    core = _core()
    obs = core.observe()
    assert obs["ego"].shape == (1, 1, EGO_OBS) and obs["ego"].dtype == np.float32
    ref = core.cfg.spec.ref_speed
    # speed, accel, sin / cos of the heading to the lane, lateral / width, width / 4 m,
    # progress / goal, elapsed / limit
    want = [10.0 / ref, 0.0, 0.0, 1.0, 0.5 / 3.5, 3.5 / 4.0, 0.0, 0.0, 0.0] + [0.0] * 6
    np.testing.assert_allclose(obs["ego"][0, 0], want, atol=1e-6)


def test_the_nearest_car_comes_first_in_the_ego_frame() -> None:
    core = _core()
    agents = core.observe()["agents"][0, 0]
    r, ref = core.cfg.obs_range, core.cfg.spec.ref_speed
    assert agents.shape == (core.cfg.obs_agents, AGENT_OBS)
    # present, x / range, y / range, relative velocity / ref (x, y), sin, cos of the heading
    behind = [1.0, -10.0 / r, -0.5 / r, -2.0 / ref, 0.0, 0.0, 1.0]
    ahead_left = [1.0, 20.0 / r, 3.0 / r, 2.0 / ref, 0.0, 0.0, 1.0]
    np.testing.assert_allclose(agents[0], behind, atol=1e-6)  # 10 m away: first
    np.testing.assert_allclose(agents[1], ahead_left, atol=1e-6)  # 20.2 m away
    assert not agents[2:].any()  # the car 60 m ahead is out of range; the rest is padding


def test_a_turned_scene_is_seen_the_same_from_inside() -> None:
    # turn the whole scene (cars, lanes, lane headings) by 90 degrees about the origin:
    # the observation in the ego's frame stays (up to the rounding of the rotation)
    core = _core()
    st, ep, win, cfg = core.state, core.episode, core.window, core.cfg
    a = math.pi / 2
    rot = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    turned = st.replace(xy=st.xy @ rot.T, heading=st.heading + a, lane_xy=st.lane_xy @ rot.T)
    lane_h = torch.atan2(win.xysc[..., 2], win.xysc[..., 3]) + a
    xysc = torch.cat(
        [win.xysc[..., :2] @ rot.T, lane_h.sin()[..., None], lane_h.cos()[..., None]], -1
    )
    turned_win = LaneWindow(win.index, win.valid, xysc)
    want = observe(st, ep, win, cfg)
    got = observe(turned, ep, turned_win, cfg)
    for key in want:
        np.testing.assert_allclose(got[key], want[key], atol=1e-5, err_msg=key)


def test_the_nearest_lanes_come_first() -> None:
    core = _core()
    lanes = core.observe()["lanes"][0, 0]
    cfg = core.cfg
    assert lanes.shape == (cfg.obs_lanes, cfg.obs_lane_points, LANE_OBS)
    # the ego at x = 0 sits where two 50 m segments of its lane meet: both of them
    # (0.5 m to its right) come first, then the two of the left lane (3 m to its left);
    # the next segments start 50 m away, beyond the range
    r = cfg.obs_range
    np.testing.assert_allclose(
        lanes[:, :, 2],
        np.repeat(
            [[-0.5 / r], [-0.5 / r], [3.0 / r], [3.0 / r], [0.0], [0.0]], cfg.obs_lane_points, 1
        ),
        atol=1e-6,
    )
    assert (lanes[:4, :, 0] == 1).all() and not lanes[4:].any()
    # points along the lane, eastward, in order; lane headings relative to the ego's: 0
    first = lanes[0]
    np.testing.assert_allclose(first[:, 3:], np.tile([0.0, 1.0], (cfg.obs_lane_points, 1)))
    assert (np.diff(first[:, 1]) > 0).all()
    assert {round(float(lanes[n, 0, 1] * r)) for n in range(2)} == {-50, 0}  # x of the starts


def test_observations_are_float32_copies() -> None:
    core = _core()
    obs = core.observe()
    assert all(v.dtype == np.float32 for v in obs.values())
    obs["agents"][:] = 0
    assert core.observe()["agents"].any()
    assert "mode_prior" not in obs and "plan_prior" not in obs
    prior = torch.full((1, 1, 9), 1 / 9)
    with_prior = observe(core.state, core.episode, core.window, core.cfg, prior)
    assert with_prior["mode_prior"].shape == (1, 1, 9)
    assert with_prior["mode_prior"][0, 0, 0] == pytest.approx(1 / 9)

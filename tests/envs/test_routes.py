"""Routes: where a highway-env driver's route ends, and progress along it in the env.

Known answers on real scenario maps: a roundabout driver's route ends 20 m into its
exit road; an ego put at its route's end has reached it, one put in the ring past its
exit has not (it makes no progress off its route's roads).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ctt_rl.data.highway import TrafficConfig, make_road, simulate_episode
from ctt_rl.data.routes import ROUTE_TAIL_M, route_time_limit, vehicle_route
from ctt_rl.envs.config import EnvConfig
from ctt_rl.envs.core import DrivingCore
from ctt_rl.envs.routes import route_ahead, route_progress, route_reached
from ctt_rl.envs.scenarios import sample_start


def test_a_roundabout_route_ends_in_its_exit_road() -> None:
    road = make_road("roundabout", np.random.default_rng(0))
    from highway_env.vehicle.behavior import IDMVehicle

    lane = road.network.get_lane(("ser", "ses", 0))
    car = IDMVehicle(road, lane.position(50.0, 0.0), heading=lane.heading_at(50.0), speed=8.0)
    car.plan_route_to("nxr")  # the north exit: three quarters of the ring
    route = vehicle_route(road.network, car, "roundabout")
    assert route is not None
    assert route.edges[0] == ("ser", "ses") and route.end_edge == ("nxs", "nxr")
    assert route.end_s == ROUTE_TAIL_M["roundabout"]
    end = road.network.get_lane(route.lanes[-1]).position(ROUTE_TAIL_M["roundabout"], 0.0)
    assert np.allclose(route.xy[-1], [end[0], -end[1]], atol=1e-6)  # y mirrored
    seg = np.linalg.norm(np.diff(route.xy, axis=0), axis=-1)
    assert seg.sum() == pytest.approx(route.length, rel=1e-3)
    assert route_time_limit(route, "roundabout") > route.length / 12.0


def test_a_highway_route_runs_200_m_along_the_road() -> None:
    rec, info = simulate_episode("highway", 3, TrafficConfig(duration=3.0), route_frame=25)
    route = info["routes"][rec.ego]
    assert route.edges == (("0", "1"),)
    assert route.length == pytest.approx(200.0, abs=0.5)
    # world frame: the route starts where the ego is (on its lane's centre)
    assert np.linalg.norm(route.xy[0] - rec.xy[rec.ego, 25]) < 2.5


@pytest.fixture(scope="module")
def roundabout_core() -> DrivingCore:
    cfg = EnvConfig(scenario="roundabout", action_type="trajectory", traffic="idm")
    core = DrivingCore(cfg, 1)
    core.reset([np.random.default_rng(10_003)])
    return core


def _at(core: DrivingCore, xy: torch.Tensor, heading: float, route_s: float):
    st = core.state.replace(
        xy=core.state.xy.clone().index_put_((torch.tensor([0]), torch.tensor([0])), xy[None]),
        heading=core.state.heading.clone().index_put_(
            (torch.tensor([0]), torch.tensor([0])), torch.tensor([heading])
        ),
    )
    ep = core.episode.replace(route_s=torch.tensor([[route_s]]))
    return st, ep


def test_the_route_end_is_reached_and_the_ring_past_the_exit_is_not(
    roundabout_core: DrivingCore,
) -> None:
    core = roundabout_core
    ep = core.episode
    assert bool(ep.route_ok[0, 0])
    route = ep.route_xy[0, 0]
    length = float(ep.route_len[0, 0])
    end, before = route[-1], route[-2]
    d = end - before
    st, ep_near = _at(core, end, math.atan2(float(d[1]), float(d[0])), length - 3.0)
    # the lane window is the start's: put the ego where the window has lanes
    s, on = route_progress(st, ep_near)
    assert bool(on[0, 0]) and float(s[0, 0]) == pytest.approx(length, abs=0.6)
    assert bool(route_reached(ep_near.replace(route_s=s), on)[0, 0])
    # a ring lane that is not on the route: no progress, not reached
    rows = torch.arange(st.lane_xy.shape[1])
    off = ~ep.route_here[0, 0] & st.lane_valid[0]
    assert bool(off.any())
    lane = int(rows[off][0])
    p, q = st.lane_xy[0, lane, 5], st.lane_xy[0, lane, 6]
    st2, ep2 = _at(core, p, math.atan2(float(q[1] - p[1]), float(q[0] - p[0])), length - 3.0)
    s2, on2 = route_progress(st2, ep2)
    assert not bool(on2[0, 0])
    assert float(s2[0, 0]) == pytest.approx(length - 3.0)
    assert not bool(route_reached(ep2.replace(route_s=s2), on2)[0, 0])


def test_route_lookahead_points_lie_on_the_route(roundabout_core: DrivingCore) -> None:
    ep = roundabout_core.episode
    pts = route_ahead(ep)[0, 0]  # (3, 2): 10, 25, 50 m along from the start
    route = ep.route_xy[0, 0]
    seg = (route[1:] - route[:-1]).norm(dim=-1)
    s = torch.cat([torch.zeros(1), seg.cumsum(0)])
    for p, want in zip(pts, (10.0, 25.0, 50.0), strict=True):
        i = int(torch.searchsorted(s, torch.tensor(want)))
        assert float((p - route[i]).norm()) <= float(seg[i - 1]) + 1e-4


def test_every_drawn_start_has_an_ego_route() -> None:
    for scenario in ("merge", "intersection"):
        s = sample_start(
            scenario,
            np.random.default_rng(10_000),
            num_agents=8,
            num_hist=6,
            dt=0.2,
            with_future=False,
        )
        assert s.route_ok is not None and bool(s.route_ok[0])
        assert s.time_limit is not None and 5.0 < float(s.time_limit[0]) < 40.0
        assert s.route_lane is not None and s.route_lane[0].any()

"""The exact pre-filters of highway-env's road (``ctt_rl.data.fast_road``).

Known answers: whole simulated logs with and without the pre-filters are the same to the
last bit (the pre-filters only skip work that has no effect), the closest lane and the
neighbours of every vehicle agree with highway-env's own methods on random positions, and
a lane's box holds its centreline.
"""

from __future__ import annotations

import numpy as np
import pytest

import ctt_rl.data.highway as highway
from ctt_rl.data.fast_road import accelerate, centreline_box, fast_class, lane_box
from ctt_rl.data.highway import SCENARIOS, TRAFFIC_PRESETS, TrafficConfig, make_road


def _simulate(scenario: str, seed: int, fast: bool, cfg: TrafficConfig):
    if fast:
        return highway.simulate_episode(scenario, seed, cfg, route_frame=29)
    saved = highway.accelerate
    highway.accelerate = lambda road: road  # highway-env's own road
    try:
        return highway.simulate_episode(scenario, seed, cfg, route_frame=29)
    finally:
        highway.accelerate = saved


def _lanes(road):
    out = []
    for _from, to in road.network.graph.items():
        for _to, lanes in to.items():
            out += [((_from, _to, i), lane) for i, lane in enumerate(lanes)]
    return out


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_simulated_logs_are_bit_identical(scenario):
    cfg = TrafficConfig(duration=6.0)
    for seed in (0, 1):
        ref, ref_info = _simulate(scenario, seed, False, cfg)
        out, info = _simulate(scenario, seed, True, cfg)
        for key in ("xy", "heading", "speed", "valid"):
            assert np.array_equal(getattr(ref, key), getattr(out, key)), (scenario, seed, key)
        assert out.ego == ref.ego
        assert info["crashes"] == ref_info["crashes"]
        assert info["routes"].keys() == ref_info["routes"].keys()


def test_congested_highway_log_is_bit_identical():
    cfg = TrafficConfig(**{**TRAFFIC_PRESETS["congested"].__dict__, "duration": 6.0})
    ref, _ = _simulate("highway", 3, False, cfg)
    out, _ = _simulate("highway", 3, True, cfg)
    assert np.array_equal(ref.xy, out.xy) and np.array_equal(ref.speed, out.speed)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_every_road_is_accelerated(scenario):
    road = accelerate(make_road(scenario, np.random.default_rng(0)))
    assert type(road).__name__.startswith("Fast")
    assert type(road.network).__name__ == "FastRoadNetwork"
    assert accelerate(road) is road  # idempotent


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_closest_lane_matches_highway_env(scenario):
    from highway_env.road.road import RoadNetwork

    road = accelerate(make_road(scenario, np.random.default_rng(0)))
    rng = np.random.default_rng(1)
    boxes = np.array([lane_box(ln, margin=0.0) for _, ln in _lanes(road)])
    lo, hi = boxes[:, :2].min(0) - 20, boxes[:, 2:].max(0) + 20
    for _ in range(300):
        p = rng.uniform(lo, hi)
        h = rng.uniform(-np.pi, np.pi)
        for heading in (h, None):
            want = RoadNetwork.get_closest_lane_index(road.network, p, heading)
            assert road.network.get_closest_lane_index(p, heading) == want


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_centreline_box_holds_the_centreline(scenario):
    road = make_road(scenario, np.random.default_rng(0))
    for _, lane in _lanes(road):
        lo, hi = -lane.VEHICLE_LENGTH, lane.length + lane.VEHICLE_LENGTH
        b = centreline_box(lane, lo, hi)
        pts = np.array([lane.position(s, 0.0) for s in np.linspace(lo, hi, 200)])
        assert (pts >= b[:2] - 1e-9).all() and (pts <= b[2:] + 1e-9).all()
        # on the lane, at its edge plus the margin, is inside the on-lane box
        edge = np.array([lane.position(s, lane.width / 2 + 1.0) for s in np.linspace(lo, hi, 50)])
        big = lane_box(lane, margin=1.0)
        assert (edge >= big[:2]).all() and (edge <= big[2:]).all()


def test_neighbours_match_highway_env_during_act():
    from highway_env.road.road import Road

    rec_road = {}
    saved = highway.accelerate

    def keep(road):
        rec_road["road"] = saved(road)
        return rec_road["road"]

    highway.accelerate = keep
    try:
        highway.simulate_episode("merge", 4, TrafficConfig(duration=3.0))
    finally:
        highway.accelerate = saved
    road = rec_road["road"]
    assert isinstance(road, fast_class(Road))
    # inside act the pre-filtered search runs; compare with highway-env's on every vehicle
    road._others = road.vehicles + road.objects
    road._xy = np.array([v.position for v in road._others]).reshape(-1, 2)
    try:
        for v in road.vehicles:
            for idx in {v.lane_index, *road.network.side_lanes(v.lane_index)}:
                assert road.neighbour_vehicles(v, idx) == Road.neighbour_vehicles(road, v, idx)
    finally:
        road._xy = None

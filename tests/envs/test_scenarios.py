"""Episode starts: the road a start leaves ahead of the ego (``road_ahead``) and the
highway-env starts that ``sample_start`` keeps."""

import dataclasses
import math

import numpy as np
import pytest
from helpers import straight_road_start

from ctt_rl.envs.scenarios import (
    SCENARIO_REVISIONS,
    road_ahead,
    sample_start,
)
from ctt_rl.scene import LaneRelation


def _cut(start, lane_rows: range, at: int):
    """``start`` with the ``NEXT`` link from segment ``at`` to ``at + 1`` removed."""
    rel = start.lane_relation.copy()
    i = lane_rows[at]
    rel[i, i + 1] = rel[i + 1, i] = int(LaneRelation.NONE)
    return dataclasses.replace(start, lane_relation=rel)


def test_road_ahead_of_a_straight_lane_is_the_distance_to_its_end():
    # one lane from x = -100 to 200 in 50 m segments, the ego at x = 0
    start = straight_road_start([(0.0, 0.0, 20.0)], lanes_y=(0.0,), length=300.0)
    assert road_ahead(start) == pytest.approx(200.0, abs=1e-3)
    assert road_ahead(start, cap=150.0) == 150.0
    assert road_ahead(start, cap=200.0) == pytest.approx(200.0, abs=1e-3)  # the cap is no limit
    mid = dataclasses.replace(start, hist_xy=start.hist_xy + np.float32([25.0, 0.0]))
    assert road_ahead(mid, cap=180.0) == pytest.approx(175.0, abs=1e-3)  # halfway along a segment


def test_a_lane_change_reaches_the_farther_neighbour():
    # two lanes to x = 200; the ego's (left, y = 3.5) ends at x = 100, like a merge lane
    start = straight_road_start([(0.0, 3.5, 20.0)], lanes_y=(0.0, 3.5), length=300.0)
    nseg = 6
    start = _cut(start, range(nseg, 2 * nseg), at=3)  # segment 3 ends at x = 100
    assert road_ahead(start) == pytest.approx(200.0, abs=1e-3)
    no_side = start.lane_relation.copy()
    no_side[(no_side == LaneRelation.LEFT) | (no_side == LaneRelation.RIGHT)] = 0
    alone = dataclasses.replace(start, lane_relation=no_side)
    assert road_ahead(alone) == pytest.approx(100.0, abs=1e-3)


def test_a_ring_road_is_capped_and_a_car_on_no_lane_is_not_judged():
    start = straight_road_start([(0.0, 0.0, 20.0)], lanes_y=(0.0,), length=300.0)
    rel = start.lane_relation.copy()
    rel[5, 0] = int(LaneRelation.NEXT)  # the last segment leads back to the first
    ring = dataclasses.replace(start, lane_relation=rel)
    assert road_ahead(ring, cap=1000.0) == 1000.0
    backwards = dataclasses.replace(start, hist_heading=np.full_like(start.hist_heading, math.pi))
    assert road_ahead(backwards, cap=500.0) == 500.0


def test_merge_starts_give_the_ego_a_route_past_the_merge():
    # held-out merge episode 7 (the start that once lacked road for the distance goal)
    rng = np.random.default_rng(np.random.SeedSequence([10_000, 7]))
    start = sample_start("merge", rng, num_agents=12, num_hist=6, dt=0.2, with_future=False)
    assert start.route_ok is not None and bool(start.route_ok[0])
    assert start.route_xy is not None and start.time_limit is not None
    end_x = float(start.route_xy[0, -1, 0])  # 20 m into the road after the merge (c -> d)
    assert end_x > float(start.hist_xy[0, -1, 0])
    assert SCENARIO_REVISIONS["merge"] >= 4
    # revision 5: the route's time limit is 1.6 times it at 20 m/s, no slack
    length = float(np.linalg.norm(np.diff(start.route_xy[0], axis=0), axis=-1).sum())
    assert SCENARIO_REVISIONS["merge"] == 5
    assert float(start.time_limit[0]) == pytest.approx(1.6 * length / 20.0, rel=0.01)


def test_ngsim_egos_are_logged_for_the_minimum_episode():
    # the real logs: an ego is drawn among the vehicles logged NGSIM_MIN_EGO_SEC ahead, so
    # its episode cannot end (won) after one step; default_rng(100) drew an ego with no
    # logged future before revision 2
    from ctt_rl.envs.scenarios import NGSIM_MIN_EGO_SEC

    assert SCENARIO_REVISIONS["ngsim"] == 2
    dt = 0.2
    for seed in (100, *range(12)):
        start = sample_start(
            "ngsim", np.random.default_rng(seed), num_agents=8, num_hist=6, dt=dt, with_future=True
        )
        logged = start.fut_valid[0].sum() * dt
        assert logged >= NGSIM_MIN_EGO_SEC - 1e-6, (seed, logged)
        assert start.hist_valid[0].all()  # present over its history too


def test_a_start_whose_cars_collide_within_a_second_at_constant_velocity_is_in_conflict():
    from ctt_rl.envs.scenarios import CLEAR_SEC, start_in_conflict

    assert CLEAR_SEC == 1.0
    # the ego at 20 m/s, 12 m behind a car at 10 m/s: the 7.5 m gap closes in 0.75 s
    assert start_in_conflict(straight_road_start([(0.0, 0.0, 20.0), (12.0, 0.0, 10.0)]))
    # 30 m behind: 2.55 s; side by side in two lanes: never
    assert not start_in_conflict(straight_road_start([(0.0, 0.0, 20.0), (30.0, 0.0, 10.0)]))
    assert not start_in_conflict(straight_road_start([(0.0, 0.0, 20.0), (0.0, 3.5, 20.0)]))
    # a car heading north 8 m ahead and 6 m to the right at 8 m/s crosses the ego's lane
    # as the ego gets there; at 2 m/s it is still 4 m short of it after a second
    for v, hit in ((8.0, True), (2.0, False)):
        start = straight_road_start([(0.0, 0.0, 20.0), (8.0, -6.0, v)])
        heading = start.hist_heading.copy()
        heading[1] = math.pi / 2
        assert start_in_conflict(dataclasses.replace(start, hist_heading=heading)) == hit


def test_sample_start_draws_again_while_the_cars_are_in_conflict(monkeypatch):
    import ctt_rl.envs.scenarios as scenarios

    calls = []

    def in_conflict(start):
        calls.append(start.name)
        return len(calls) < 3  # the first two drawn starts are in conflict

    monkeypatch.setattr(scenarios, "start_in_conflict", in_conflict)
    rng = np.random.default_rng(3)
    start = sample_start("highway", rng, num_agents=6, num_hist=6, dt=0.2, with_future=False)
    assert len(calls) == 3 and start.name == calls[-1] and len(set(calls)) == 3
    monkeypatch.setattr(scenarios, "start_in_conflict", lambda start: True)
    with pytest.raises(RuntimeError, match="clear of each other"):
        sample_start(
            "highway", rng, num_agents=6, num_hist=6, dt=0.2, with_future=False, attempts=2
        )


def test_expert_finishes_keeps_only_starts_whose_logged_driver_finishes_in_time(monkeypatch):
    import ctt_rl.envs.scenarios as scenarios
    from ctt_rl.data.highway import TrafficConfig, simulate_episode
    from ctt_rl.data.routes import route_time_limit

    rng = np.random.default_rng(5)
    args = {"num_agents": 6, "num_hist": 6, "dt": 0.2, "with_future": False}
    start = sample_start("highway", rng, **args, expert_finishes=True)
    # the same simulation, run on: its ego finishes the start's route within the limit
    seed = int(np.random.default_rng(5).integers(2**62))
    rec, info = simulate_episode(
        "highway", seed, TrafficConfig(duration=60.0), route_frame=25, stop_at_finish=True
    )
    assert rec.name.split("/")[-1] == start.name.split("/")[-1].split("@")[0]
    route = info["routes"][rec.ego]
    assert 0 <= (info["ego_finish_step"] - 25) * 0.1 <= route_time_limit(route, "highway")
    assert float(start.time_limit[0]) == pytest.approx(route_time_limit(route, "highway"))
    # a start whose expert does not finish is drawn again
    calls = []
    monkeypatch.setattr(scenarios, "_expert_in_time", lambda *a: calls.append(1) or len(calls) > 1)
    again = sample_start("highway", np.random.default_rng(5), **args, expert_finishes=True)
    assert len(calls) == 2 and again.name != start.name
    with pytest.raises(RuntimeError, match="finished by the logged expert"):
        monkeypatch.setattr(scenarios, "_expert_in_time", lambda *a: False)
        sample_start("highway", np.random.default_rng(5), **args, expert_finishes=True, attempts=2)

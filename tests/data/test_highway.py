import math

import numpy as np
import pytest
import torch

from ctt_rl.data.highway import (
    SCENARIOS,
    TrafficConfig,
    UnknownScenarioError,
    check_scenario,
    scenario_lane_map,
    simulate_episode,
)
from ctt_rl.modes import lane_continuation
from ctt_rl.scene import LaneRelation


def segments_of(lm, name):
    sid = [k for k, v in lm.source_names.items() if v == name]
    assert sid, f"no source lane {name}"
    return np.flatnonzero(lm.source_id == sid[0])


def test_unknown_scenario_lists_valid_ones():
    with pytest.raises(UnknownScenarioError) as e:
        check_scenario("autobahn")
    for name in SCENARIOS:
        assert name in str(e.value)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_lane_maps_are_well_formed(scenario):
    lm = scenario_lane_map(scenario)
    assert lm.num_segments > 0 and lm.points.shape[1:] == (20, 2)
    seg_len = np.linalg.norm(np.diff(lm.points, axis=1), axis=-1).sum(-1)
    assert seg_len.max() <= 50.0 + 1e-6 and seg_len.min() > 1.0
    rel = lm.relation
    inverse = {LaneRelation.NEXT: LaneRelation.PREVIOUS, LaneRelation.LEFT: LaneRelation.RIGHT}
    for r, inv in inverse.items():
        assert ((rel == r) == (rel.T == inv)).all()
    # a NEXT link joins an end to a start
    i, j = np.nonzero(rel == LaneRelation.NEXT)
    assert len(i) > 0
    assert np.linalg.norm(lm.points[i, -1] - lm.points[j, 0], axis=-1).max() < 8.0


def test_highway_final_lane_distinguishes_keep_left_right():
    lm = scenario_lane_map("highway")
    # mirrored highway-env: lane index grows to the right (towards -y)
    y = {k: lm.points[segments_of(lm, f"0->1:{k}")][0, 0, 1] for k in range(4)}
    assert y[0] > y[1] > y[2] > y[3]
    a = segments_of(lm, "0->1:1")[3]
    rel = lm.relation[a]
    left, right = (
        np.flatnonzero(rel == LaneRelation.LEFT),
        np.flatnonzero(rel == LaneRelation.RIGHT),
    )
    assert set(lm.source_id[left]) == {lm.source_id[segments_of(lm, "0->1:0")[0]]}
    assert set(lm.source_id[right]) == {lm.source_id[segments_of(lm, "0->1:2")[0]]}
    keep = lane_continuation(torch.as_tensor(lm.relation))[a].numpy()
    # keeping the lane reaches only segments of the same lane; left/right lanes are different
    assert set(lm.source_id[keep]) == {lm.source_id[a]}
    assert not keep[left].any() and not keep[right].any()


def test_merge_ramp_joins_from_the_right():
    lm = scenario_lane_map("merge")
    ramp = segments_of(lm, "j->k:0")
    main = segments_of(lm, "a->b:0")
    assert lm.points[ramp, :, 1].mean() < lm.points[main, :, 1].mean()
    acc, inner = segments_of(lm, "b->c:2"), segments_of(lm, "b->c:1")
    assert (lm.relation[np.ix_(acc, inner)] == LaneRelation.LEFT).any()
    # the ramp leads onto the acceleration lane
    reach = lane_continuation(torch.as_tensor(lm.relation)).numpy()
    assert reach[ramp[0], acc].all()


def test_roundabout_turns_counterclockwise_and_exits_are_distinct():
    lm = scenario_lane_map("roundabout")
    ring = np.concatenate([segments_of(lm, n) for n in ["se->ex:0", "ex->ee:0", "ee->nx:0"]])
    p = lm.points[ring]
    d = np.diff(p, axis=1)
    cross = p[:, :-1, 0] * d[..., 1] - p[:, :-1, 1] * d[..., 0]
    assert (cross > 0).all()  # moving counterclockwise around the centre (0, 0)
    reach = lane_continuation(torch.as_tensor(lm.relation)).numpy()
    entry = segments_of(lm, "ser->ses:0")[0]
    exits = [segments_of(lm, f"{x}xs->{x}xr:0")[-1] for x in "senw"]
    assert reach[entry, exits].all() and len(set(exits)) == 4


def test_intersection_exits_are_distinct_final_lanes():
    lm = scenario_lane_map("intersection")
    reach = lane_continuation(torch.as_tensor(lm.relation)).numpy()
    approach = segments_of(lm, "o0->ir0:0")[0]
    exits = {k: segments_of(lm, f"il{k}->o{k}:0")[-1] for k in range(4)}
    assert reach[approach, [exits[1], exits[2], exits[3]]].all()
    assert not reach[approach, exits[0]]  # no U-turn


def test_simulated_episode_is_seeded_and_plausible():
    cfg = TrafficConfig(duration=10.0)
    a, info = simulate_episode("merge", 7, cfg)
    b, _ = simulate_episode("merge", 7, cfg)
    c, _ = simulate_episode("merge", 8, cfg)
    assert np.array_equal(a.xy, b.xy) and np.array_equal(a.valid, b.valid)
    assert a.xy.shape != c.xy.shape or not np.array_equal(a.xy, c.xy)
    assert a.dt == pytest.approx(0.1) and a.num_steps == 100
    assert info["vehicles"] == a.num_vehicles > 3
    sp = a.speed[a.valid]
    assert (sp >= 0).all() and sp.max() < 40
    # headings follow the motion (mirrored frame is consistent)
    m = a.valid[:, 1:] & a.valid[:, :-1]
    d = np.diff(a.xy, axis=1)
    moving = m & (np.linalg.norm(d, axis=-1) > 0.5)
    err = np.abs(np.angle(np.exp(1j * (np.arctan2(d[..., 1], d[..., 0]) - a.heading[:, :-1]))))
    assert np.median(err[moving]) < math.radians(5)


def test_ramp_vehicles_merge():
    rec, _ = simulate_episode("merge", 3, TrafficConfig(duration=25.0))
    first = rec.valid.argmax(1)
    last = rec.num_steps - 1 - rec.valid[:, ::-1].argmax(1)
    rows = np.arange(rec.num_vehicles)
    on_ramp = rec.xy[rows, first, 1] < -10.0  # the ramp runs at y = -14.5
    merged = on_ramp & (rec.xy[rows, last, 0] > 320.0) & (rec.xy[rows, last, 1] > -6.0)
    assert merged.sum() >= 1

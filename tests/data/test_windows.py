import numpy as np
import pytest
import torch

from ctt_rl.data.highway import scenario_lane_map
from ctt_rl.data.recording import Recording, RecordingError
from ctt_rl.data.windows import WindowConfig, cut_windows, select_lanes
from ctt_rl.scene import LaneRelation


def recording(steps=80, n=5, ego=0, spacing=15.0, nan=False):
    t = np.arange(steps) * 0.1
    xy = np.zeros((n, steps, 2))
    for k in range(n):
        xy[k, :, 0] = 100 + k * spacing + 20 * t
        xy[k, :, 1] = -4.0 * (k % 2)
    if nan:
        xy[1, 10, 0] = np.nan
    return Recording(
        xy=xy,
        heading=np.zeros((n, steps)),
        speed=np.full((n, steps), 20.0),
        valid=np.ones((n, steps), dtype=bool),
        length=np.full(n, 5.0),
        width=np.full(n, 2.0),
        agent_type=np.zeros(n, dtype=np.int64),
        agent_id=np.arange(n) + 10,
        dt=0.1,
        lane_map=scenario_lane_map("highway"),
        name="synthetic",
        ego=ego,
    )


def test_window_frames_and_agents():
    rec = recording()
    ws = cut_windows(rec, WindowConfig(max_agents=3, agent_radius=40.0))
    # current frames from 1.0 s to 8.0 - 0.1 - 4.0 s, every 1 s
    assert len(ws) == 3
    w = ws[0]
    assert w.num_frames == 26 and w.num_hist == 6 and w.dt == pytest.approx(0.2)
    assert float(w.t0) == pytest.approx(1.0)
    assert w.agent_id.tolist() == [10, 11, 12]  # ego first, then by distance, capped at 3
    np.testing.assert_allclose(w.agent_xy[0, w.current].numpy(), rec.xy[0, 10], atol=1e-4)
    np.testing.assert_allclose(w.agent_xy[0, -1].numpy(), rec.xy[0, 50], atol=1e-4)
    np.testing.assert_allclose(w.agent_xy[0, 0].numpy(), rec.xy[0, 0], atol=1e-4)
    assert w.num_lanes == 32
    ws = cut_windows(rec, WindowConfig(agent_radius=20.0))
    assert ws[0].agent_id.tolist() == [10, 11]  # 15 m away in, 30 m away out


def test_short_logs_pad_the_future_invalid():
    rec = recording(steps=25)
    assert cut_windows(rec) == []
    ws = cut_windows(rec, WindowConfig(min_fut_sec=0.6))
    assert len(ws) == 1
    w = ws[0]
    # current frame at step 10, the log ends at step 24: future frames 12..24 -> 7 valid
    assert w.agent_valid[0].sum() == 6 + 7 and not w.agent_valid[0, 6 + 7 :].any()
    assert (w.agent_xy[0, 6 + 7 :] == 0).all()


def test_lanes_are_the_nearest_segments():
    lanes = torch.tensor([[[0.0, y], [50.0, y]] for y in (0.0, 4.0, 8.0, 30.0)])
    assert select_lanes(lanes, torch.tensor([[10.0, 7.5]]), 3).tolist() == [2, 1, 0]
    assert select_lanes(lanes, torch.tensor([[10.0, 7.5], [10.0, 29.0]]), 2).tolist() == [2, 3]
    rec = recording()
    w = cut_windows(rec, WindowConfig(max_lanes=4))[0]
    assert w.num_lanes == 4
    # ids and relations are carried over from the map
    lm = rec.lane_map
    ids = w.lane_id.numpy()
    np.testing.assert_array_equal(w.lane_relation.numpy(), lm.relation[np.ix_(ids, ids)])
    np.testing.assert_allclose(w.lane_xy.numpy(), lm.points[ids], atol=1e-4)


def test_egoless_logs_pick_the_busiest_vehicle():
    rec = recording(ego=None)
    object.__setattr__(rec, "ego", None)
    ws = cut_windows(rec, WindowConfig(agent_radius=20.0, egos_per_time=2))
    assert len(ws) == 6
    assert int(ws[0].agent_id[0]) in (11, 12, 13)  # interior vehicles have two neighbours


def test_bad_logs_name_the_source():
    with pytest.raises(RecordingError, match="synthetic: non-finite xy"):
        recording(nan=True)
    with pytest.raises(RecordingError, match="not a multiple"):
        cut_windows(recording(), WindowConfig(step_sec=0.15))


def test_windows_with_a_collision_are_dropped():
    rec = recording(steps=100)
    crash = np.full(rec.num_vehicles, -1)
    crash[1] = 75
    object.__setattr__(rec, "crash_step", crash)
    assert len(cut_windows(rec, WindowConfig(drop_crashes=False))) == 5
    kept = cut_windows(rec)
    assert [round(float(w.t0), 1) for w in kept] == [1.0, 2.0, 3.0]
    # a collision of a vehicle outside every window does not matter
    crash[1], crash[4] = -1, 75
    assert len(cut_windows(rec, WindowConfig(agent_radius=20.0))) == 5


def test_the_lanes_of_a_turn_are_kept_although_the_straight_extrapolation_misses_them():
    # a car at (10, 0) heading +x at 10 m/s on segment 0 (x 0..20); segment 1 continues
    # it with a right turn down to (20, -40); three distractor lanes lie 3-5 m from the
    # straight extrapolation, none of them reachable from segment 0
    turn = torch.tensor([[20.0, 0.0], [20.0, -40.0]])
    lanes = torch.stack(
        [
            torch.tensor([[0.0, 0.0], [20.0, 0.0]]),
            turn,
            torch.tensor([[20.0, 3.0], [60.0, 3.0]]),
            torch.tensor([[20.0, 4.5], [60.0, 4.5]]),
            torch.tensor([[20.0, 5.0], [60.0, 5.0]]),
        ]
    )
    relation = torch.zeros(5, 5, dtype=torch.int64)
    relation[0, 1], relation[1, 0] = int(LaneRelation.NEXT), int(LaneRelation.PREVIOUS)
    cur = torch.tensor([[10.0, 0.0]])
    anchors = torch.tensor([[10.0, 0.0], [30.0, 0.0], [50.0, 0.0]])
    # by distance alone the turn (10 m from the nearest anchor) loses to the distractors
    assert select_lanes(lanes, anchors, 3).tolist() == [0, 2, 3]
    # reachable from the car's lane: ranked as if 4 m away, ahead of the 4.5 and 5 m lanes
    got = select_lanes(lanes, anchors, 3, current=cur, lane_relation=relation)
    assert got.tolist() == [0, 2, 1]
    # a segment nobody is on does not pull its continuations in
    far = torch.tensor([[10.0, 30.0]])
    assert select_lanes(lanes, anchors, 3, current=far, lane_relation=relation).tolist() == [
        0,
        2,
        3,
    ]


def test_final_lane_band_scales_with_the_lane_width():
    from ctt_rl.modes import A2L, DEFAULT_THRESHOLDS, a2l_margins

    lane = torch.tensor([[[0.0, 0.0], [50.0, 0.0]]])  # (M=1, P, 2)
    xy = torch.tensor([[[25.0, 2.2]]])  # (N=1, T=1, 2): 2.2 m left of the centreline
    head = torch.zeros(1, 1)
    valid = torch.ones(1, dtype=torch.bool)
    fixed = a2l_margins(xy, head, lane, valid)[0, 0, 0, A2L.ON]
    wide = a2l_margins(xy, head, lane, valid, lane_width=torch.tensor([5.0]))[0, 0, 0, A2L.ON]
    narrow = a2l_margins(xy, head, lane, valid, lane_width=torch.tensor([4.0]))[0, 0, 0, A2L.ON]
    assert DEFAULT_THRESHOLDS.y_near == 1.8
    assert fixed < 0  # outside the fixed 1.8 m band
    assert wide > 0  # inside half of a 5 m lane
    assert narrow < 0  # outside half of a 4 m lane
    torch.testing.assert_close(wide, torch.tensor(2.5 - 2.2), rtol=0, atol=1e-5)  # y margin

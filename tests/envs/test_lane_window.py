"""The lane window (``ctt_rl.envs.lane_window``) on a straight road of 50 m segments: the
lanes nearest to the agents in order, padding, lanes carried from one window to the next,
the window's relations, the aligned lane, and the start state."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import straight_road_start

from ctt_rl.envs.lane_window import (
    LaneMap,
    LaneWindow,
    aligned_lane,
    carry_lanes,
    choose_window,
    start_state,
)
from ctt_rl.envs.state import SimConfig
from ctt_rl.scene import LaneRelation

# two lanes (y = 0, 3.5) of 12 segments of 50 m from x = -100: segment k of lane l is
# map lane 12 l + k and covers x in [-100 + 50 k, -50 + 50 k]
NSEG = 12


def _map(cars=((25.0, 0.0, 0.0),)) -> tuple[LaneMap, torch.Tensor]:
    start = straight_road_start(list(cars))
    lanes = LaneMap.from_starts([start])
    return lanes, torch.tensor([[c[:2] for c in cars]], dtype=torch.float32)


def _window(lanes: LaneMap, xy: torch.Tensor, size: int, speed: float = 0.0) -> LaneWindow:
    n = xy.shape[1]
    return choose_window(
        lanes,
        size,
        xy,
        torch.zeros(1, n),
        torch.full((1, n), speed),
        torch.ones(1, n, dtype=torch.bool),
    )


def test_the_window_holds_the_lanes_nearest_to_the_agents_in_order() -> None:
    lanes, xy = _map()  # a car standing at x = 25 on the right lane
    assert lanes.xysc.shape[:2] == (1, 2 * NSEG) and lanes.valid.all()
    # its own segment, the one beside it, then the next ones ahead (nearer than behind)
    win = _window(lanes, xy, 3)
    assert win.index.tolist() == [[2, NSEG + 2, 3]] and win.valid.all()
    assert torch.equal(win.xysc, lanes.xysc[0, [2, NSEG + 2, 3]][None])
    # at 20 m/s the anchors 1 s and 2 s ahead (x = 45, 65) pull the next segment forward
    fast = _window(lanes, xy, 2, speed=20.0)
    assert fast.index.tolist() == [[2, 3]]


def test_a_window_larger_than_the_map_pads_with_invalid_lanes() -> None:
    lanes, xy = _map()
    win = _window(lanes, xy, 2 * NSEG + 4)
    assert win.valid[0, : 2 * NSEG].all() and not win.valid[0, 2 * NSEG :].any()
    assert sorted(win.index[0, : 2 * NSEG].tolist()) == list(range(2 * NSEG))
    assert (win.index[0, 2 * NSEG :] < 2 * NSEG).all()  # padding indexes a real lane


def test_lanes_are_carried_over_to_the_next_window_or_fall_back() -> None:
    lanes, xy = _map()
    old = _window(lanes, xy, 3)  # [2, 14, 3]
    new = _window(lanes, xy + torch.tensor([50.0, 0.0]), 3)  # at x = 75: [3, 15, 4]
    assert new.index.tolist() == [[3, NSEG + 3, 4]]
    lane = torch.tensor([[0, 1, 2]])  # the old window's lanes: map lanes 2, 14 and 3
    fallback = torch.tensor([[7, 8, 9]])
    # map lanes 2 and 14 left the window (fallback), map lane 3 is the new window's lane 0
    assert carry_lanes(old, new, lane, fallback).tolist() == [[7, 8, 0]]


def test_where_and_apply_give_the_state_the_windows_lanes_and_relations() -> None:
    lanes, xy = _map()
    st, full, win = start_state([straight_road_start([(25.0, 0.0, 0.0)])], 2, 3, SimConfig())
    assert torch.equal(win.index, _window(lanes, xy, 3).index)
    assert st.lane_xy.shape == (1, 3, 20, 2) and torch.equal(st.lane_xy, win.xysc[..., :2])
    # relations among [2, 14, 3]: 14 is left of 2, 3 is NEXT after 2
    rel = st.lane_relation[0]
    assert int(rel[0, 1]) == LaneRelation.LEFT and int(rel[1, 0]) == LaneRelation.RIGHT
    assert int(rel[0, 2]) == LaneRelation.NEXT and int(rel[2, 0]) == LaneRelation.PREVIOUS
    other = _window(lanes, xy + torch.tensor([50.0, 0.0]), 3)
    assert torch.equal(win.where(torch.tensor([False]), other).index, other.index)
    assert torch.equal(win.where(torch.tensor([True]), other).index, win.index)
    moved = other.apply(full, st)
    assert torch.equal(moved.lane_xy, other.xysc[..., :2])
    # padding: a second agent slot, invalid, of the default size
    assert st.valid.tolist() == [[True, False]] and st.length[0, 1] == pytest.approx(4.5)


def test_the_aligned_lane_is_the_nearest_one_within_45_degrees_of_the_heading() -> None:
    st, _, win = start_state(
        [straight_road_start([(25.0, 0.2, 10.0), (30.0, 3.0, 10.0)])], 2, 4, SimConfig()
    )
    lane, has = aligned_lane(st, 2)
    assert has.all()
    assert win.index.gather(1, lane).tolist() == [[2, NSEG + 2]]  # each car's own segment
    turned = st.replace(heading=torch.tensor([[math.pi, math.pi / 3]]))  # west, 60 degrees
    _, has = aligned_lane(turned, 2)
    assert has.tolist() == [[False, False]]
    slight = st.replace(heading=torch.tensor([[0.6, -0.6]]))  # about 34 degrees either way
    _, has = aligned_lane(slight, 2)
    assert has.tolist() == [[True, True]]


def test_a_lane_map_checks_its_shapes() -> None:
    lanes, _ = _map()
    with pytest.raises(ValueError, match=r"LaneMap.xysc \(1, 24, 20, 2\) is not"):
        LaneMap(lanes.xysc[..., :2], lanes.width, lanes.valid, lanes.relation)
    with pytest.raises(ValueError, match="LaneMap.width must be"):
        LaneMap(lanes.xysc, lanes.width[:, :3], lanes.valid, lanes.relation)
    with pytest.raises(ValueError, match="LaneWindow.index, valid and xysc disagree"):
        LaneWindow(
            torch.zeros(1, 3, dtype=torch.int64),
            torch.ones(1, 2, dtype=torch.bool),
            lanes.xysc[:, :3],
        )

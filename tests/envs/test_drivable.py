"""Drivable-area compliance (``ctt_rl.envs.drivable``) on a hand-built straight road: a
car is compliant while every corner of its box is on a lane (0.3 m tolerance); a car
with most of its box on the shoulder fails it, though its centre passes the simulator's
centre test."""

from __future__ import annotations

import math

import pytest
import torch

from ctt_rl.envs.drivable import outside_drivable_area
from ctt_rl.envs.state import SimState, off_road
from ctt_rl.geometry import box_corners

torch.set_num_threads(1)

LANES_Y = (0.0, 3.5)  # two eastbound lanes 3.5 m wide: the road spans y in [-1.75, 5.25]


def _road(ys, heading=0.0) -> SimState:
    x = torch.linspace(-50.0, 250.0, 40)
    lanes = torch.stack([torch.stack([x, torch.full_like(x, y)], -1) for y in LANES_Y])[None]
    n = len(ys)
    xy = torch.tensor([[[20.0 * i, y] for i, y in enumerate(ys)]])
    return SimState.create(xy, torch.full((1, n), heading), torch.full((1, n), 10.0), lane_xy=lanes)


def test_box_corners_of_a_turned_box() -> None:
    c = box_corners(
        torch.tensor([1.0, 2.0]), torch.tensor(math.pi / 2), torch.tensor(4.0), torch.tensor(2.0)
    )
    want = torch.tensor([[0.0, 4.0], [2.0, 4.0], [2.0, 0.0], [0.0, 0.0]])  # FL, FR, RR, RL
    assert torch.allclose(c, want, atol=1e-6)


@pytest.mark.parametrize(
    ("y", "outside"),
    [
        (0.0, False),  # centred in the right lane
        (1.75, False),  # on the line between the two lanes
        (-1.1, False),  # right corners at -2.0: 0.25 m past the edge, within 0.3 m
        (-1.2, True),  # right corners at -2.1: 0.35 m past the edge
        (4.4, False),  # left corners at 5.3: 0.05 m past the left edge
        (4.7, True),  # left corners at 5.6
    ],
)
def test_a_corner_past_the_edge_and_tolerance_is_outside(y: float, outside: bool) -> None:
    # the box is 1.8 m wide: its corners are 0.9 m either side of its centre line
    assert bool(outside_drivable_area(_road([y]), 1)[0, 0]) == outside


def test_a_car_on_the_shoulder_fails_though_its_centre_passes() -> None:
    # -0.72 lane offset of a 3.5 m lane (the blind shoulder policy of the issue): the
    # centre is 2.52 m right of the right lane's centre, so 1.62 m of the 1.8 m wide box
    # is past the road's edge; the centre test (half a lane + 1 m = 2.75 m) passes it
    y = -0.72 * 3.5
    st = _road([y, 0.0, 1.95])
    out = outside_drivable_area(st, 3)
    assert out[0].tolist() == [True, False, False]
    assert not bool(off_road(st)[0, 0])
    # with a tolerance wide enough for the whole box it complies
    assert not bool(outside_drivable_area(st, 1, tolerance=2.0)[0, 0])
    # invalid agents and maps without lanes are never outside
    gone = st.replace(valid=torch.tensor([[False, True, True]]))
    assert not bool(outside_drivable_area(gone, 1)[0, 0])
    bare = SimState.create(st.xy, st.heading, st.speed)
    assert not outside_drivable_area(bare, 3).any()


def test_a_car_across_the_road_has_corners_off_it() -> None:
    # turned 90 degrees near the left edge: its front corners (2.25 m to the left of its
    # centre at y = 4.5) stick out past 5.25 + 0.3
    st = _road([4.5], heading=math.pi / 2)
    assert bool(outside_drivable_area(st, 1)[0, 0])
    assert not bool(outside_drivable_area(_road([1.75], heading=math.pi / 2), 1)[0, 0])


def test_the_shoulder_policy_leaves_the_drivable_area() -> None:
    """The blind policy that games the centre test (30 m/s, -0.72 lane offset, from the
    right lane) ends its episode off the road; with a tolerance as wide as a lane it
    would drive on."""
    import numpy as np
    from helpers import straight_road_start

    from ctt_rl.envs.config import EnvConfig
    from ctt_rl.envs.core import DrivingCore

    start = straight_road_start([(0.0, 0.0, 20.0), (-60.0, 3.5, 20.0)])
    out = {}
    for tol in (0.3, 3.5):
        cfg = EnvConfig(
            action_type="trajectory", traffic="replay", num_agents=2, drivable_tolerance=tol
        )
        core = DrivingCore(cfg, 1)
        core.reset([np.random.default_rng(0)], starts=[start])
        shoulder = np.array([[[1.0, -0.72]]], dtype=np.float32)
        for _ in range(5):
            core.step(shoulder)
        out[tol] = (core.metrics(), float(core.state.xy[0, 0, 1]))
    assert out[3.5][1] < -2.0  # it drives with its centre on the shoulder ...
    assert not out[3.5][0]["off_road"][0, 0]
    assert out[0.3][0]["off_road"][0, 0]  # ... which the corner test ends
    assert not out[0.3][0]["collision"][0, 0]


def test_at_a_junction_the_tolerance_grows() -> None:
    # one lane in two linked segments meeting at x = 100; right corners 0.6 m past the
    # right edge. Where the second segment turns (10 deg, a junction) the corners within
    # one lane width (3.5 m) of the joint get the 1.5 m junction allowance; mid-segment,
    # and at the joint of two straight segments (a highway's), they do not.
    from ctt_rl.envs.lane_topology import junction_ends
    from ctt_rl.scene import LaneRelation

    def lanes(turn_deg: float) -> tuple[torch.Tensor, torch.Tensor]:
        x1 = torch.linspace(-50.0, 100.0, 20)
        first = torch.stack([x1, torch.zeros_like(x1)], -1)
        t = torch.linspace(0.0, 150.0, 20)
        a = math.radians(turn_deg)
        second = torch.stack([100.0 + t * math.cos(a), t * math.sin(a)], -1)
        rel = torch.zeros(1, 2, 2, dtype=torch.int64)
        rel[0, 0, 1], rel[0, 1, 0] = LaneRelation.NEXT, LaneRelation.PREVIOUS
        return torch.stack([first, second])[None], rel

    def outside(x: float, turn_deg: float) -> bool:
        lane_xy, rel = lanes(turn_deg)
        st = SimState.create(
            torch.tensor([[[x, -1.45]]]),
            torch.zeros(1, 1),
            torch.ones(1, 1),
            lane_xy=lane_xy,
            lane_relation=rel,
        )
        return bool(outside_drivable_area(st, 1)[0, 0])

    assert outside(50.0, 10.0) and not outside(99.0, 10.0)
    assert outside(99.0, 0.0)  # straight segments: no junction
    lane_xy, rel = lanes(10.0)
    start, end = junction_ends(lane_xy, torch.ones(1, 2, dtype=torch.bool), rel)
    assert end[0].tolist() == [True, False] and start[0].tolist() == [False, True]


def test_the_gap_between_a_lane_and_its_successor_is_drivable() -> None:
    from ctt_rl.scene import LaneRelation

    # lane 0 ends at x = 0, its successor lane 1 starts 10 m on (a roundabout exit's gap)
    x0, x1 = torch.linspace(-60.0, 0.0, 20), torch.linspace(10.0, 70.0, 20)
    lanes = torch.stack([torch.stack([x, torch.zeros_like(x)], -1) for x in (x0, x1)])[None]
    rel = torch.zeros(1, 2, 2, dtype=torch.int64)
    rel[0, 0, 1], rel[0, 1, 0] = LaneRelation.NEXT, LaneRelation.PREVIOUS
    # in the gap (corners 2.75 m from either lane); 5 m to its side; on lane 1
    xy = torch.tensor([[[5.0, 0.0], [5.0, 5.0], [30.0, 0.0]]])
    st = SimState.create(
        xy, torch.zeros(1, 3), torch.full((1, 3), 10.0), lane_xy=lanes, lane_relation=rel
    )
    assert outside_drivable_area(st, 3).tolist() == [[False, True, False]]
    # the same gap without the NEXT link is no road
    bare = SimState.create(xy, torch.zeros(1, 3), torch.full((1, 3), 10.0), lane_xy=lanes)
    assert outside_drivable_area(bare, 3).tolist() == [[True, True, False]]
